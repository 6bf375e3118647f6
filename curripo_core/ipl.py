"""IPL, inverse preference learning (Hejna & Sadigh 2023), its IQL form (the public code's `ipl_iql.py`): per user,
twin Q-networks, a V-network and an actor on the frozen pool, with no reward model.

The implicit reward of a step is r = Q(s, a) - gamma (1 - done) V(s'); a pair's logit is the sum of r over the
second segment minus the first, trained by Bradley-Terry cross-entropy on the user's labels, plus the chi^2
regulariser c E[r^2]; V by IQL's expectile regression (tau) on the min of the target Qs; the actor, a Gaussian
around a tanh mean with a state-independent log-std, by advantage-weighted regression (temperature beta,
weights clipped). As the code: every batch joins the user's labelled pairs (their steps and s') with pool
transitions drawn uniformly, each loss weighting the two halves equally (its *_replay_weight 0.5); V(s') is
clipped to +-1 / (c (1 - gamma)); target Qs by Polyak averaging. Every user's networks are rows of batched
networks, trained together (disjoint parameters, Adam), and user u's draws of step t come from a generator
seeded by (seed, u, t), so a fit resumed from its saved state ends bit for bit where the uninterrupted one ends,
and a user fitted alone draws what it draws beside others."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .batched_mlp import BatchedMLP
from .config import BankConfig
from .data import Preferences, Segments
from .fit_files import decided_held_out, fit_users, pair_accuracy, read_fit, save_state, write_fit
from .reward_bank import held_out_mask

__all__ = ["IPLConfig", "IPLFit", "IPLNets", "expectile_loss", "fit_ipl", "load_ipl", "save_ipl"]


@dataclass(frozen=True)
class IPLConfig:
    """The paper's appendix (two hidden layers of 256, 60K steps per user, expectile 0.7, beta 1/3) and the
    public code's gym-locomotion configuration (chi^2 0.5, Polyak 0.005, lr 3e-4, gamma 0.99, weights clipped at
    100, log-std in [-5, 2], 256 pool transitions and 8 labelled pairs a step, actions pulled in from +-1 by
    1e-5: its `action_eps`)."""

    hidden: int = 256
    n_layers: int = 2
    steps: int = 60_000
    pairs: int = 8
    replay: int = 256
    gamma: float = 0.99
    tau: float = 0.005
    chi2: float = 0.5
    expectile: float = 0.7
    beta: float = 1 / 3
    clip: float = 100.0
    lr: float = 3e-4
    action_eps: float = 1e-5
    save_every: int = 1000

    def __post_init__(self) -> None:
        for name in ("hidden", "n_layers", "steps", "pairs", "replay", "save_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= 10_000_000:
                raise ValueError(f"IPLConfig.{name} must be an integer in [1, 10000000], got {v!r}")
        bounds = {"gamma": (0, 1), "tau": (0, 1), "chi2": (0, 100), "expectile": (0, 1), "beta": (0, 100),
                  "clip": (0, 1e6), "lr": (0, 1), "action_eps": (0, 0.1)}  # fmt: skip
        for name, (lo, hi) in bounds.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and lo < v <= hi):
                raise ValueError(f"IPLConfig.{name} must lie in ({lo}, {hi}], got {v!r}")
        if self.gamma >= 1 or self.expectile >= 1:
            raise ValueError("IPLConfig.gamma and IPLConfig.expectile must be below 1")


def expectile_loss(v: torch.Tensor, target: torch.Tensor, expectile: float) -> torch.Tensor:
    """IQL's asymmetric squared loss |expectile - 1[target < v]| (target - v)^2, elementwise."""
    diff = target - v
    return torch.abs(expectile - (diff < 0).float()) * diff.square()


class IPLNets(nn.Module):
    """Every user's networks as rows: q (2N rows: user u's twins at u and N + u), target q, v, the actor's
    tanh mean, and its log-std (N, A)."""

    def __init__(self, n: int, obs_dim: int, act_dim: int, cfg: IPLConfig, seed: int = 0) -> None:
        super().__init__()
        h, k = cfg.hidden, cfg.n_layers
        self.n, self.obs_dim, self.act_dim = n, obs_dim, act_dim
        self.q = BatchedMLP(2 * n, obs_dim + act_dim, 1, h, k, seed=seed)
        with torch.no_grad():  # the twins start apart (the code's ensemble draws each member)
            self.q.load_state_dict(_twins(self.q, n, obs_dim + act_dim, h, k, seed))
        self.q_target = BatchedMLP(2 * n, obs_dim + act_dim, 1, h, k, seed=seed)
        self.q_target.load_state_dict(self.q.state_dict())
        self.q_target.requires_grad_(False)
        self.v = BatchedMLP(n, obs_dim, 1, h, k, seed=seed + 2)
        self.actor = BatchedMLP(n, obs_dim, act_dim, h, k, out="tanh", seed=seed + 3)
        self.log_std = nn.Parameter(torch.zeros(n, act_dim))

    def set_input_stats(self, obs_mean, obs_std, act_mean, act_std) -> None:
        oa_mean, oa_std = np.concatenate([obs_mean, act_mean]), np.concatenate([obs_std, act_std])
        for net in (self.q, self.q_target):
            net.set_input_stats(oa_mean, oa_std)
        for net in (self.v, self.actor):
            net.set_input_stats(obs_mean, obs_std)

    def qs(self, obs: torch.Tensor, act: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Both twins' Q (2, N, B) of obs (N, B, D), act (N, B, A)."""
        x = torch.cat([obs, act], -1).repeat(2, 1, 1)
        return (self.q_target if target else self.q)(x).squeeze(-1).view(2, self.n, -1)


def _twins(q: BatchedMLP, n: int, in_dim: int, hidden: int, layers: int, seed: int) -> dict:
    other = BatchedMLP(1, in_dim, 1, hidden, layers, seed=seed + 1)
    state = q.state_dict()
    for key, val in other.state_dict().items():
        if key.startswith(("weights", "biases")):
            state[key][n:] = val[0]
    return state


@dataclass
class IPLFit:
    nets: IPLNets
    accuracy: np.ndarray
    """(N,) held-out accuracy of each user's implicit reward (summed over a segment, both twins' mean) on the
    bank's held-out pairs against the oracle."""
    seconds: float


def _pair_reward(nets: IPLNets, cfg: IPLConfig, obs, act, nobs, disc) -> torch.Tensor:
    """The implicit reward Q - gamma (1 - done) V(s') (2, N, B) with V(s') clipped, as the critic's loss reads it."""
    lim = 1.0 / (cfg.chi2 * (1 - cfg.gamma))
    with torch.no_grad():
        next_v = nets.v(nobs).squeeze(-1).clamp(-lim, lim)
    return nets.qs(obs, act) - disc * next_v


def fit_ipl(
    pool: Segments,
    next_obs: np.ndarray,
    terminated: np.ndarray,
    prefs: Preferences,
    cfg: IPLConfig,
    seed: int,
    state_path: str | os.PathLike | None = None,
    progress: Callable[[int, int, dict], None] | None = None,
    held_out: float = BankConfig.held_out,
    users: Sequence[int] | None = None,
) -> IPLFit:
    """Train the IPL networks of the users ``users`` (default: all of ``prefs``' rows; row j of the fit is
    user ``users[j]``) on their labelled training pairs (the bank's split) and the pool's transitions
    (``next_obs``, ``terminated``: pool.replay_transitions). Each user's draws come from its own generator,
    seeded by (seed, user, step), so a user's fit does not depend on which other users share its batch.
    ``progress(step, steps, losses)`` every ``save_every`` steps; with ``state_path`` the fit saves its state
    there as often and resumes from it, removing it when the fit ends."""
    t0 = time.perf_counter()
    ids = fit_users(prefs, users)
    n, p = len(ids), prefs.idx0.shape[1]
    m, length, d = pool.obs.shape
    if next_obs.shape != pool.obs.shape or terminated.shape != (m, length):
        raise ValueError(f"transitions {next_obs.shape}, {terminated.shape} do not match the pool's {pool.obs.shape}")
    held = held_out_mask(prefs.n_users, p, held_out, seed)[ids]
    prefs = prefs.rows(ids)
    labelled = [np.flatnonzero(~held[j] & np.isfinite(prefs.y[j])) for j in range(n)]
    if any(len(ix) == 0 for ix in labelled):
        empty = ids[[len(i) for i in labelled].index(0)]
        raise ValueError(f"IPL needs at least one labelled training pair per user; user {empty} has none")
    lim = 1 - cfg.action_eps
    obs = torch.from_numpy(np.asarray(pool.obs, np.float32))
    act = torch.from_numpy(np.clip(np.asarray(pool.act, np.float32), -lim, lim))
    nobs = torch.from_numpy(np.asarray(next_obs, np.float32))
    disc = torch.from_numpy((cfg.gamma * (1.0 - terminated)).astype(np.float32))
    nets = IPLNets(n, d, pool.act.shape[-1], cfg, seed)
    flat_o, flat_a = pool.obs.reshape(-1, d), pool.act.reshape(-1, pool.act.shape[-1])
    nets.set_input_stats(flat_o.mean(0), flat_o.std(0), flat_a.mean(0), flat_a.std(0))
    opt_q = torch.optim.Adam(nets.q.parameters(), lr=cfg.lr)
    opt_v = torch.optim.Adam(nets.v.parameters(), lr=cfg.lr)
    opt_pi = torch.optim.Adam([*nets.actor.parameters(), nets.log_std], lr=cfg.lr)
    opts = {"q": opt_q, "v": opt_v, "pi": opt_pi}
    state = Path(state_path) if state_path is not None else None
    start, before = 0, 0.0
    if state is not None and state.exists():
        saved = torch.load(state, weights_only=True)
        nets.load_state_dict(saved["nets"])
        for k, o in opts.items():
            o.load_state_dict(saved[k])
        start, before = int(saved["step"]), float(saved["seconds"])
    idx0, idx1 = np.asarray(prefs.idx0, np.int64), np.asarray(prefs.idx1, np.int64)
    y = torch.from_numpy(np.asarray(prefs.y, np.float32))
    rows = np.arange(n)[:, None]
    fb = 2 * cfg.pairs * length  # labelled steps of a user's batch, then cfg.replay pool steps
    log_std_lo, log_std_hi = -5.0, 2.0
    for step in range(start, cfg.steps):
        rngs = [np.random.default_rng([seed, 0x1B1, u, step]) for u in ids]
        pick = np.stack([r.choice(ix, cfg.pairs) for r, ix in zip(rngs, labelled)])  # (N, pairs)
        segs = torch.from_numpy(np.concatenate([idx0[rows, pick], idx1[rows, pick]], 1))  # (N, 2 pairs)
        flat = torch.from_numpy(np.stack([r.integers(0, m * length, cfg.replay) for r in rngs]))
        ri, rt = flat // length, flat % length

        o, a, no, dc = (torch.cat([x[segs].reshape(n, fb, *x.shape[2:]), x[ri, rt]], 1) for x in (obs, act, nobs, disc))
        yy = y[rows, pick]

        def halves(x: torch.Tensor) -> torch.Tensor:  # (..., N, B) -> (..., N): labelled and replay halves
            return 0.5 * x[..., :fb].mean(-1) + 0.5 * x[..., fb:].mean(-1)

        with torch.no_grad():
            target_q = nets.qs(o, a, target=True).min(0).values  # (N, B)
        v_loss = halves(expectile_loss(nets.v(o).squeeze(-1), target_q, cfg.expectile)).sum()
        opt_v.zero_grad(set_to_none=True)
        v_loss.backward()
        opt_v.step()
        r = _pair_reward(nets, cfg, o, a, no, dc)  # (2, N, B)
        seg_r = r[..., :fb].reshape(2, n, 2, cfg.pairs, length).sum(-1)  # (2, N, 2, pairs)
        logits = seg_r[:, :, 1] - seg_r[:, :, 0]
        bce = nn.functional.binary_cross_entropy_with_logits(logits, yy.expand(2, -1, -1), reduction="none")
        q_loss = bce.mean((0, 2)).sum() + cfg.chi2 * halves(r.square()).mean(0).sum()
        opt_q.zero_grad(set_to_none=True)
        q_loss.backward()
        opt_q.step()
        with torch.no_grad():
            adv = target_q - nets.v(o).squeeze(-1)
            w = torch.exp(adv / cfg.beta).clamp(max=cfg.clip)
        mean = nets.actor(o)
        log_std = nets.log_std.clamp(log_std_lo, log_std_hi)[:, None, :]
        nll = (0.5 * ((a - mean) / log_std.exp()).square() + log_std + 0.5 * math.log(2 * math.pi)).sum(-1)
        pi_loss = halves(w * nll).sum()
        opt_pi.zero_grad(set_to_none=True)
        pi_loss.backward()
        opt_pi.step()
        with torch.no_grad():
            for pt, pq in zip(nets.q_target.parameters(), nets.q.parameters()):
                pt.lerp_(pq, cfg.tau)
        if (step + 1) % cfg.save_every == 0:
            if state is not None and step + 1 < cfg.steps:
                save_state(state, {"nets": nets.state_dict(), **{k: o.state_dict() for k, o in opts.items()},
                                   "step": step + 1, "seconds": before + time.perf_counter() - t0})  # fmt: skip
            if progress is not None:
                losses = {"v": v_loss.item() / n, "q": q_loss.item() / n, "pi": pi_loss.item() / n}
                progress(step + 1, cfg.steps, losses)
    acc = np.zeros(n)
    with torch.no_grad():
        for u in range(n):
            dec = decided_held_out(prefs, held, u)
            if len(dec):
                r0, r1 = (segment_rewards(nets, cfg, obs, act, nobs, disc, u, ix[u, dec]) for ix in (idx0, idx1))
                acc[u] = pair_accuracy(r1 - r0, prefs.y_oracle[u, dec])
    if state is not None:
        state.unlink(missing_ok=True)
    return IPLFit(nets, acc, before + time.perf_counter() - t0)


def segment_rewards(nets: IPLNets, cfg: IPLConfig, obs, act, nobs, disc, user: int, segs: np.ndarray) -> np.ndarray:
    """User ``user``'s implicit reward summed over each segment ``segs`` (both twins' mean) -> (len(segs),); only
    that user's rows of the networks run."""
    n, k, length = nets.n, len(segs), obs.shape[1]
    idx = torch.from_numpy(np.asarray(segs, np.int64))

    def grab(a: torch.Tensor) -> torch.Tensor:
        return a[idx].reshape(1, k * length, *a.shape[2:])

    o, a, no, dc = grab(obs), grab(act), grab(nobs), grab(disc)
    lim = 1.0 / (cfg.chi2 * (1 - cfg.gamma))
    with torch.no_grad():
        next_v = nets.v(no, rows=slice(user, user + 1)).squeeze(-1).clamp(-lim, lim)
        oa = torch.cat([o, a], -1)
        q = [nets.q(oa, rows=slice(r, r + 1)).squeeze(-1) for r in (user, n + user)]
        r = (q[0] + q[1]) / 2 - dc * next_v
    return r.reshape(k, length).sum(-1).numpy()


def save_ipl(path: str | os.PathLike, fit: IPLFit, cfg: IPLConfig, meta: dict | None = None) -> None:
    """Every user's networks (the served actor among them), its accuracy and the config, atomically."""
    write_fit(
        path, "curripo.ipl", {**fit.nets.state_dict(), "accuracy": torch.from_numpy(fit.accuracy)},
        shape={"n": fit.nets.n, "obs_dim": fit.nets.obs_dim, "act_dim": fit.nets.act_dim}, config=asdict(cfg),
        meta={**(meta or {}), "seconds": fit.seconds},
    )  # fmt: skip


def load_ipl(path: str | os.PathLike) -> tuple[IPLFit, IPLConfig, dict]:
    """Read a file :func:`save_ipl` wrote -> (the fit, its config, its meta)."""
    tensors, fields = read_fit(path, "curripo.ipl", "an IPL networks file")
    shape, cfg = fields["shape"], IPLConfig(**fields["config"])
    nets = IPLNets(shape["n"], shape["obs_dim"], shape["act_dim"], cfg)
    acc = tensors.pop("accuracy").numpy()
    nets.load_state_dict(tensors)
    return IPLFit(nets, acc, fields["meta"]["seconds"]), cfg, fields["meta"]
