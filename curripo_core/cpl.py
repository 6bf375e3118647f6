"""CPL, contrastive preference learning (Hejna et al. 2024): a policy per user from its preference pairs, with
no reward model and no environment interaction.

Phase 1 behaviour-clones one actor on every pool segment; phase 2 copies it to every user and fine-tunes each
copy on that user's pairs with the biased contrastive objective. The actor is the public code's: an MLP whose
tanh output is the mean of a unit-variance Gaussian, so 2 log pi(a | s) = -||mu(s) - a||^2 up to a constant (its
ContinuousMLPActor with the MSE log-likelihood), finite for the pool's actions at exactly +-1. With
S = alpha * sum_t log pi(a_t | s_t) over a segment, a pair's loss is y * -log sig(S1 - b S0) + (1 - y) *
-log sig(S0 - b S1), y = 1 when the second segment (xi^1) is preferred, b the conservative bias.

Every user's copy is one slice of a batched network (weights (N, in, out)); their parameters are disjoint and
Adam is elementwise, so fine-tuning them together is fine-tuning each alone. Behaviour cloning's draws of a
step come from a generator seeded by (seed, phase, step), user u's fine-tuning draws from one seeded by (seed, u,
step), so a fit resumed from its saved state ends bit for bit where the uninterrupted fit ends, and a user
fine-tuned alone draws what it draws beside others."""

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

__all__ = ["CPLConfig", "CPLFit", "behaviour_clone", "cpl_loss", "fit_cpl", "load_cpl", "save_cpl"]


@dataclass(frozen=True)
class CPLConfig:
    """The paper's appendix (two hidden layers of 256, 15K BC updates, 45K fine-tuning updates per user,
    alpha 0.1, bias 0.5, batch 96 pairs) and the public code where it is silent (Adam lr 1e-4, dropout 0.25 on
    the actor, tanh output, a fresh optimiser for fine-tuning with a linear warm-up of 10K updates)."""

    hidden: int = 256
    n_layers: int = 2
    dropout: float = 0.25
    bc_steps: int = 15_000
    steps: int = 45_000
    batch: int = 96
    """pairs a fine-tuning update reads per user; behaviour cloning reads 2 x batch pool segments."""
    alpha: float = 0.1
    bias: float = 0.5
    lr: float = 1e-4
    warmup: int = 10_000
    save_every: int = 1000

    def __post_init__(self) -> None:
        for name in ("hidden", "n_layers", "bc_steps", "steps", "batch", "warmup", "save_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= 10_000_000:
                raise ValueError(f"CPLConfig.{name} must be an integer in [1, 10000000], got {v!r}")
        for name, lo, hi, lo_open in (("dropout", 0, 1, False), ("alpha", 0, 100, True), ("bias", 0, 1, True),
                                      ("lr", 0, 1, True)):  # fmt: skip
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and math.isfinite(v) and (lo < v if lo_open else lo <= v) and v <= hi
            if not ok or (name == "dropout" and v >= 1):
                raise ValueError(f"CPLConfig.{name} must lie in {'(' if lo_open else '['}{lo}, {hi}], got {v!r}")


def _actors(n: int, obs_dim: int, act_dim: int, cfg: CPLConfig, seed: int) -> BatchedMLP:
    """n actors mu_u(s) = tanh(MLP_u(normalise(s))), ReLU hidden layers with the config's dropout."""
    return BatchedMLP(n, obs_dim, act_dim, cfg.hidden, cfg.n_layers, cfg.dropout, "tanh", seed)


def log_likelihood(mu: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """The code's log-likelihood of the unit-variance Gaussian around mu: -||mu - a||^2 (twice log pi, up to its
    constant; the code's MSE branch) (..., A) -> (...)."""
    return -torch.square(mu - act).sum(-1)


def cpl_loss(lp0: torch.Tensor, lp1: torch.Tensor, y: torch.Tensor, alpha: float, bias: float) -> torch.Tensor:
    """The biased contrastive loss of pairs from their step log-likelihoods lp0, lp1 (..., P, L) and labels y
    (..., P) (1: the second segment preferred, 0.5: equal) -> (...) mean over the pairs."""
    s0, s1 = alpha * lp0.sum(-1), alpha * lp1.sum(-1)
    nf = nn.functional
    return (y * nf.softplus(-(s1 - bias * s0)) + (1 - y) * nf.softplus(-(s0 - bias * s1))).mean(-1)


@dataclass
class CPLFit:
    actors: BatchedMLP
    accuracy: np.ndarray
    """(N,) held-out accuracy of each user's implicit ranking (S1 > S0 where the oracle prefers xi^1) on the
    bank's held-out pairs (reward_bank.held_out_mask, same seed); CPL trains on the others."""
    seconds: float


def _warmup(cfg: CPLConfig, step: int) -> float:
    """The code's linear_warmup: step / warmup, then 1 (its first update has lr 0)."""
    return min(1.0, step / cfg.warmup)


def behaviour_clone(
    pool: Segments,
    cfg: CPLConfig,
    seed: int,
    state_path: str | os.PathLike | None = None,
    progress: Callable[[str, int, int, float], None] | None = None,
) -> tuple[BatchedMLP, float]:
    """Phase 1: one actor cloned on every pool segment -> (the actor, the seconds it took). With
    ``state_path`` its state is saved every ``save_every`` updates (phase "bc") and resumed from; the file is
    left for the fine-tuning that follows (:func:`fit_cpl`), which removes it."""
    t0 = time.perf_counter()
    obs = torch.from_numpy(np.asarray(pool.obs, np.float32))
    act = torch.from_numpy(np.clip(np.asarray(pool.act, np.float32), -1, 1))
    flat = pool.obs.reshape(-1, pool.obs.shape[-1])
    state = Path(state_path) if state_path is not None else None
    saved = torch.load(state, weights_only=True) if state is not None and state.exists() else None
    if saved is not None and saved["phase"] != "bc":
        raise ValueError(f"{state} holds a fine-tuning's state, not behaviour cloning's")
    before = float(saved["seconds"]) if saved else 0.0
    bc = _actors(1, pool.obs.shape[-1], pool.act.shape[-1], cfg, seed)
    bc.set_input_stats(flat.mean(0), flat.std(0))
    opt = torch.optim.Adam(bc.parameters(), lr=cfg.lr)
    start = 0
    if saved is not None:
        bc.load_state_dict(saved["model"])
        opt.load_state_dict(saved["opt"])
        start = int(saved["step"])
    for step in range(start, cfg.bc_steps):
        g = torch.Generator().manual_seed(int(np.random.SeedSequence([seed, 0xBC, step]).generate_state(1)[0]))
        idx = torch.randint(0, len(pool), (2 * cfg.batch,), generator=g)
        mu = bc(obs[idx].reshape(1, -1, obs.shape[-1]), g)
        loss = -log_likelihood(mu, act[idx].reshape(1, -1, act.shape[-1])).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        _saved_every(cfg, state, ("bc", "bc"), step + 1, cfg.bc_steps, bc, opt, before + time.perf_counter() - t0,
                     progress, loss)  # fmt: skip
    return bc, before + time.perf_counter() - t0


def _saved_every(
    cfg: CPLConfig,
    state: Path | None,
    phase: tuple[str, str],
    done: int,
    steps: int,
    model: torch.nn.Module,
    opt: torch.optim.Optimizer,
    seconds: float,
    progress: Callable[[str, int, int, float], None] | None,
    loss: float | torch.Tensor,
) -> None:
    """After ``done`` of a phase's ``steps`` updates, every ``save_every``: its state (phase[0] in the file; not
    after the last update, which the fit's end writes for good) and ``progress`` (named phase[1])."""
    if done % cfg.save_every:
        return
    if state is not None and done < steps:
        save_state(state, {"phase": phase[0], "model": model.state_dict(), "opt": opt.state_dict(), "step": done,
                           "seconds": seconds})  # fmt: skip
    if progress is not None:
        progress(phase[1], done, steps, float(loss))


def fit_cpl(
    pool: Segments,
    prefs: Preferences,
    cfg: CPLConfig,
    seed: int,
    state_path: str | os.PathLike | None = None,
    progress: Callable[[str, int, int, float], None] | None = None,
    held_out: float = BankConfig.held_out,
    users: Sequence[int] | None = None,
    bc: tuple[BatchedMLP, float] | None = None,
) -> CPLFit:
    """Behaviour cloning on the pool (or ``bc``: a :func:`behaviour_clone` already made, and its seconds), then
    the contrastive fine-tuning of the users ``users`` (default: all of ``prefs``' rows; row j of the fit is
    user ``users[j]``), in one batched network. User u's draws come from its own generator, seeded by (seed, u,
    step), so a user's fine-tuning does not depend on which other users share its batch. With ``state_path``
    the fit saves its state every ``save_every`` updates and resumes from it; the file is removed when the fit
    ends. ``progress(phase, step, steps, loss)``."""
    t0 = time.perf_counter()
    ids = fit_users(prefs, users)
    n, p = len(ids), prefs.idx0.shape[1]
    held = held_out_mask(prefs.n_users, p, held_out, seed)[ids]
    prefs = prefs.rows(ids)
    labelled = [np.flatnonzero(~held[j] & np.isfinite(prefs.y[j])) for j in range(n)]
    if any(len(ix) == 0 for ix in labelled):
        empty = ids[[len(i) for i in labelled].index(0)]
        raise ValueError(f"CPL needs at least one labelled training pair per user; user {empty} has none")
    obs = torch.from_numpy(np.asarray(pool.obs, np.float32))
    act = torch.from_numpy(np.clip(np.asarray(pool.act, np.float32), -1, 1))
    state = Path(state_path) if state_path is not None else None
    saved = torch.load(state, weights_only=True) if state is not None and state.exists() else None
    if saved is not None and saved["phase"] == "ft":
        before, t0 = float(saved["seconds"]), time.perf_counter()
        actors = _actors(n, pool.obs.shape[-1], pool.act.shape[-1], cfg, seed)
        actors.load_state_dict(saved["model"])
        opt = torch.optim.Adam(actors.parameters(), lr=cfg.lr)
        opt.load_state_dict(saved["opt"])
        start = int(saved["step"])
    else:
        cloned, before = bc if bc is not None else behaviour_clone(pool, cfg, seed, state, progress)
        t0 = time.perf_counter()
        actors = cloned.copies(n)
        opt = torch.optim.Adam(actors.parameters(), lr=cfg.lr)  # a fresh optimiser, as the code's switch
        start = 0
    idx0, idx1 = np.asarray(prefs.idx0, np.int64), np.asarray(prefs.idx1, np.int64)
    y = np.asarray(prefs.y, np.float32)
    for step in range(start, cfg.steps):
        for grp in opt.param_groups:
            grp["lr"] = cfg.lr * _warmup(cfg, step)
        opt.zero_grad(set_to_none=True)
        total = 0.0
        for j, u in enumerate(ids):  # one user's forward and backward at a time: its activations stay in cache
            rng = np.random.default_rng([seed, 0xF7, u, step])
            pick = rng.choice(labelled[j], cfg.batch)  # (batch,) pair columns
            g = torch.Generator().manual_seed(int(rng.integers(2**62)))
            a, b = idx0[j, pick][None], idx1[j, pick][None]
            lp0, lp1 = _pair_lp(actors, obs, act, a, b, g, slice(j, j + 1))
            loss = cpl_loss(lp0, lp1, torch.from_numpy(y[j, pick][None]), cfg.alpha, cfg.bias).sum()
            loss.backward()
            total += loss.item()
        opt.step()
        _saved_every(cfg, state, ("ft", "fine-tune"), step + 1, cfg.steps, actors, opt,
                     before + time.perf_counter() - t0, progress, total / n)  # fmt: skip
    actors.eval()
    acc = np.zeros(n)
    with torch.no_grad():
        for j in range(n):
            dec = decided_held_out(prefs, held, j)
            if len(dec):
                lp0, lp1 = _pair_lp(actors.copies(1, j), obs, act, idx0[j, dec][None], idx1[j, dec][None])
                acc[j] = pair_accuracy((lp1[0].sum(-1) - lp0[0].sum(-1)).numpy(), prefs.y_oracle[j, dec])
    if state is not None:
        state.unlink(missing_ok=True)
    return CPLFit(actors, acc, before + time.perf_counter() - t0)


def _pair_lp(
    actors: BatchedMLP, obs, act, a: np.ndarray, b: np.ndarray, g: torch.Generator | None = None,
    rows: slice = slice(None),
):  # fmt: skip
    """Step log-likelihoods (n, P, L) of both segments of pairs a, b (n, P), row i under actor ``rows``' i-th."""
    n, p = a.shape
    length = obs.shape[1]
    both = torch.from_numpy(np.concatenate([a, b], 1))  # (n, 2P)
    mu = actors(obs[both].reshape(n, 2 * p * length, -1), g, rows).reshape(n, 2 * p, length, -1)
    lp = log_likelihood(mu, act[both])
    return lp[:, :p], lp[:, p:]


def save_cpl(path: str | os.PathLike, fit: CPLFit, cfg: CPLConfig, meta: dict | None = None) -> None:
    """Every user's actor, its accuracy, the config and the fit's time as one safetensors file, atomically."""
    write_fit(
        path, "curripo.cpl", {**fit.actors.state_dict(), "accuracy": torch.from_numpy(fit.accuracy)},
        actors=fit.actors.config(), config=asdict(cfg), meta={**(meta or {}), "seconds": fit.seconds},
    )  # fmt: skip


def load_cpl(path: str | os.PathLike) -> tuple[CPLFit, CPLConfig, dict]:
    """Read a file :func:`save_cpl` wrote -> (the fit, its config, its meta)."""
    tensors, fields = read_fit(path, "curripo.cpl", "a CPL actors file")
    actors = BatchedMLP.from_config(fields["actors"])
    acc = tensors.pop("accuracy").numpy()
    actors.load_state_dict(tensors)
    return CPLFit(actors, acc, fields["meta"]["seconds"]), CPLConfig(**fields["config"]), fields["meta"]
