import sys
import tempfile

import numpy as np

sys.path.insert(0, "/work/main")
from curripo_core.pool import build_pool

o, n = np.load("/tmp/pol0-old.npz"), np.load("/tmp/pol0-new.npz")
print("old vs new, policy 0 raw:", {k: bool(np.array_equal(o[k], n[k])) for k in ("act", "start", "obs")})
with tempfile.TemporaryDirectory() as d:
    b = build_pool("hc-1d", "paper", d).segments
    idx = np.flatnonzero(b.source[:, 0] == 0)
    ship = b.start[idx]
    for name, z in (("old", o), ("new", n)):
        keys = {row.tobytes() for row in z["start"]}
        print(
            name,
            "shipped policy-0 segments found in its raw segments:",
            sum(r.tobytes() in keys for r in ship),
            "of",
            len(ship),
        )
    r = build_pool("hc-1d", "paper", "/work/main/runs/pool-ray").segments
    ir = np.flatnonzero(r.source[:, 0] == 0)
    keys = {row.tobytes() for row in n["start"]}
    print("ray-built policy-0 segments found in new raw:", sum(x.tobytes() in keys for x in r.start[ir]), "of", len(ir))
