"""IPL (the paper's appendix, Baselines): per user, twin Q-networks, a V-network and an actor on the frozen pool
and that user's labelled pool pairs (curripo_core/ipl.py), the pool's transitions recovered by replaying its
segments (pool.replay_transitions); no reward model, no environment steps. Each user is served its actor's
mean; the served-from-pool table reads the users' bank as for every method."""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from ..batched_mlp import MeanPolicy
from ..ipl import IPLConfig, fit_ipl, load_ipl, save_ipl
from ..pool import replay_transitions
from .common import Setting
from .rm import measure_policies


def run(s: Setting) -> dict:
    """Fit IPL (resumable: its state is saved every ``save_every`` steps and the fitted networks once, in the
    run's work directory), then measure every user's actor."""
    if s.pool is None or s.prefs is None:
        raise ValueError("IPL learns from the users' labels: the setting must carry the pool and its labels")
    cfg = IPLConfig(steps=s.prof.ipl_steps)
    s.work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    path = s.work / "ipl.safetensors"
    if path.exists():
        fit, have, _ = load_ipl(path)
        if have != cfg:
            raise ValueError(f"{path} was fitted with {asdict(have)}, this run asks for {asdict(cfg)}")
    else:
        next_obs, terminated = replay_transitions(s.task, s.pool)
        s.log(f"IPL: {cfg.steps:,} steps, {s.prefs.n_users} users; the pool replayed: {int(terminated.sum())} falls")

        def progress(k: int, n: int, losses: dict) -> None:
            s.log(f"IPL step {k:,}/{n:,}: " + ", ".join(f"{a} {b:.4f}" for a, b in losses.items()))

        fit = fit_ipl(
            s.pool, next_obs, terminated, s.prefs, cfg, s.seed, state_path=s.work / "ipl_fit.pt", progress=progress,
            held_out=s.held_out,
        )  # fmt: skip
        save_ipl(path, fit, cfg, {"users": s.prefs.n_users})
    s.log(
        f"IPL: held-out accuracy mean {np.mean(fit.accuracy):.3f} (min {np.min(fit.accuracy):.3f}), "
        f"fit {fit.seconds:.0f}s"
    )
    policies = [MeanPolicy(fit.nets.actor, u) for u in range(s.pop.n_users)]
    out = measure_policies(s, policies, time.perf_counter() - t0)
    out["config"] = {"ipl": asdict(cfg), "held_out": s.held_out}
    out["env_steps"] = 0  # offline: it never steps the environment (the replay re-steps the pool's own steps)
    out["ipl"] = {"held_out_accuracy": [round(float(a), 4) for a in fit.accuracy], "fit_time_s": round(fit.seconds, 1)}
    return out
