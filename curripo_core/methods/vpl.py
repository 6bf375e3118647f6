"""VPL (the paper's appendix, Baselines): one latent-conditional reward model fitted on every user's pool
labels (curripo_core/vpl.py), each user's latent z_u from its own labelled pairs, then the same per-user PPO
from pi_0 as RM (methods.rm.per_user_ppo: same seeds, same budget) on r(., ., z_u) z-scored over the pool. The
code's offline IQL is replaced by PPO, as the paper does."""

from __future__ import annotations

import time
from dataclasses import asdict, replace

import numpy as np

from ..policy import make_pi0
from ..vpl import VPLConfig, fit_vpl, latent_reward, load_vpl, save_vpl
from .common import Setting
from .rm import per_user_ppo


def run(s: Setting) -> dict:
    """Fit VPL (resumable: its fit state is saved every ``save_every`` steps and the fitted model once, in the
    run's work directory), then PPO per user on its conditioned reward."""
    if s.pool is None or s.prefs is None:
        raise ValueError("VPL learns from the users' labels: the setting must carry the pool and its labels")
    cfg = VPLConfig(steps=s.prof.vpl_steps, held_out=s.held_out)
    s.work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    path = s.work / "vpl.safetensors"
    if path.exists():
        fit, _ = load_vpl(path)
        if asdict(fit.model.cfg) != asdict(cfg):
            raise ValueError(f"{path} was fitted with {asdict(fit.model.cfg)}, this run asks for {asdict(cfg)}")
    else:
        s.log(f"VPL: fitting one latent model on {s.prefs.n_users} users' labels, {cfg.steps:,} steps ...")
        fit = fit_vpl(
            s.pool, s.prefs, cfg, s.seed, state_path=s.work / "vpl_fit.pt",
            progress=lambda k, n, loss: s.log(f"VPL step {k:,}/{n:,}: loss {loss:.3f}"),
        )  # fmt: skip
        save_vpl(path, fit, {"users": s.prefs.n_users})
    s.log(
        f"VPL: held-out accuracy mean {np.mean(fit.accuracy):.3f} (min {np.min(fit.accuracy):.3f}), "
        f"fit {fit.seconds:.0f}s"
    )
    ppo = replace(s.ppo_cfg, rnd_coef=0.0, kl_beta=0.0)
    pi0 = make_pi0(s.bank.obs_dim, s.bank.act_dim, s.ppo_cfg, s.seed)
    out = per_user_ppo(s, lambda u: latent_reward(fit.model, fit.latents[u], fit.mu[u], fit.sigma[u]), ppo, pi0, t0)
    out["config"]["vpl"] = asdict(cfg)
    out["vpl"] = {
        "held_out_accuracy": [round(float(a), 4) for a in fit.accuracy],
        "fit_time_s": round(fit.seconds, 1),
        "latents": np.round(fit.latents, 4).tolist(),
    }
    return out
