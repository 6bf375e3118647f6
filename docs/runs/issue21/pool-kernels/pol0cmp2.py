import sys
import tempfile

import numpy as np

sys.path.insert(0, "/work/main")
from curripo_core.pool import build_pool

base = np.load("/tmp/pol0-new.npz")
with tempfile.TemporaryDirectory() as d:
    b = build_pool("hc-1d", "paper", d).segments
    ship = b.start[np.flatnonzero(b.source[:, 0] == 0)]
for ct in ("Zen", "Sandybridge"):
    try:
        z = np.load(f"/tmp/pol0-{ct}.npz")
    except FileNotFoundError:
        continue
    keys = {r.tobytes() for r in z["start"]}
    print(
        ct,
        "equal to Haswell's:",
        {k: bool(np.array_equal(z[k], base[k])) for k in ("act", "start")},
        "max |act diff|",
        float(np.abs(z["act"].astype(float) - base["act"]).max()),
        "shipped found:",
        sum(r.tobytes() in keys for r in ship),
        "of",
        len(ship),
    )
