"""Train policy 0 of the HC-1D paper pool alone (one BLAS thread) and save its raw segments.

Usage: ``PYTHONPATH=<code root> python pol0.py <out.npz> <policy index>`` (README.md here)."""

import os
import sys
import time

os.environ["OPENBLAS_NUM_THREADS"] = "1"  # before numpy loads OpenBLAS
os.environ["OMP_NUM_THREADS"] = "1"

import numpy as np  # noqa: E402

import curripo_core.pool as pool  # noqa: E402
from curripo_core.config import to_dict  # noqa: E402

print(pool.__file__, flush=True)
name, cfg = pool.resolve_profile("paper")
t = time.time()
segs, _ = pool._train_pool_policy(("hc-1d", to_dict(cfg), int(sys.argv[2]), None))
s = pool.concat(segs)
np.savez(sys.argv[1], act=s.act, start=s.start, obs=s.obs)
print("segments", len(s.act), "seconds", round(time.time() - t, 1), flush=True)
