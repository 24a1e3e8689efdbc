"""Renders one episode of a simulator recording (`fql_sim --record`, e.g. through `serve.sh --record-sim`) with
MuJoCo's own off-screen renderer, and prints that episode's return.

    python docs/render_episode.py REC.mcap MODEL.xml OUT.gif [--episode N] [--every K] [--size WxH]

The simulator stamps each /joint_states message with its observation's stamp, and publishes every joint's
position in qpos order, so each frame is the exact simulated state: set qpos, run the kinematics, render.
The return is the sum of the episode's rewards (/fql/observation), as the simulator computed them. Without
--episode, the first complete episode after episode 0 (which may begin before the agent is discovered).
"""
import argparse
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import imageio.v2 as imageio  # noqa: E402
import mujoco  # noqa: E402
from mcap_ros2.reader import read_ros2_messages  # noqa: E402


def read(path):
    """Per stamp, the joint positions and the observation (episode, step, reward, ended)."""
    qpos, obs = {}, {}
    for m in read_ros2_messages(path, topics=["/joint_states", "/fql/observation"]):
        msg = m.ros_msg
        stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        if m.channel.topic == "/joint_states":
            qpos[stamp] = list(msg.position)
        else:
            obs[stamp] = (msg.episode, msg.step, msg.reward, msg.terminated or msg.truncated, msg.terminated)
    return qpos, obs


def episodes(qpos, obs):
    """Complete episodes (from step 0 to a termination or truncation): episode -> [(step, reward, qpos, ...)]."""
    by_episode = {}
    for stamp, (episode, step, reward, ended, terminated) in obs.items():
        if stamp in qpos:
            by_episode.setdefault(episode, []).append((step, reward, qpos[stamp], ended, terminated))
    complete = {}
    for episode, rows in by_episode.items():
        rows.sort(key=lambda r: r[0])
        steps = [r[0] for r in rows]
        if steps[0] == 0 and rows[-1][3] and steps == list(range(len(steps))):
            complete[episode] = rows
    return complete


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recording")
    p.add_argument("model")
    p.add_argument("out")
    p.add_argument("--episode", type=int, help="which episode (default: the first complete one after episode 0)")
    p.add_argument("--every", type=int, default=2, help="render every K-th step (default 2)")
    p.add_argument("--max-frames", type=int, default=250, help="at most this many frames (default 250)")
    p.add_argument("--size", default="480x320", help="frame size WxH (default 480x320)")
    p.add_argument("--fps", type=float, help="GIF frame rate (default: real time at --every)")
    a = p.parse_args()
    width, height = (int(v) for v in a.size.lower().split("x"))

    complete = episodes(*read(a.recording))
    if a.episode is None:
        later = sorted(e for e in complete if e > 0) or sorted(complete)
        if not later:
            sys.exit(f"render_episode: {a.recording} holds no complete episode (record longer)")
        a.episode = later[0]
    if a.episode not in complete:
        sys.exit(f"render_episode: episode {a.episode} is not complete in {a.recording}; complete: {sorted(complete)}")
    rows = complete[a.episode]

    model = mujoco.MjModel.from_xml_path(a.model)
    data = mujoco.MjData(model)
    if len(rows[0][2]) != model.nq:
        sys.exit(f"render_episode: /joint_states has {len(rows[0][2])} positions, {a.model} has nq = {model.nq}")
    widen_floor(model, 20.0)
    renderer = mujoco.Renderer(model, height, width)
    camera = "track" if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "track") >= 0 else -1
    frames = []
    for step, _, q, _, _ in rows[:: a.every][: a.max_frames]:
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera=camera)
        # The renderer hands back its own buffer, rewritten by the next render.
        frames.append(renderer.render().copy())
    del renderer  # while the GL bindings are still loaded
    dt = model.opt.timestep * _frame_skip(a.model)
    fps = a.fps or 1.0 / (dt * a.every)
    imageio.mimsave(a.out, frames, duration=1000.0 / fps, loop=0)

    ret = sum(r[1] for r in rows[1:])
    end = "terminated" if rows[-1][4] else "truncated"
    shown = min(len(rows), a.every * a.max_frames)
    print(f"episode {a.episode}: return {ret:.1f} over {len(rows) - 1} steps ({end}); "
          f"{len(frames)} frames of its first {shown} steps ({shown * dt:.1f} s simulated) in {a.out}")


def widen_floor(model, k):
    """Draws each plane `k` times wider, its texture repeated as often, so that a robot running for a whole
    episode (HalfCheetah covers ~100 m) stays over a drawn floor. Rendering only: the physics plane is infinite,
    and nothing is simulated here."""
    for g in range(model.ngeom):
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            model.geom_size[g][:2] *= k
            if model.geom_matid[g] >= 0:
                model.mat_texrepeat[model.geom_matid[g]] *= k


def _frame_skip(model_path):
    """Gymnasium v4's frame skip per model file (the control step is frame_skip · timestep)."""
    name = os.path.basename(model_path)
    return {"half_cheetah.xml": 5, "ant.xml": 5, "humanoid.xml": 5, "hopper.xml": 4, "walker2d.xml": 4}[name]


if __name__ == "__main__":
    main()
