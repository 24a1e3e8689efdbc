"""The authors' PyTorch FQL for `fql bench peer`: milliseconds of one environment step's learning work
(select_action with exploration noise + policy.train), as their main.py runs it, on a buffer of random
transitions at a task's sizes.

Usage: python peer_fql_step.py PEER_DIR STATE_DIM ACTION_DIM STEPS THREADS f32|bf16   (prints one JSON object)
PEER_DIR is the authors' fql/ folder (fql.py, cvae.py, utils.py). bf16 runs policy.train under
torch.autocast("cpu", dtype=torch.bfloat16), the one line a PyTorch user adds for it; select_action stays in
f32 (under autocast it returns a bf16 tensor, which its .numpy() refuses).
"""
import contextlib
import json
import sys
import time

import numpy as np
import torch

peer, s, d, steps, threads, mode = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), sys.argv[6]
sys.path.insert(0, peer)
import fql  # noqa: E402  (the authors' module, from PEER_DIR)
import utils  # noqa: E402

torch.set_num_threads(threads)
torch.manual_seed(0)
np.random.seed(0)
device = torch.device("cpu")
try:
    # The paper's method: the total-correlation term on (main.py's --use_tc), the critic's background.
    policy = fql.FQL(s, d, 1.0, device, use_tc=True)
except TypeError as e:
    sys.exit(f"the peer's fql.py cannot build its cVAE ({e}): its commits from 357b1ad on changed cvae.py's "
             "arguments without fql.py's; check out 68c9cf5")
buffer = utils.ReplayBuffer(s, d, device, max_size=20_000, max_action=1.0)
rng = np.random.default_rng(1)
for _ in range(20_000):
    buffer.add(rng.standard_normal(s), rng.uniform(-1, 1, d), rng.standard_normal(s), rng.standard_normal(), 0.0)
state = rng.standard_normal(s).astype(np.float32)
precision = torch.autocast("cpu", dtype=torch.bfloat16) if mode == "bf16" else contextlib.nullcontext()
times = []
for step in range(steps + 3):
    start = time.perf_counter()
    noise = np.random.normal(0, 0.1, size=d)
    action = (policy.select_action(state) + noise).clip(-1, 1)
    with precision:
        policy.train(buffer, 256, step)
    if step >= 3:
        times.append((time.perf_counter() - start) * 1e3)
print(json.dumps({"ms": times, "torch": torch.__version__, "threads": torch.get_num_threads()}))
