"""Gymnasium's environment speed for `fql bench env`: steps/s of gym.make(TASK) under uniform random actions.

Usage: python gym_speed.py TASK STEPS SEED   (prints one JSON object)
Also measures MuJoCo alone (mj_step with nstep, no Python per step), to separate engine from wrapper cost.
"""
import json
import sys
import time

import gymnasium as gym
import numpy as np

task, steps, seed = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
env = gym.make(task)
rng = np.random.default_rng(seed)
low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
actions = rng.uniform(low, high, size=(steps, low.shape[0]))
env.reset(seed=seed)
episode = 0
start = time.perf_counter()
for a in actions:
    _, _, terminated, truncated, _ = env.step(a)
    if terminated or truncated:
        episode += 1
        env.reset(seed=seed + episode)
elapsed = time.perf_counter() - start

# The engine alone: mj_step in C with no Python in the loop, from the same start state.
import mujoco

model, data = env.unwrapped.model, env.unwrapped.data
env.reset(seed=seed)
frames = steps * env.unwrapped.frame_skip
start = time.perf_counter()
mujoco.mj_step(model, data, nstep=frames)
engine = frames / (time.perf_counter() - start)
print(json.dumps({"steps_per_s": steps / elapsed, "episodes": episode, "mj_steps_per_s": engine}))
