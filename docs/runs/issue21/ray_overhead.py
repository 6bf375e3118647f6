"""What a stage call pays for running as a Ray task instead of in this process (issue 21 part 1).

    OMP_NUM_THREADS=1 .venv/bin/python docs/runs/issue21/ray_overhead.py

The call: one PPO run of STEPS env steps on a user's reward model (HC-1D, the shipped paper pool's 12-user bank
is not needed: the tiny pool and a 3-user bank), the traversal's stage function. Measured in one process: the
local Ray's start (cold), the first call on Ray (its worker imports torch and MuJoCo), then REPS warm calls in
turn on Ray against REPS in this process (the named peer), one at a time so the CPU does not decide; and
whether the Ray results are the local ones bit for bit. Prints JSON."""

import json
import tempfile
import time

import numpy as np

from curripo_core.compute import LocalCompute, RayCompute
from curripo_core.config import BankConfig, PPOConfig
from curripo_core.pipeline import population_for
from curripo_core.pool import build_pool
from curripo_core.reward_bank import compute_stats, fit_bank
from curripo_core.traversal import TraversalConfig, ppo_stage
from curripo_core.users import make_preferences

STEPS, REPS = 20_480, 3

if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as d:
        pool = build_pool("hc-1d", "tiny", d)
    pop = population_for(pool, 3, seed=0)
    fit = fit_bank(pool.segments, make_preferences(pop, pool.segments, 400, "oracle", 0), BankConfig(max_steps=300), 0)
    stats = compute_stats(fit.bank, pool.segments)
    cfg = TraversalConfig()
    stage = ppo_stage(pool.task, fit.bank, stats, PPOConfig(), cfg, seed=0)
    from curripo_core.policy import make_pi0

    pi0 = make_pi0(fit.bank.obs_dim, fit.bank.act_dim, PPOConfig(), 0)
    ray_c, local = RayCompute(), LocalCompute()
    t0 = time.perf_counter()
    ray_c.start()
    start_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ray_c.map(stage, [(pi0, 0, 1, 2048)])
    first_s = time.perf_counter() - t0
    out = {"steps": STEPS, "reps": REPS, "ray_start_s": round(start_s, 2), "first_call_s": round(first_s, 2)}
    times: dict[str, list[float]] = {"local": [], "ray": []}
    same = True
    for r in range(REPS):
        got = {}
        for name, c in (("local", local), ("ray", ray_c)):
            t0 = time.perf_counter()
            (res,) = c.map(stage, [(pi0, r % 3, 2 + r, STEPS)])
            times[name].append(time.perf_counter() - t0)
            got[name] = res[0].theta
        same &= bool(np.array_equal(got["local"], got["ray"]))
    out["local_s"] = [round(x, 2) for x in times["local"]]
    out["ray_s"] = [round(x, 2) for x in times["ray"]]
    out["ray_over_local"] = round(float(np.median(times["ray"]) / np.median(times["local"])), 3)
    out["overhead_s_per_call"] = round(float(np.median(times["ray"]) - np.median(times["local"])), 2)
    out["bit_identical"] = same
    print(json.dumps(out, indent=1))
