"""The HC-1D paper pool rebuilt on Ray (in the data directory given) against the shipped one, array for array.
Prints JSON: per array whether it is equal, the largest absolute difference, and the shipped file's sha256 check."""

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from curripo_core.pool import build_pool

rebuilt_dir = Path(sys.argv[1])
rebuilt = build_pool("hc-1d", "paper", rebuilt_dir)  # the rebuilt file in that directory
with tempfile.TemporaryDirectory() as d:
    shipped = build_pool("hc-1d", "paper", d)  # replayed from the package (its sha256 checked on the way)
    out = {"rebuilt": str(rebuilt.path), "shipped_key": shipped.info["key"], "rebuilt_key": rebuilt.info["key"]}
    arrays = {}
    for f in ("obs", "act", "features", "qpos", "qvel", "source", "start"):
        a, b = getattr(rebuilt.segments, f), getattr(shipped.segments, f)
        same_shape = a.shape == b.shape
        arrays[f] = {
            "equal": bool(same_shape and np.array_equal(a, b)),
            "max_abs_diff": float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64)))) if same_shape else None,
            "shape": list(a.shape),
        }
    out["arrays"] = arrays
    out["all_equal"] = all(v["equal"] for v in arrays.values())
print(json.dumps(out, indent=1))
