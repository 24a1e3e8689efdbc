"""A robot for the interop tests, simulated by Gymnasium itself (MuJoCo 2.3.2, the reference venv).

Usage: python gym_robot.py TASK < commands
Reads one JSON line {"qpos": [...], "qvel": [...]} (the episode's initial state, set as a fresh reset does:
mj_resetData, then set_state), then one JSON list per step (the command, in actuator units). Writes one JSON
line per state: the joints by name (hinge and slide joints, as sensor_msgs/JointState carries them), and
after each step the reward and whether the episode terminated.
"""
import json
import sys

import gymnasium as gym
import mujoco
import numpy as np


def main(task):
    env = gym.make(task)
    env.reset(seed=0)
    u = env.unwrapped
    m = u.model
    joints = [j for j in range(m.njnt) if m.jnt_type[j] in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)]
    names = [m.joint(j).name for j in joints]

    def state(**extra):
        qpos, qvel = u.data.qpos, u.data.qvel
        line = {"name": names, "position": [float(qpos[m.jnt_qposadr[j]]) for j in joints],
                "velocity": [float(qvel[m.jnt_dofadr[j]]) for j in joints], **extra}
        print(json.dumps(line), flush=True)

    init = json.loads(sys.stdin.readline())
    mujoco.mj_resetData(m, u.data)
    u.set_state(np.asarray(init["qpos"]), np.asarray(init["qvel"]))
    state()
    for line in sys.stdin:
        action = np.asarray(json.loads(line), dtype=np.float64)
        _, reward, terminated, _, _ = u.step(action)
        state(reward=float(reward), terminated=bool(terminated))


if __name__ == "__main__":
    main(sys.argv[1])
