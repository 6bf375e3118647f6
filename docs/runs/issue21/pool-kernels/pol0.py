import os, sys, time
os.environ["OPENBLAS_NUM_THREADS"] = "1"; os.environ["OMP_NUM_THREADS"] = "1"
import numpy as np
from curripo_core.config import to_dict
from curripo_core.pool import resolve_profile, _train_pool_policy
import curripo_core.pool as P
print(P.__file__, flush=True)
name, cfg = resolve_profile("paper")
t = time.time()
segs, pol = _train_pool_policy(("hc-1d", to_dict(cfg), int(sys.argv[2]), None))
from curripo_core.pool import concat
s = concat(segs)
np.savez(sys.argv[1], act=s.act, start=s.start, obs=s.obs)
print("segments", len(s.act), "seconds", round(time.time() - t, 1), flush=True)
