"""VPL, variational preference learning (Poddar et al. 2024): one latent-conditional reward model for all users.

An encoder q(z | A) reads an annotation context A of ``context`` labelled pairs of one user (both segments'
normalised (s, a) steps and the label, concatenated in order, as the public code does) and gives a Gaussian
over z in R^latent; a decoder r(s, a, z) scores one step (the paper's decoder; the code's scores states only).
Training: Bradley-Terry cross-entropy of the context's pairs under z ~ q(z | A) (reparameterised), plus a KL
to N(0, I) whose weight follows the code's cyclic cosine schedule. A user's latent z_u is the mean of the
encoder's posterior means over disjoint contexts drawn from its own training pairs; its reward is
r(s, a, z_u) z-scored over the pool's steps (Eq. zscore), what PPO reads (:func:`latent_reward`).

Every random draw of step t comes from a generator seeded by (seed, t), so a fit resumed from its saved state
(:func:`fit_vpl` with ``state_path``) ends bit for bit where the uninterrupted fit ends."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .config import BankConfig
from .data import Preferences, Segments
from .fit_files import decided_held_out, pair_accuracy, read_fit, save_state, write_fit
from .reward_bank import SIGMA_FLOOR, held_out_mask, pool_input_stats

__all__ = ["VPLConfig", "VPLFit", "VPLModel", "fit_vpl", "infer_latents", "latent_reward", "load_vpl", "save_vpl"]


@dataclass(frozen=True)
class VPLConfig:
    """The paper's appendix where it speaks (latent 16, context 8, 3-layer width-256 MLPs, 15K Adam steps,
    an annealed KL); the public code where it is silent (lr 1e-3, LeakyReLU(0.2), a cyclic cosine KL weight
    of 4 cycles). Batch: 32 contexts of 8 pairs (256 pairs) a step; the code's 256 contexts (2,048 pairs) cost
    8 times as much a step (docs/decisions.md)."""

    latent: int = 16
    hidden: int = 256
    n_layers: int = 3
    context: int = 8
    """labelled pairs of one user in an annotation context."""
    steps: int = 15_000
    batch_contexts: int = 32
    lr: float = 1e-3
    kl_weight: float = 1.0
    """the KL term's weight at the top of each annealing cycle."""
    kl_cycles: int = 4
    held_out: float = BankConfig.held_out
    """the share of each user's pairs held out: the bank's (BankConfig.held_out; the methods pass the run's),
    the same pairs by reward_bank.held_out_mask."""
    save_every: int = 500
    """steps between saved fit states (resume after a kill)."""

    def __post_init__(self) -> None:
        for name in ("latent", "hidden", "n_layers", "context", "steps", "batch_contexts", "kl_cycles", "save_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= 1_000_000:
                raise ValueError(f"VPLConfig.{name} must be an integer in [1, 1000000], got {v!r}")
        if not (math.isfinite(self.lr) and 0 < self.lr <= 1):
            raise ValueError(f"VPLConfig.lr must lie in (0, 1], got {self.lr!r}")
        if not (math.isfinite(self.kl_weight) and 0 <= self.kl_weight <= 1e3):
            raise ValueError(f"VPLConfig.kl_weight must lie in [0, 1000], got {self.kl_weight!r}")
        if not (math.isfinite(self.held_out) and 0 < self.held_out < 1):
            raise ValueError(f"VPLConfig.held_out must lie in (0, 1), got {self.held_out!r}")

    def kl_at(self, step: int) -> float:
        """The KL weight at ``step``: (cos(pi (t / T - 1)) + 1) / 2 times kl_weight, t = step mod T, T = steps /
        kl_cycles (the code's Annealer, cyclical, baseline 0; it steps per epoch, we per step)."""
        period = max(1, self.steps // self.kl_cycles)
        t = step % period
        return self.kl_weight * (math.cos(math.pi * (t / period - 1)) + 1) / 2


def _mlp(n_in: int, hidden: int, n_layers: int, n_out: int | None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(n_layers):
        layers += [nn.Linear(n_in if i == 0 else hidden, hidden), nn.LeakyReLU(0.2)]
    if n_out is not None:
        layers.append(nn.Linear(hidden, n_out))
    return nn.Sequential(*layers)


class VPLModel(nn.Module):
    """Encoder q(z | A) and decoder r(s, a, z); inputs concat(obs, act) normalised by the pool's statistics
    (buffers, as the bank's)."""

    input_mean: torch.Tensor
    input_std: torch.Tensor

    def __init__(self, obs_dim: int, act_dim: int, length: int, cfg: VPLConfig, seed: int = 0) -> None:
        super().__init__()
        if obs_dim < 1 or act_dim < 0 or length < 1:
            raise ValueError(f"need obs_dim >= 1, act_dim >= 0, length >= 1, got {obs_dim}, {act_dim}, {length}")
        self.obs_dim, self.act_dim, self.length, self.cfg, self.seed = obs_dim, act_dim, length, cfg, int(seed)
        d = obs_dim + act_dim
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            self.encoder = _mlp(cfg.context * (2 * length * d + 1), cfg.hidden, cfg.n_layers, None)
            self.mean_head = nn.Linear(cfg.hidden, cfg.latent)
            self.logvar_head = nn.Linear(cfg.hidden, cfg.latent)
            self.decoder = _mlp(d + cfg.latent, cfg.hidden, cfg.n_layers, 1)
        self.register_buffer("input_mean", torch.zeros(d))
        self.register_buffer("input_std", torch.ones(d))

    def config(self) -> dict:
        return {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "length": self.length,
            "seed": self.seed,
            "vpl": asdict(self.cfg),
        }

    def set_input_stats(self, mean: np.ndarray, std: np.ndarray) -> None:
        std = np.where(np.asarray(std) < 1e-6, 1.0, std)
        self.input_mean.copy_(torch.as_tensor(np.asarray(mean), dtype=torch.float32))
        self.input_std.copy_(torch.as_tensor(std, dtype=torch.float32))

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.input_mean) / self.input_std

    def encode(self, x0: torch.Tensor, x1: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised segments x0, x1 (B, C, L, D) and labels y (B, C) -> posterior mean, log-variance (B, latent)."""
        b = x0.shape[0]
        flat = torch.cat([x0.reshape(b, self.cfg.context, -1), x1.reshape(b, self.cfg.context, -1), y[..., None]], -1)
        h = self.encoder(flat.reshape(b, -1))
        return self.mean_head(h), self.logvar_head(h)

    def step_reward(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """r(s, a, z) of normalised steps x (..., D) under z broadcast to (..., latent) -> (...)."""
        z = z.expand(*x.shape[:-1], z.shape[-1])
        return self.decoder(torch.cat([x, z], -1)).squeeze(-1)

    def pair_logits(self, x0: torch.Tensor, x1: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """sum_t r(x1_t, z) - sum_t r(x0_t, z) for segments (B, C, L, D) under z (B, latent) -> (B, C)."""
        zz = z[:, None, None, :]
        return self.step_reward(x1, zz).sum(-1) - self.step_reward(x0, zz).sum(-1)


@dataclass
class VPLFit:
    """What :func:`fit_vpl` returns."""

    model: VPLModel
    latents: np.ndarray
    """(N, latent) z_u of every user (:func:`infer_latents` over its training pairs)."""
    accuracy: np.ndarray
    """(N,) held-out accuracy of r(., ., z_u) against the oracle labels (a tie counts as wrong)."""
    mu: np.ndarray
    """(N,) mean of r(s, a, z_u) over the pool's steps (Eq. zscore)."""
    sigma: np.ndarray
    """(N,) its std."""
    seconds: float
    """the fit's time, over every process that worked on it (a resumed fit adds the earlier ones')."""
    steps: int


def _pool_tensor(model: VPLModel, pool: Segments) -> torch.Tensor:
    x = torch.from_numpy(np.concatenate([pool.obs, pool.act], -1).astype(np.float32, copy=False))
    return model.normalise(x)


def _usable(prefs: Preferences, held: np.ndarray, u: int) -> np.ndarray:
    """User u's training pairs with a label (not held out, not skipped)."""
    return np.flatnonzero(~held[u] & np.isfinite(prefs.y[u]))


def _contexts(pairs: np.ndarray, context: int, rng: np.random.Generator) -> np.ndarray:
    """Disjoint contexts of ``context`` pairs from ``pairs`` in a seeded order (the remainder filled from the
    start of that order): (n_contexts, context) indices into the preference row."""
    order = rng.permutation(pairs)
    n = max(1, math.ceil(len(order) / context))
    return np.resize(order, n * context).reshape(n, context)


def infer_latents(
    model: VPLModel, pool_x: torch.Tensor, idx0: np.ndarray, idx1: np.ndarray, y: np.ndarray, seed: int
) -> np.ndarray:
    """z of one user from its labelled pairs (idx0, idx1, y: (P,) with finite labels): the mean of the
    encoder's posterior means over disjoint contexts of its pairs -> (latent,)."""
    if len(y) == 0 or not np.all(np.isfinite(y)):
        raise ValueError("infer_latents needs at least one pair, every one labelled")
    ctx = _contexts(np.arange(len(y)), model.cfg.context, np.random.default_rng([int(seed), 0x2A7]))
    with torch.no_grad():
        mean, _ = model.encode(
            pool_x[torch.from_numpy(idx0[ctx])], pool_x[torch.from_numpy(idx1[ctx])], torch.from_numpy(y[ctx])
        )
    return mean.mean(0).numpy().astype(np.float64)


def fit_vpl(
    pool: Segments,
    prefs: Preferences,
    cfg: VPLConfig,
    seed: int,
    state_path: str | os.PathLike | None = None,
    progress: Callable[[int, int, float], None] | None = None,
) -> VPLFit:
    """Fit the encoder and decoder on every user's training pairs, then each user's z_u, held-out accuracy and
    pool statistics. Each step draws ``batch_contexts`` contexts: a user uniformly, then ``context`` distinct
    pairs of its training pairs. Loss: the mean over contexts of the summed BCE of its pairs plus kl_at(step)
    times KL(q(z | A) || N(0, I)) (the code's sums, over the batch: Adam does not see the scale). With
    ``state_path`` the fit saves its state every ``save_every`` steps and resumes from it; the state file is
    removed when the fit ends."""
    t0 = time.perf_counter()
    n, p = prefs.idx0.shape
    held = held_out_mask(n, p, cfg.held_out, seed)
    usable = [_usable(prefs, held, u) for u in range(n)]
    if any(len(ix) < cfg.context for ix in usable):
        worst = min(range(n), key=lambda u: len(usable[u]))
        raise ValueError(
            f"VPL needs at least {cfg.context} labelled training pairs per user (one context); "
            f"user {worst} has {len(usable[worst])}"
        )
    model = VPLModel(pool.obs.shape[-1], pool.act.shape[-1], pool.length, cfg, seed)
    model.set_input_stats(*pool_input_stats(pool))
    pool_x = _pool_tensor(model, pool)
    idx0, idx1 = np.asarray(prefs.idx0, np.int64), np.asarray(prefs.idx1, np.int64)
    y = np.asarray(prefs.y, np.float32)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    start, before = 0, 0.0
    state = Path(state_path) if state_path is not None else None
    if state is not None and state.exists():
        saved = torch.load(state, weights_only=True)
        model.load_state_dict(saved["model"])
        opt.load_state_dict(saved["opt"])
        start, before = int(saved["step"]), float(saved["seconds"])
    loss_v = float("nan")
    for step in range(start, cfg.steps):
        rng = np.random.default_rng([int(seed), 0x7B1, step])
        users = rng.integers(0, n, cfg.batch_contexts)
        pick = np.stack([rng.choice(usable[u], cfg.context, replace=False) for u in users])
        rows = users[:, None]
        x0, x1 = pool_x[torch.from_numpy(idx0[rows, pick])], pool_x[torch.from_numpy(idx1[rows, pick])]
        yy = torch.from_numpy(y[rows, pick])
        mean, logvar = model.encode(x0, x1, yy)
        g = torch.Generator().manual_seed(int(rng.integers(2**62)))
        z = mean + torch.exp(0.5 * logvar) * torch.randn(mean.shape, generator=g)
        bce = nn.functional.binary_cross_entropy_with_logits(model.pair_logits(x0, x1, z), yy, reduction="none")
        kl = -(1 + logvar - mean.pow(2) - logvar.exp()).sum(-1)  # the code's latent_loss: twice the KL
        loss = (bce.sum(-1) + cfg.kl_at(step) * kl).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        loss_v = loss.item()
        if state is not None and (step + 1) % cfg.save_every == 0 and step + 1 < cfg.steps:
            save_state(state, {"model": model.state_dict(), "opt": opt.state_dict(), "step": step + 1,
                               "seconds": before + time.perf_counter() - t0})  # fmt: skip
        if progress is not None and ((step + 1) % cfg.save_every == 0 or step + 1 == cfg.steps):
            progress(step + 1, cfg.steps, loss_v)
    model.eval()
    latents = np.stack([infer_latents(model, pool_x, idx0[u, ix], idx1[u, ix], y[u, ix], seed + u) for u, ix in
                        enumerate(usable)])  # fmt: skip
    accuracy = np.zeros(n)
    with torch.no_grad():
        for u in range(n):
            dec = decided_held_out(prefs, held, u)
            if len(dec):
                zu = torch.from_numpy(latents[u].astype(np.float32))[None]
                lg = model.pair_logits(pool_x[idx0[u, dec]][None], pool_x[idx1[u, dec]][None], zu)[0].numpy()
                accuracy[u] = pair_accuracy(lg, prefs.y_oracle[u, dec])
    mu, sigma = pool_reward_stats(model, pool_x, latents)
    if state is not None:
        state.unlink(missing_ok=True)
    return VPLFit(model, latents, accuracy, mu, sigma, before + time.perf_counter() - t0, cfg.steps)


def pool_reward_stats(model: VPLModel, pool_x: torch.Tensor, latents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (ddof 0) of r(s, a, z_u) over every step of the pool, per user (float64 sums)."""
    steps = pool_x.reshape(-1, pool_x.shape[-1])
    mu, sigma = np.zeros(len(latents)), np.zeros(len(latents))
    with torch.no_grad():
        for u, zu in enumerate(latents):
            zt = torch.from_numpy(zu.astype(np.float32))
            r = torch.cat([model.step_reward(steps[i : i + 65536], zt) for i in range(0, len(steps), 65536)]).double()
            mu[u], sigma[u] = float(r.mean()), float(r.std(unbiased=False))
    return mu, sigma


def latent_reward(model: VPLModel, z: np.ndarray, mu: float, sigma: float):
    """r(s, a, z) z-scored over the pool, (r - mu) / sigma (Eq. zscore), as a PPO reward function
    ``(obs (B, D), act (B, A), features) -> (B,)`` float64, the bank's ``user_reward`` shape."""
    zt = torch.from_numpy(np.asarray(z, np.float32))
    scale = max(float(sigma), SIGMA_FLOOR)

    def reward(obs: np.ndarray, act: np.ndarray, features: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(np.concatenate([obs, act], -1).astype(np.float32, copy=False))
        with torch.no_grad():
            r = model.step_reward(model.normalise(x), zt).double().numpy()
        return (r - mu) / scale

    return reward


def save_vpl(path: str | os.PathLike, fit: VPLFit, meta: dict | None = None) -> None:
    """The fitted model, every user's z_u and pool statistics and its accuracy as one safetensors file,
    written atomically."""
    extra = {k: torch.from_numpy(np.ascontiguousarray(getattr(fit, k))) for k in ("latents", "mu", "sigma", "accuracy")}
    write_fit(
        path, "curripo.vpl", {**fit.model.state_dict(), **extra}, config=fit.model.config(),
        meta={**(meta or {}), "seconds": fit.seconds, "steps": fit.steps},
    )  # fmt: skip


def load_vpl(path: str | os.PathLike) -> tuple[VPLFit, dict]:
    """Read a file :func:`save_vpl` wrote -> (the fit, its meta)."""
    tensors, fields = read_fit(path, "curripo.vpl", "a VPL model file")
    c, meta = fields["config"], fields["meta"]
    model = VPLModel(c["obs_dim"], c["act_dim"], c["length"], VPLConfig(**c["vpl"]), c["seed"])
    extra = {k: tensors.pop(k).numpy() for k in ("latents", "mu", "sigma", "accuracy")}
    model.load_state_dict(tensors)
    model.eval()
    lat, acc, mu, sigma = extra["latents"], extra["accuracy"], extra["mu"], extra["sigma"]
    return VPLFit(model, lat, acc, mu, sigma, meta["seconds"], meta["steps"]), meta
