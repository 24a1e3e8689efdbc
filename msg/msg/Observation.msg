# One observation of the simulated task, after a reset (step 0) or after an environment step.
std_msgs/Header header
float64[] observation
# The reward of the step that led here (0 at step 0).
float64 reward
# The task terminated (a true termination: learning does not bootstrap past it).
bool terminated
# The time limit ended the episode (learning still bootstraps).
bool truncated
# Episode counter of this simulator session, from 0.
uint64 episode
# Environment steps into the episode, from 0 at the reset.
uint32 step
# Random per simulator start: a change means the simulator restarted.
uint64 session
