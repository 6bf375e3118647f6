"""Read a finished traversal's wake again through an ensemble bank: what would Eq. serve have given, and how
well would competence have agreed with the truth, had each user's competence been its K members' lower
bound (issue 17, part 2)? Separates the bound's effect on *serving* from its effect on the traversal's
choices (which only a new traversal measures).

    python scripts/rescore_wake.py RUN_JSON WORK_DIR --ensemble K --kappas 0,0.5,1,2 [--data-dir data]

RUN_JSON is a `curripo run` result, WORK_DIR its work directory (runs/<out>/<name>, with ckpt_*.safetensors).
The ensemble bank is the run's own bank setting with ``ensemble=K`` (fitted once and cached beside the
pool, seeded like the run's). Every checkpoint is probed with the traversal's own probe seeds, so the
single-model row this prints first re-derives the run's comp table (a check, printed as max |diff|).
G of every checkpoint is the run's own G_nodes. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from curripo_core.config import BankConfig, from_dict
from curripo_core.experiments import PROFILES
from curripo_core.metrics import policy_agreement, welfare
from curripo_core.pipeline import fit_population_bank
from curripo_core.policy import load_checkpoint
from curripo_core.pool import build_pool
from curripo_core.reward_bank import load_bank, member_bound
from curripo_core.traversal import TraversalConfig, probe_segments, segment_competence, serve


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_json", type=Path)
    ap.add_argument("work_dir", type=Path)
    ap.add_argument("--ensemble", type=int, default=5)
    ap.add_argument("--kappas", default="0,0.5,1,2")
    ap.add_argument("--data-dir", default=None)
    a = ap.parse_args()
    t0 = time.perf_counter()
    run = json.loads(a.run_json.read_text())
    if run["config"]["bank"].get("ensemble", 1) != 1 or "follow" in run:
        raise SystemExit("rescore_wake reads runs of one frozen model per user (no --bank ensemble, no --follow)")
    prof = PROFILES[run["profile"]]
    tcfg = TraversalConfig(**run["config"]["traversal"])
    bank_cfg = from_dict(BankConfig, run["config"]["bank"])
    pool = build_pool(run["task"], prof.pool, a.data_dir)
    K = a.ensemble
    ens = fit_population_bank(
        run["task"], run["users"], run["feedback"], run["seed"], prof.pool, a.data_dir,
        cfg=replace(bank_cfg, ensemble=K), use_cache=True,
    )  # fmt: skip
    ebank, estats, _ = load_bank(ens["path"])
    sbank, sstats, _ = load_bank(run["bank"]["path"])
    G = np.array(run["G_nodes"])
    members, single = [], []
    for node in run["wake"]:
        w = node["checkpoint"]
        pol, _ = load_checkpoint(a.work_dir / f"ckpt_{w:04d}.safetensors")
        obs, act, alive = probe_segments(
            pool.task, pol, tcfg.probe_episodes, tcfg.probe_steps, run["seed"] * 7919 + w, pool.segments.length
        )
        members.append(segment_competence(ebank, estats, obs, act, alive)[0])  # (N*K,): each model's own
        single.append(segment_competence(sbank, sstats, obs, act, alive)[0])
    pm, single_t = np.array(members), np.array(single)
    check = float(np.abs(single_t - np.array(run["comp"])).max())
    idx = np.arange(run["users"])

    def row(comp: np.ndarray) -> dict:
        agr = policy_agreement(comp, G)
        served = serve(comp)
        return {
            **{k: round(v, 4) for k, v in welfare(G[served, idx]).items()},
            "agreement_mean": agr["mean"],
            "agreement_worst": agr["worst"],
            "mean_serve_regret": agr["mean_serve_regret"],
            "served": served.tolist(),
        }

    spread = np.array([member_bound(r, K, 0.0) - member_bound(r, K, 1.0) for r in pm])  # (W, N) member std
    out = {
        "run": a.run_json.name,
        "ensemble": K,
        "bank": ens["path"],
        "ensemble_accuracy_mean": round(float(np.mean(ens["accuracy"])), 4),
        "rederived_comp_max_abs_diff": check,
        "single_model": row(single_t),
        "by_kappa": {
            k: row(np.clip(np.array([member_bound(r, K, float(k)) for r in pm]), 0, 1)) for k in a.kappas.split(",")
        },
        "oracle_serve": {k: round(v, 4) for k, v in welfare(G.max(axis=0)).items()},
        "member_std_mean": round(float(spread.mean()), 4),
        "member_std_at_served_single": round(float(spread[serve(single_t), idx].mean()), 4),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
