# Progress of a training agent, published after every evaluation and about once a second.
std_msgs/Header header
uint64 step
uint64 episode
# Returns of the episodes finished since the last status.
float64[] episode_returns
# The losses of the spec's section 5, averaged since the last status, names beside values.
string[] loss_names
float64[] loss_values
# The latest evaluation (step 0 and no returns before the first).
uint64 evaluation_step
float64[] evaluation_returns
float64 steps_per_second
# Transitions dropped because the stream broke (restart, reordering), and actions refused or clipped.
uint64 dropped_transitions
