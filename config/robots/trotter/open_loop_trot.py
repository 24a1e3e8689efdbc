#!/usr/bin/env python3
"""How far Trotter gets on an open-loop trot: the baseline a learned gait should beat (docs/tasks.md).

Diagonal legs in phase (front-left with hind-right, front-right with hind-left), hips swinging +-HIP, knees
bending KNEE a quarter period behind, at FREQ Hz, for 10 s from the model's standing pose; `fql replay`
simulates it on the task file given, and this prints the distance covered, the body's lowest height after
the first second, and the sideways drift.

    python3 config/robots/trotter/open_loop_trot.py [TASK.toml] [--fql PATH]
"""
import argparse
import json
import math
import os
import subprocess
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
FREQ, HIP, KNEE, SECONDS = 3.0, 0.3, 0.6, 10.0
# Legs in the actuators' order (FL, FR, HL, HR); the front knees bend to negative angles, the hind ones to positive.
PHASE = [0.0, math.pi, math.pi, 0.0]
KNEE_SIGN = [-1.0, -1.0, 1.0, 1.0]


def trot(dt):
    actions = []
    for t in range(round(SECONDS / dt)):
        w = 2 * math.pi * FREQ * t * dt
        a = []
        for p, k in zip(PHASE, KNEE_SIGN):
            a += [HIP * math.sin(w + p), max(-1.0, min(1.0, k * KNEE * math.sin(w + p - math.pi / 2)))]
        actions.append(a)
    return actions


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("task", nargs="?", default=os.path.join(HERE, "trotter-v1.toml"))
    ap.add_argument("--fql", default="fql", help="the fql binary (default: fql on PATH)")
    args = ap.parse_args()
    # The control step is the task's own (`fql info` prints it), not a second copy of its frame_skip here.
    info = subprocess.run([args.fql, "info", args.task], check=True, capture_output=True, text=True).stdout
    dt = float(next(line.split()[1] for line in info.splitlines() if line.startswith("dt ")))
    case = {"qpos": [0, 0, 0.36, 1, 0, 0, 0] + [0] * 8, "qvel": [0] * 14, "actions": trot(dt),
            "terminate_when_unhealthy": False}
    with tempfile.TemporaryDirectory() as tmp:
        case_path, out_path = os.path.join(tmp, "case.json"), os.path.join(tmp, "out.jsonl")
        with open(case_path, "w") as f:
            json.dump(case, f)
        subprocess.run([args.fql, "replay", "--env", args.task, "--case", case_path, "--out", out_path], check=True)
        with open(out_path) as f:
            steps = [json.loads(line) for line in f]
    x, y = steps[-1]["qpos"][0], steps[-1]["qpos"][1]
    low = min(s["qpos"][2] for s in steps[round(1.0 / dt):])
    print(f"{len(steps)} steps ({len(steps) * dt:.0f} s): {x:.2f} m forward ({x / (len(steps) * dt):.2f} m/s), "
          f"body never below {low:.3f} m after the first second, {y:+.2f} m sideways")


if __name__ == "__main__":
    main()
