"""IPL (the paper's appendix, Baselines): per user, twin Q-networks, a V-network and an actor on the frozen pool
and that user's labelled pool pairs (curripo_core/ipl.py), the pool's transitions recovered by replaying its
segments (pool.replay_transitions); no reward model, no environment steps. Each user is fitted alone and served
its actor's mean; the served-from-pool table reads the users' bank as for every method."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from ..batched_mlp import MeanPolicy
from ..fit_files import saved_fit
from ..ipl import IPLConfig, fit_ipl, load_ipl, save_ipl
from ..pool import replay_transitions
from .common import Setting, fit_and_measure_by_user, measure_policies


def run(s: Setting) -> dict:
    """Fit IPL one user at a time (fitting users together is no faster on this CPU: docs/performance.md), each
    user's fit resumable (its state saved every ``save_every`` steps, its networks once, in the run's work
    directory) and its actor measured as soon as it is fitted (methods.common.fit_and_measure_by_user), so a
    run resumes by user, and scripts/carry.py carries the measured users into a later session."""
    if s.pool is None or s.prefs is None:
        raise ValueError("IPL learns from the users' labels: the setting must carry the pool and its labels")
    pool, prefs = s.pool, s.prefs
    cfg = IPLConfig(steps=s.prof.ipl_steps)
    s.work.mkdir(parents=True, exist_ok=True)
    replayed: list = []

    def fit_user(u: int) -> tuple[MeanPolicy, float, float]:
        path = s.work / f"ipl_user_{u:03d}.safetensors"
        fit = saved_fit(path, load_ipl, cfg)
        if fit is None:
            if not replayed:
                replayed.extend(replay_transitions(s.task, pool))
                s.log(f"IPL: {cfg.steps:,} steps a user; the pool replayed: {int(replayed[1].sum())} falls")

            def progress(k: int, n: int, losses: dict) -> None:
                s.log(f"IPL user {u} step {k:,}/{n:,}: " + ", ".join(f"{a} {b:.4f}" for a, b in losses.items()))

            fit = fit_ipl(
                pool, replayed[0], replayed[1], prefs, cfg, s.seed, held_out=s.held_out, users=[u],
                state_path=s.work / f"ipl_fit_{u:03d}.pt", progress=progress,
            )  # fmt: skip
            save_ipl(path, fit, cfg, {"user": u})
        s.log(f"IPL user {u}: held-out accuracy {fit.accuracy[0]:.3f}, fit {fit.seconds:.0f}s")
        return MeanPolicy(fit.nets.actor, 0), float(fit.accuracy[0]), fit.seconds

    rows, earlier = fit_and_measure_by_user(s, {"ipl": asdict(cfg), "held_out": s.held_out}, fit_user)
    acc = [r["accuracy"] for r in rows]
    s.log(f"IPL: held-out accuracy mean {np.mean(acc):.3f} (min {np.min(acc):.3f})")
    fit_s = sum(r["fit_s"] for r in rows)
    out = measure_policies(s, [], fit_s)
    out["config"] = {"ipl": asdict(cfg), "held_out": s.held_out}
    out["env_steps"] = 0  # offline: it never steps the environment (the replay re-steps the pool's own steps)
    out["ipl"] = {"held_out_accuracy": [round(float(a), 4) for a in acc], "fit_time_s": round(fit_s, 1)}
    out["earlier_s"] = round(earlier, 1)
    return out
