"""CPL (the paper's appendix, Baselines): behaviour cloning on the pool, then each user's contrastive
fine-tuning on its own labelled pool pairs (curripo_core/cpl.py); no reward model, no environment steps.
Each user is served its own actor; the served-from-pool table reads the users' bank as for every method."""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from ..batched_mlp import MeanPolicy
from ..cpl import CPLConfig, fit_cpl, load_cpl, save_cpl
from .common import Setting
from .rm import measure_policies


def run(s: Setting) -> dict:
    """Fit CPL (resumable: its state is saved every ``save_every`` updates, the fitted actors once, in the run's
    work directory), then measure every user's own actor."""
    if s.pool is None or s.prefs is None:
        raise ValueError("CPL learns from the users' labels: the setting must carry the pool and its labels")
    cfg = CPLConfig(bc_steps=s.prof.cpl_bc_steps, steps=s.prof.cpl_steps)
    s.work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    path = s.work / "cpl.safetensors"
    if path.exists():
        fit, have, _ = load_cpl(path)
        if have != cfg:
            raise ValueError(f"{path} was fitted with {asdict(have)}, this run asks for {asdict(cfg)}")
    else:
        s.log(
            f"CPL: {cfg.bc_steps:,} behaviour-cloning and {cfg.steps:,} fine-tuning updates, "
            f"{s.prefs.n_users} users ..."
        )
        fit = fit_cpl(
            s.pool, s.prefs, cfg, s.seed, state_path=s.work / "cpl_fit.pt", held_out=s.held_out,
            progress=lambda phase, k, n, loss: s.log(f"CPL {phase} {k:,}/{n:,}: loss {loss:.4f}"),
        )  # fmt: skip
        save_cpl(path, fit, cfg, {"users": s.prefs.n_users})
    s.log(
        f"CPL: held-out accuracy mean {np.mean(fit.accuracy):.3f} (min {np.min(fit.accuracy):.3f}), "
        f"fit {fit.seconds:.0f}s"
    )
    policies = [MeanPolicy(fit.actors, u) for u in range(s.pop.n_users)]
    out = measure_policies(s, policies, time.perf_counter() - t0)
    out["config"] = {"cpl": asdict(cfg), "held_out": s.held_out}
    out["env_steps"] = 0  # offline: it never steps the environment
    out["cpl"] = {"held_out_accuracy": [round(float(a), 4) for a in fit.accuracy], "fit_time_s": round(fit.seconds, 1)}
    return out
