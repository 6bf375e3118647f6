"""IPL (the paper's appendix, Baselines): per user, twin Q-networks, a V-network and an actor on the frozen pool
and that user's labelled pool pairs (curripo_core/ipl.py), the pool's transitions recovered by replaying its
segments (pool.replay_transitions); no reward model, no environment steps. Each user is fitted alone and served
its actor's mean; the served-from-pool table reads the users' bank as for every method."""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from ..batched_mlp import MeanPolicy
from ..ipl import IPLConfig, fit_ipl, load_ipl, save_ipl
from ..pool import replay_transitions
from .common import Setting, measure_policies, measure_rows, measured_row


def run(s: Setting) -> dict:
    """Fit IPL one user at a time (fitting users together is no faster on this CPU: docs/performance.md), each
    user's fit resumable (its state saved every ``save_every`` steps, its networks once, in the run's work
    directory) and its actor measured as soon as it is fitted (methods.common.measure_rows), so a run resumes
    by user, and scripts/carry.py carries the measured users into a later session."""
    if s.pool is None or s.prefs is None:
        raise ValueError("IPL learns from the users' labels: the setting must carry the pool and its labels")
    cfg = IPLConfig(steps=s.prof.ipl_steps)
    s.work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    replayed: list = []
    earlier = 0.0
    for u in range(s.pop.n_users):
        row = measured_row(s.work, u)
        if row is not None:
            earlier += row["fit_s"] + row["measure_s"]
            continue
        path = s.work / f"ipl_user_{u:03d}.safetensors"
        if path.exists():
            fit, have, _ = load_ipl(path)
            if have != cfg:
                raise ValueError(f"{path} was fitted with {asdict(have)}, this run asks for {asdict(cfg)}")
        else:
            if not replayed:
                replayed = list(replay_transitions(s.task, s.pool))
                s.log(f"IPL: {cfg.steps:,} steps a user; the pool replayed: {int(replayed[1].sum())} falls")

            def progress(k: int, n: int, losses: dict, u: int = u) -> None:
                s.log(f"IPL user {u} step {k:,}/{n:,}: " + ", ".join(f"{a} {b:.4f}" for a, b in losses.items()))

            fit = fit_ipl(
                s.pool, replayed[0], replayed[1], s.prefs, cfg, s.seed, held_out=s.held_out, users=[u],
                state_path=s.work / f"ipl_fit_{u:03d}.pt", progress=progress,
            )  # fmt: skip
            save_ipl(path, fit, cfg, {"user": u})
        s.log(f"IPL user {u}: held-out accuracy {fit.accuracy[0]:.3f}, fit {fit.seconds:.0f}s")
        measure_rows(
            s, {u: MeanPolicy(fit.nets.actor, 0)}, {u: {"accuracy": float(fit.accuracy[0]), "fit_s": fit.seconds}}
        )
    rows = [measured_row(s.work, u) or {} for u in range(s.pop.n_users)]
    acc = [r["accuracy"] for r in rows]
    s.log(f"IPL: held-out accuracy mean {np.mean(acc):.3f} (min {np.min(acc):.3f})")
    out = measure_policies(s, [], time.perf_counter() - t0 + earlier)
    out["config"] = {"ipl": asdict(cfg), "held_out": s.held_out}
    out["env_steps"] = 0  # offline: it never steps the environment (the replay re-steps the pool's own steps)
    out["ipl"] = {
        "held_out_accuracy": [round(float(a), 4) for a in acc],
        "fit_time_s": round(sum(r["fit_s"] for r in rows), 1),
    }
    out["earlier_s"] = round(earlier, 1)
    return out
