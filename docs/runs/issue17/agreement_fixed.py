"""Issue 17: why policy-level agreement stays below 0.9 on H-1D (and on noisy HC-1D). The same rulers read on a
fixed set of gaits spread over the whole velocity range: the pool's own policies, each (policy, checkpoint) of
the pool's build one gait (its stored segments), instead of the wake's checkpoints.

Per results JSON (a `-all` run): the run's own initial bank (its bank config, refitted from the cache key and
checked against the run's recorded accuracies: the models the following bank starts from; the following
models themselves stayed in the run's work directory), read as the traversal reads it (Eq. comp: the mean ECDF
percentile of a gait's segments, each user's K members' lower bound with the run's lcb_kappa); the truth is the
gait's G (metrics.satisfaction over its segments' steps, each segment an episode). Agreement is the same
policy_agreement as the run's, over the gaits; printed beside the run's own over its wake.

    PYTHONPATH=/work/snap-1307fd8 python docs/runs/issue17/agreement_fixed.py docs/runs/issue17/<runs>.json
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from curripo_core.config import BankConfig, from_dict
from curripo_core.experiments import PROFILES
from curripo_core.metrics import policy_agreement, satisfaction
from curripo_core.pipeline import fit_population_bank
from curripo_core.pool import build_pool
from curripo_core.reward_bank import load_bank
from curripo_core.traversal import segment_competence
from curripo_core.users import Population

MIN_SEGMENTS = 10  # a gait with fewer stored segments is left out


def gaits(pool) -> list[np.ndarray]:
    src = pool.segments.source
    keys = sorted({(int(i), int(k)) for i, k in src if i >= 0})
    groups = [np.flatnonzero((src[:, 0] == i) & (src[:, 1] == k)) for i, k in keys]
    return [g for g in groups if len(g) >= MIN_SEGMENTS]


def main(paths: list[str]) -> None:
    print(
        "| run | gaits | their velocity (m/s) | agreement over the pool's gaits, mean / worst | over the run's wake |"
    )
    print("|---|---|---|---|---|")
    for p in paths:
        t0 = time.perf_counter()
        run = json.loads(Path(p).read_text())
        prof = PROFILES[run["profile"]]
        cfg = from_dict(BankConfig, run["config"]["bank"])
        kappa = float(run["config"]["overrides"].get("lcb_kappa", 0.0))
        pool = build_pool(run["task"], prof.pool)
        summary = fit_population_bank(
            run["task"], run["users"], run["feedback"], run["seed"], prof.pool, None, cfg=cfg, use_cache=True
        )
        if np.max(np.abs(np.array(summary["accuracy"]) - np.array(run["bank"]["accuracy"]))) > 1e-9:
            raise SystemExit(f"{p}: the refitted bank's accuracies differ from the run's: not its bank")
        bank, stats, meta = load_bank(summary["path"])
        pop = Population.from_dict(meta["population"])
        seg = pool.segments
        comp, G, vel = [], [], []
        for g in gaits(pool):
            alive = np.ones(len(g), bool)
            comp.append(segment_competence(bank, stats, seg.obs[g], seg.act[g], alive, cfg.ensemble, kappa)[0])
            G.append(satisfaction(pop, seg.features[g], np.ones(seg.features[g].shape[:2], bool))[0])
            vel.append(float(seg.features[g][..., 0].mean()))
        agr = policy_agreement(np.array(comp), np.array(G))
        own = run["agreement"]
        print(
            f"| {Path(p).stem} | {len(G)} | {min(vel):.2f}-{max(vel):.2f} | {agr['mean']} / {agr['worst']} "
            f"({agr['defined']} users defined) | {own['mean']} / {own['worst']} | ",
            f"<!-- {time.perf_counter() - t0:.0f}s -->",
        )
        sys.stdout.flush()


if __name__ == "__main__":
    main(sys.argv[1:])
