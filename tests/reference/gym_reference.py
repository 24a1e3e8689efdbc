"""Writes replay cases and Gymnasium's own trajectories for them, for tests/gymnasium_reference.rs.

Usage: python gym_reference.py OUT_DIR SEED STEPS [TASK ...]   (default: the five the project ships)
A TASK is a Gymnasium id, or LABEL=ID:JSON for that id made with those keyword arguments (files named by LABEL).
For each task it writes OUT_DIR/<task>-<k>.case.json (the `fql replay` input) and OUT_DIR/<task>-<k>.expected.jsonl
(what Gymnasium gives, one line per step, in `fql replay`'s output format).

Initial states are Gymnasium's seeded reset states pushed further by random noise; actions are uniform within the
action space, with one action in ten scaled by 1.5 so that out-of-range controls are covered (Gymnasium does not
clip them; MuJoCo clamps ctrl internally). The state is set as a fresh reset does: mj_resetData, then set_state
(one mj_forward), so the solver warm-start is the same on both sides.
"""
import json
import os
import sys

import gymnasium as gym
import mujoco
import numpy as np

TASKS = ["Hopper-v4", "HalfCheetah-v4", "Walker2d-v4", "Ant-v4", "Humanoid-v4"]
# The tasks whose constructor takes terminate_when_unhealthy (the others always or never terminate).
HEALTH_OPTION = {"Hopper-v4", "Walker2d-v4", "Ant-v4", "Humanoid-v4", "Hopper-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5"}


def parse_task(arg):
    """(label, Gymnasium id, keyword arguments) of a TASK argument."""
    if "=" not in arg:
        return arg, arg, {}
    label, rest = arg.split("=", 1)
    gym_id, _, kwargs = rest.partition(":")
    return label, gym_id, json.loads(kwargs) if kwargs else {}


def run_case(task, qpos, qvel, actions, terminate_when_unhealthy, use_contact_forces=False, extra=None):
    kwargs = dict(extra or {})
    if task in HEALTH_OPTION:
        kwargs["terminate_when_unhealthy"] = terminate_when_unhealthy
    if use_contact_forces:
        kwargs["use_contact_forces"] = True
    env = gym.make(task, **kwargs)
    env.reset(seed=0)
    u = env.unwrapped
    mujoco.mj_resetData(u.model, u.data)
    u.set_state(qpos, qvel)
    lines = []
    for a in actions:
        obs, reward, terminated, _, _ = u.step(np.asarray(a, dtype=np.float64))
        lines.append({
            "qpos": u.data.qpos.tolist(),
            "qvel": u.data.qvel.tolist(),
            "obs": obs.tolist(),
            "reward": float(reward),
            "terminated": bool(terminated),
        })
        if terminated:
            break
    env.close()
    return lines


def main():
    out, seed, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    tasks = sys.argv[4:] or TASKS
    os.makedirs(out, exist_ok=True)
    rng = np.random.default_rng(seed)
    for t, arg in enumerate(tasks):
        label, task, extra = parse_task(arg)
        env = gym.make(task, **extra)
        env.reset(seed=seed + t)
        u = env.unwrapped
        low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
        variants = [(False, False), (True, False)] + ([(False, True)] if task == "Ant-v4" else [])
        if task not in TASKS and task not in HEALTH_OPTION:
            # Without the option a task terminates as it always does: both cases say so.
            variants = [(True, False), (True, False)]
        for k, (terminate, contact) in enumerate(variants):
            env.reset(seed=seed + 100 * t + k)
            qpos = u.data.qpos.copy() + rng.uniform(-0.05, 0.05, u.model.nq)
            qvel = u.data.qvel.copy() + rng.normal(0.0, 0.5, u.model.nv)
            if "DoublePendulum" in task:
                # Its poles fall within a few steps: start the cart at its rail's end (range ±1, margin 0.01)
                # so that the rail's limit pushes back (the constraint force its observation carries).
                qpos[0] = 0.985 if k == 0 else -0.985
            actions = rng.uniform(low, high, size=(steps, low.shape[0]))
            wild = rng.random(steps) < 0.1
            actions[wild] *= 1.5
            case = {"qpos": qpos.tolist(), "qvel": qvel.tolist(), "actions": actions.tolist(),
                    "terminate_when_unhealthy": terminate}
            name = f"{label}-{k}"
            if contact:
                case["use_contact_forces"] = True
                name = f"{label}-contact-{k}"
            with open(os.path.join(out, name + ".case.json"), "w") as f:
                json.dump(case, f)
            with open(os.path.join(out, name + ".expected.jsonl"), "w") as f:
                for line in run_case(task, qpos, qvel, actions, terminate, contact, extra):
                    f.write(json.dumps(line) + "\n")
        env.close()


if __name__ == "__main__":
    main()
