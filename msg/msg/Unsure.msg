# How far one served action is from what its model was trained on (fql_agent --mode serve), one message per
# action. header.stamp is the stamp of the observation (or robot state) the action answers.
std_msgs/Header header
# The raw scores; NaN for a score the served learner has no model for (only FQL has a cVAE, DDPG one critic).
float64 action_surprise           # the cVAE's negative ELBO of the chosen action given the state
float64 critic_gap                # |Q1 - Q2| of the twin critics at the chosen action
float64 state_distance            # whitened RMS distance from the state to the nearest stored buffer state
# Each score's quantile among the checkpoint's held-out buffer states, in [0, 1]: 0.999 means past 99.9 % of
# what training saw, 1 past all of it. NaN where the score is.
float64 action_surprise_quantile
float64 critic_gap_quantile
float64 state_distance_quantile
# The quantile watched (--unsure-score: one score's, or the highest) and the threshold (--unsure-quantile).
float64 quantile
float64 threshold
# quantile >= threshold.
bool unsure
# Unsure actions in a row, this one included.
uint32 consecutive
# The policy's action was replaced by the safe action (--when-unsure hold|zero, after --unsure-after in a row).
bool fallback
# Environment steps the serving model had learned from when it was saved.
uint64 model_step
