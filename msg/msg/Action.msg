# An action of the agent, in the task's own units (within its action bounds).
# header.stamp is the stamp of the Observation this action answers.
std_msgs/Header header
float64[] action
# Q1 of the chosen candidate (NaN for the uniform random warm-up actions).
float64 q
