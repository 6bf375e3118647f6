"""The reward model bank {f_u}: one Bradley-Terry reward MLP per user, held as ONE batched network.

Every user's f_u(s, a) is an MLP over the normalised concat(s, a): ``n_layers`` hidden layers of
width ``hidden`` with LeakyReLU (slope 0.01), then a scalar output. The N users' layers are stacked,
weight (N, in, out) and bias (N, out), and evaluated with batched matmuls, so training and scoring
never loop over users in Python. The segment score is f̄_u(ξ) = mean over ξ's L steps of f_u(s_t, a_t).

* :class:`RewardBank`: the batched network (``score_all``, ``score_per_user``, ``segment_scores``,
  ``user``, ``select``).
* :func:`fit_bank`: Bradley-Terry fit with soft labels (paper Eq. bcce), held-out accuracy against
  oracle labels.
* :class:`BankStats` / :func:`compute_stats`: per-user pool statistics: mu_u, sigma_u of the per-step
  reward (Eq. zscore) and the sorted pool segment scores behind the ECDF N_u (Eq. comp);
  :func:`zscore`, :func:`ecdf`, :func:`competence`.
* :func:`save_bank` / :func:`load_bank`: one safetensors file, tensors only, config as JSON metadata.

Arrays handed in may be numpy or torch; numpy-returning functions run without autograd.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeAlias

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .atomic import atomic_save_safetensors
from .config import BankConfig
from .data import Preferences, Segments

SCHEMA_VERSION = 1
"""Version of the safetensors layout written by :func:`save_bank`."""
FORMAT_NAME = "curripo_reward_bank"
LEAKY_SLOPE = 0.01
"""negative slope of the LeakyReLU (torch default)."""
STD_FLOOR = 1e-6
"""input features whose pool std is below this are left unscaled (std set to 1)."""
SIGMA_FLOOR = 1e-8
"""floor of sigma_u in :func:`zscore`, so a constant reward model does not divide by zero."""
_ACT_BUDGET = 1 << 23
"""default chunking: floats in one (N, rows, width) activation tensor (32 MiB)."""

ArrayLike: TypeAlias = np.ndarray | torch.Tensor


def _as_tensor(x: ArrayLike) -> torch.Tensor:
    return torch.as_tensor(x, dtype=torch.float32)


def _user_index(users: Sequence[int] | np.ndarray | torch.Tensor | None, n: int) -> torch.Tensor | None:
    if users is None:
        return None
    idx = torch.as_tensor(np.asarray(users, dtype=np.int64).reshape(-1))
    if idx.numel() and (int(idx.min()) < -n or int(idx.max()) >= n):
        raise IndexError(f"user index out of range for a bank of {n} users: {idx.tolist()}")
    return idx % n if idx.numel() else idx


class RewardBank(nn.Module):
    """N reward MLPs f_u(s, a) stacked into one network.

    Parameters: ``weights[i]`` of shape (N, in_i, out_i) and ``biases[i]`` of shape (N, out_i), for
    ``n_layers`` hidden layers and one output layer of width 1. Buffers ``input_mean`` /
    ``input_std`` (in_dim,) normalise concat(obs, act) before the first layer; they are shared by
    all users and set from the pool by :meth:`set_input_stats` (identity until then).

    Initialisation matches ``nn.Linear``'s default (weight and bias uniform in ±1/sqrt(fan_in),
    i.e. kaiming-uniform with a=sqrt(5)), drawn from a generator seeded by (seed, u) for user u, so
    user u's initial network depends on the seed and u only, not on N.
    """

    input_mean: torch.Tensor  # buffers (register_buffer), declared for the type checker
    input_std: torch.Tensor

    def __init__(
        self, n_users: int, obs_dim: int, act_dim: int, hidden: int = 64, n_layers: int = 3, seed: int = 0
    ) -> None:
        super().__init__()
        if n_users < 1 or obs_dim < 0 or act_dim < 0 or obs_dim + act_dim < 1:
            raise ValueError(f"need n_users >= 1 and obs_dim + act_dim >= 1, got {n_users}, {obs_dim}, {act_dim}")
        if hidden < 1 or n_layers < 1:
            raise ValueError(f"hidden and n_layers must be positive, got {hidden}, {n_layers}")
        self.n_users = int(n_users)
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.hidden = int(hidden)
        self.n_layers = int(n_layers)
        self.seed = int(seed)
        sizes = [self.in_dim] + [self.hidden] * self.n_layers + [1]
        ws = [torch.empty(self.n_users, i, o) for i, o in zip(sizes[:-1], sizes[1:])]
        bs = [torch.empty(self.n_users, o) for o in sizes[1:]]
        for u in range(self.n_users):  # init only; no loop over users in training or scoring
            state = np.random.SeedSequence([self.seed, u]).generate_state(2, dtype=np.uint32)
            g = torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))
            for w, b in zip(ws, bs):
                bound = 1.0 / math.sqrt(w.shape[1])
                w[u].uniform_(-bound, bound, generator=g)
                b[u].uniform_(-bound, bound, generator=g)
        self.weights = nn.ParameterList([nn.Parameter(w) for w in ws])
        self.biases = nn.ParameterList([nn.Parameter(b) for b in bs])
        self.register_buffer("input_mean", torch.zeros(self.in_dim))
        self.register_buffer("input_std", torch.ones(self.in_dim))

    # ----------------------------------------------------------------- structure
    @property
    def in_dim(self) -> int:
        return self.obs_dim + self.act_dim

    def config(self) -> dict[str, int]:
        """The constructor arguments (what :func:`save_bank` records)."""
        return {
            "n_users": self.n_users,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "hidden": self.hidden,
            "n_layers": self.n_layers,
            "seed": self.seed,
        }

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self.config().items())

    def set_input_stats(self, mean: ArrayLike, std: ArrayLike) -> None:
        """Set the input normalisation (in_dim,) mean and std of concat(obs, act); a std below
        ``STD_FLOOR`` (a constant feature) is replaced by 1."""
        mean_t, std_t = _as_tensor(mean).reshape(-1), _as_tensor(std).reshape(-1)
        if mean_t.shape != (self.in_dim,) or std_t.shape != (self.in_dim,):
            raise ValueError(
                f"input stats must have shape ({self.in_dim},), got {tuple(mean_t.shape)}, {tuple(std_t.shape)}"
            )
        std_t = torch.where(std_t < STD_FLOOR, torch.ones_like(std_t), std_t)
        self.input_mean.copy_(mean_t)
        self.input_std.copy_(std_t)

    def select(self, users: Sequence[int]) -> RewardBank:
        """A new bank of the given users (in that order), with copied weights and input stats."""
        idx = _user_index(users, self.n_users)
        if idx is None or idx.numel() == 0:
            raise ValueError("select needs at least one user")
        out = RewardBank.__new__(RewardBank)
        nn.Module.__init__(out)
        out.n_users = int(idx.numel())
        for k in ("obs_dim", "act_dim", "hidden", "n_layers", "seed"):
            setattr(out, k, getattr(self, k))
        out.weights = nn.ParameterList(
            [nn.Parameter(w.detach()[idx].clone(), requires_grad=w.requires_grad) for w in self.weights]
        )
        out.biases = nn.ParameterList(
            [nn.Parameter(b.detach()[idx].clone(), requires_grad=b.requires_grad) for b in self.biases]
        )
        out.register_buffer("input_mean", self.input_mean.clone())
        out.register_buffer("input_std", self.input_std.clone())
        return out

    def user(self, u: int) -> RewardBank:
        """A single-user bank holding f_u."""
        return self.select([u])

    # ----------------------------------------------------------------- evaluation
    def forward(self, x: torch.Tensor, users: torch.Tensor | None = None) -> torch.Tensor:
        """f_u of raw concat(obs, act) inputs.

        ``x`` is (B, in_dim), one batch shared by every user, or (n, B, in_dim), one batch per user;
        ``users`` (optional index tensor) restricts the bank to those rows, so n = len(users).
        Returns (n, B); differentiable.
        """
        h = (x - self.input_mean) / self.input_std
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if users is not None:
                w, b = w[users], b[users]
            # (B, in) @ (n, in, out) broadcasts to (n, B, out); (n, B, in) @ (n, in, out) is a bmm.
            h = torch.baddbmm(b.unsqueeze(1), h, w) if h.dim() == 3 else torch.matmul(h, w) + b.unsqueeze(1)
            if i < last:
                h = F.leaky_relu(h, LEAKY_SLOPE)
        return h.squeeze(-1)

    def score_all(self, obs: ArrayLike, act: ArrayLike, users: Sequence[int] | None = None) -> torch.Tensor:
        """Every user's f_u on one shared batch: obs (B, D), act (B, A) -> (N, B) (or (len(users), B)).

        Returns a torch tensor, differentiable if the bank's parameters require grad.
        """
        x = torch.cat([_as_tensor(obs), _as_tensor(act)], dim=-1)
        if x.dim() != 2 or x.shape[-1] != self.in_dim:
            raise ValueError(
                f"score_all wants obs (B, {self.obs_dim}) and act (B, {self.act_dim}), "
                f"got concat shape {tuple(x.shape)}"
            )
        return self(x, _user_index(users, self.n_users))

    def score_per_user(self, obs: ArrayLike, act: ArrayLike) -> torch.Tensor:
        """User u's f_u on its own batch: obs (N, B, D), act (N, B, A) -> (N, B) torch tensor."""
        x = torch.cat([_as_tensor(obs), _as_tensor(act)], dim=-1)
        if x.dim() != 3 or x.shape[0] != self.n_users or x.shape[-1] != self.in_dim:
            raise ValueError(
                f"score_per_user wants obs ({self.n_users}, B, {self.obs_dim}) and act "
                f"({self.n_users}, B, {self.act_dim}), got concat shape {tuple(x.shape)}"
            )
        return self(x)

    def _auto_chunk(self, n: int, rows_per_item: int) -> int:
        width = max(self.hidden, self.in_dim)
        return max(1, _ACT_BUDGET // max(1, n * rows_per_item * width))

    def _iter_step_scores(
        self, obs: ArrayLike, act: ArrayLike, chunk: int | None, users: torch.Tensor | None
    ) -> Iterator[tuple[int, int, torch.Tensor]]:
        """Yield (start, stop, (n, stop-start, L) per-step scores) over chunks of segments."""
        if obs.ndim != 3 or act.ndim != 3 or obs.shape[:2] != act.shape[:2]:
            raise ValueError(
                f"segments want obs (M, L, D) and act (M, L, A), got {tuple(obs.shape)}, {tuple(act.shape)}"
            )
        if obs.shape[2] != self.obs_dim or act.shape[2] != self.act_dim:
            raise ValueError(f"segment dims ({obs.shape[2]}, {act.shape[2]}) != bank ({self.obs_dim}, {self.act_dim})")
        m, length = int(obs.shape[0]), int(obs.shape[1])
        n = self.n_users if users is None else int(users.numel())
        step = int(chunk) if chunk else self._auto_chunk(n, length)
        with torch.no_grad():
            for s in range(0, m, step):
                e = min(m, s + step)
                x = torch.cat([_as_tensor(obs[s:e]), _as_tensor(act[s:e])], dim=-1).reshape((e - s) * length, -1)
                yield s, e, self(x, users).reshape(n, e - s, length)

    def segment_scores(
        self, obs: ArrayLike, act: ArrayLike, chunk: int | None = None, users: Sequence[int] | None = None
    ) -> np.ndarray:
        """f̄_u(ξ) for every user and segment: obs (M, L, D), act (M, L, A) -> (N, M) float32 numpy.

        ``chunk`` segments are scored per forward (default: sized to keep one activation tensor
        near 32 MiB, e.g. 32 segments for N=100, L=25, hidden=256).
        """
        idx = _user_index(users, self.n_users)
        n = self.n_users if idx is None else int(idx.numel())
        out = np.empty((n, int(obs.shape[0])), dtype=np.float32)
        for s, e, steps in self._iter_step_scores(obs, act, chunk, idx):
            out[:, s:e] = steps.mean(dim=-1).numpy()
        return out


def pool_input_stats(pool: Segments) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (in_dim,) of concat(obs, act) over every (s, a) step of the pool (float64 accumulation)."""
    x = np.concatenate([pool.obs.reshape(-1, pool.obs.shape[-1]), pool.act.reshape(-1, pool.act.shape[-1])], axis=1)
    return x.mean(axis=0, dtype=np.float64), x.std(axis=0, dtype=np.float64)


# ====================================================================== fitting
@dataclass
class FitResult:
    """What :func:`fit_bank` returns."""

    bank: RewardBank
    """the fitted bank (parameters with requires_grad False)."""
    accuracy: np.ndarray
    """(N,) held-out accuracy against the oracle labels (NaN if a user has no decidable held-out pair)."""
    train_accuracy: np.ndarray
    """(N,) agreement with the teacher's own hard labels (y != 0.5, not NaN) on the training pairs
    (NaN if a user has none)."""
    below_target: list[int]
    """users whose held-out accuracy is below cfg.target_accuracy (or NaN), plus users with no
    labelled training pair (they learned nothing, whatever their chance accuracy)."""
    steps: int
    """gradient steps taken."""
    seconds: float
    """wall time of the fit."""
    history: list[tuple[int, float, float]]
    """(step, mean held-out accuracy, min held-out accuracy) at every evaluation."""
    n_train: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """(N,) labelled (non-NaN) training pairs per user."""
    reached_at: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """(N,) step of the evaluation at which the user reached the target and was frozen; -1 never."""


@contextlib.contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    if n is None:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _pair_diffs(bank: RewardBank, pool_t: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """f̄_u(pool[b]) - f̄_u(pool[a]) for index tensors a, b of shape (N, K); -> (N, K), no grad."""
    n, k = a.shape
    length = pool_t.shape[1]
    out = torch.empty(n, k)
    step = bank._auto_chunk(n, 2 * length)
    with torch.no_grad():
        for s in range(0, k, step):
            e = min(k, s + step)
            x = pool_t[torch.stack([a[:, s:e], b[:, s:e]], dim=-1)].reshape(n, (e - s) * 2 * length, -1)
            sc = bank(x).reshape(n, e - s, 2, length).mean(dim=-1)
            out[:, s:e] = sc[..., 1] - sc[..., 0]
    return out


def _agreement(diff: torch.Tensor, y: torch.Tensor) -> np.ndarray:
    """Per-row fraction of pairs whose sign(diff) matches the hard label y (1: xi^1 preferred, 0:
    xi^0); a tie (diff == 0) counts as wrong; pairs with y NaN or 0.5 are not counted."""
    decided = torch.isfinite(y) & (y != 0.5)
    correct = ((diff > 0) & (y > 0.5)) | ((diff < 0) & (y < 0.5))
    num = (correct & decided).sum(dim=1).double()
    den = decided.sum(dim=1).double()
    acc = torch.where(den > 0, num / den.clamp_min(1), torch.full_like(num, float("nan")))
    return acc.numpy()


def held_out_mask(n: int, p: int, held_out: float, seed: int) -> np.ndarray:
    """(n, p) bool: the pairs :func:`fit_bank` holds out of n rows of p pairs for this seed by default."""
    s_split, _ = np.random.SeedSequence([int(seed), 0x5EED]).generate_state(2)
    rng = np.random.default_rng(int(s_split))
    n_hold = min(max(int(round(held_out * p)), 1), p - 1)
    perm = np.argsort(rng.random((n, p)), axis=1)
    mask = np.zeros((n, p), dtype=bool)
    np.put_along_axis(mask, perm[:, :n_hold], True, axis=1)
    return mask


def fit_bank(
    pool: Segments,
    prefs: Preferences,
    cfg: BankConfig,
    seed: int,
    progress: Callable[[int, int, float], Any] | None = None,
    init: RewardBank | None = None,
    threads: int | None = None,
    held_out: np.ndarray | None = None,
    input_stats: tuple[np.ndarray, np.ndarray] | None = None,
) -> FitResult:
    """Fit every user's f_u by Bradley-Terry cross-entropy (Eq. bcce) with soft labels, all users at once.

    * Split: per user, a seeded random ``round(cfg.held_out * P)`` of its P pairs (at least 1, at
      most P-1) is held out (:func:`held_out_mask`), or the caller's ``held_out`` mask (N, P).
      Held-out accuracy is against ``prefs.y_oracle`` on every held-out pair whose oracle label is
      decided (finite and != 0.5); a tie f̄(ξ1) == f̄(ξ0) counts as wrong.
    * Training pairs with a NaN label (skipped queries) are dropped; a user with none trains on
      nothing (zero gradient, its weights stay as initialised) and is always in ``below_target``.
    * Each step draws ``cfg.batch_pairs`` pairs per user, with replacement, from that user's own
      labelled training pairs, gathers both segments from the pool, runs ONE forward of the
      batched network over (N, batch_pairs*2*L, D+A) and takes one Adam step on
      sum_u mean_batch BCE(logit = f̄(ξ1) - f̄(ξ0), soft y); users' parameters are disjoint and Adam
      is elementwise, so this equals fitting each user separately.
    * Every ``cfg.eval_every`` steps (and after the last step) held-out accuracy is evaluated.
      ``cfg.stop == "target"`` (the paper's rule): a user that has reached ``cfg.target_accuracy``
      is FROZEN: its weights are kept as they were at that evaluation (its reported accuracy is the
      one it reached). ``"plateau"``: a user is frozen once ``cfg.patience`` evaluations in a row
      have not beaten its best held-out accuracy, with its best evaluation's weights (and at
      ``max_steps`` every user gets its best). The fit stops once every user with training pairs
      is frozen, else after ``cfg.max_steps``.
    * ``init`` warm-starts from a copy of that bank (its architecture and input stats are kept;
      ``init`` itself is not modified); otherwise a fresh ``RewardBank(..., cfg.hidden,
      cfg.n_layers, seed)`` gets its input stats from the pool, or ``input_stats`` (mean, std) where the
      segments given are more than the pool (the service's: the pool's, then the probe segments its people
      labelled), so that labels on extra segments do not move the normaliser.
    * ``progress(step, max_steps, mean_acc)`` is called at every evaluation; ``threads``, if given,
      sets torch's intra-op threads for the fit and restores the old value afterwards.

    Deterministic: the same inputs and seed (and thread count) give the same bank.
    """
    t_start = time.perf_counter()
    idx0, idx1 = np.asarray(prefs.idx0, dtype=np.int64), np.asarray(prefs.idx1, dtype=np.int64)
    y, y_or = np.asarray(prefs.y, dtype=np.float32), np.asarray(prefs.y_oracle, dtype=np.float32)
    n, p = idx0.shape
    m, length = len(pool), pool.length
    if p < 2:
        raise ValueError(f"need at least 2 pairs per user to hold some out, got {p}")
    if idx0.size and (min(idx0.min(), idx1.min()) < 0 or max(idx0.max(), idx1.max()) >= m):
        raise IndexError(f"preference indices must lie in [0, {m}) (the pool's size)")
    finite = y[np.isfinite(y)]
    if finite.size and (finite.min() < 0 or finite.max() > 1):
        raise ValueError("preference labels must lie in [0, 1] (or be NaN for a skipped query)")

    if init is not None:
        if (init.n_users, init.obs_dim, init.act_dim) != (n, pool.obs.shape[-1], pool.act.shape[-1]):
            raise ValueError(
                f"init bank is (users, obs, act) = {(init.n_users, init.obs_dim, init.act_dim)}, "
                f"data is {(n, pool.obs.shape[-1], pool.act.shape[-1])}"
            )
        bank = copy.deepcopy(init)
    else:
        bank = RewardBank(n, pool.obs.shape[-1], pool.act.shape[-1], cfg.hidden, cfg.n_layers, seed)
        bank.set_input_stats(*(pool_input_stats(pool) if input_stats is None else input_stats))
    bank.requires_grad_(True)

    # ---- split (numpy, seeded), valid training pairs first in each row
    s_split, s_torch = np.random.SeedSequence([int(seed), 0x5EED]).generate_state(2)
    rng = np.random.default_rng(int(s_split))
    if held_out is None:
        n_hold = min(max(int(round(cfg.held_out * p)), 1), p - 1)
        perm = np.argsort(rng.random((n, p)), axis=1)
        hold, train = perm[:, :n_hold], perm[:, n_hold:]
    else:  # the caller's split (a refit keeps every pair in the fold it had)
        mask = np.asarray(held_out, dtype=bool)
        counts = mask.sum(axis=1)
        if mask.shape != (n, p) or counts.min() != counts.max() or not 1 <= counts[0] <= p - 1:
            raise ValueError(f"held_out must be an ({n}, {p}) mask holding out the same 1..{p - 1} pairs in every row")
        order = np.argsort(~mask, axis=1, kind="stable")
        hold, train = order[:, : counts[0]], order[:, counts[0] :]
    ty = np.take_along_axis(y, train, axis=1)
    labelled = np.isfinite(ty)
    order = np.argsort(~labelled, axis=1, kind="stable")
    train = np.take_along_axis(train, order, axis=1)
    n_train = labelled.sum(axis=1).astype(np.int64)

    pool_t = torch.from_numpy(np.concatenate([pool.obs, pool.act], axis=-1).astype(np.float32, copy=False))
    h0 = torch.from_numpy(np.take_along_axis(idx0, hold, axis=1))
    h1 = torch.from_numpy(np.take_along_axis(idx1, hold, axis=1))
    hy = torch.from_numpy(np.take_along_axis(y_or, hold, axis=1))
    t0 = torch.from_numpy(np.take_along_axis(idx0, train, axis=1))
    t1 = torch.from_numpy(np.take_along_axis(idx1, train, axis=1))
    t_y = torch.from_numpy(np.nan_to_num(np.take_along_axis(y, train, axis=1), nan=0.0))
    t_y_raw = torch.from_numpy(np.take_along_axis(y, train, axis=1))
    counts = torch.from_numpy(n_train)
    count_f = counts.to(torch.float32).unsqueeze(1)
    max_j = (counts - 1).clamp_min(0).unsqueeze(1)
    trainable = counts > 0

    gen = torch.Generator().manual_seed(int(s_torch))
    params = list(bank.parameters())
    opt = torch.optim.Adam(params, lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
    snapshot = [q.detach().clone() for q in params]
    frozen = torch.zeros(n, dtype=torch.bool)
    reached_at = np.full(n, -1, dtype=np.int64)
    accuracy = np.full(n, np.nan)
    history: list[tuple[int, float, float]] = []
    bsz = int(cfg.batch_pairs)
    eval_every = max(1, int(cfg.eval_every))

    best = np.full(n, -np.inf)  # stop == "plateau": best held-out accuracy so far, and evaluations since
    stale = np.zeros(n, dtype=np.int64)
    plateau = cfg.stop == "plateau"
    best_snap = [q.detach().clone() for q in params] if plateau else []

    def evaluate(step: int) -> bool:
        nonlocal accuracy
        acc = _agreement(_pair_diffs(bank, pool_t, h0, h1), hy)
        fz = frozen.numpy()
        acc[fz] = accuracy[fz]  # frozen users keep the accuracy they were frozen with
        if plateau:
            score = np.nan_to_num(acc, nan=-1.0)
            better = (~fz) & (score > best)
            if better.any():
                bt = torch.from_numpy(better)
                for q, snap in zip(params, best_snap):
                    snap[bt] = q.detach()[bt]
                best[better] = score[better]
            stale[better] = 0
            stale[(~fz) & ~better] += 1
            newly = (~frozen) & trainable & torch.from_numpy(stale >= cfg.patience)
            src = best_snap
            acc = np.where(fz | newly.numpy(), np.where(best > -np.inf, best, acc), acc)
        else:
            newly = (~frozen) & trainable & torch.from_numpy(np.nan_to_num(acc, nan=-1.0) >= cfg.target_accuracy)
            src = [q.detach() for q in params]
        accuracy = acc
        if newly.any():
            reached_at[newly.numpy()] = step
            for _q, snap, s_ in zip(params, snapshot, src):
                snap[newly] = s_[newly]
            frozen[newly] = True
        mean_acc = float(np.nanmean(acc)) if np.isfinite(acc).any() else float("nan")
        min_acc = float(np.nanmin(acc)) if np.isfinite(acc).any() else float("nan")
        history.append((step, mean_acc, min_acc))
        if progress is not None:
            progress(step, int(cfg.max_steps), mean_acc)
        return bool(frozen[trainable].all())

    step = 0
    with _torch_threads(threads):
        done = False
        while step < cfg.max_steps and not done:
            j = torch.minimum((torch.rand(n, bsz, generator=gen) * count_f).long(), max_j)
            a, b, yb = t0.gather(1, j), t1.gather(1, j), t_y.gather(1, j)
            x = pool_t[torch.stack([a, b], dim=-1)].reshape(n, bsz * 2 * length, -1)
            seg = bank(x).reshape(n, bsz, 2, length).mean(dim=-1)
            logit = seg[..., 1] - seg[..., 0]
            per_user = F.binary_cross_entropy_with_logits(logit, yb, reduction="none").mean(dim=1)
            weight = (trainable & ~frozen).to(per_user.dtype)
            loss = (per_user * weight).sum()
            opt.zero_grad(set_to_none=False)
            loss.backward()
            opt.step()
            step += 1
            if frozen.any():
                with torch.no_grad():
                    for q, snap in zip(params, snapshot):
                        fm = frozen.view(-1, *([1] * (q.dim() - 1)))
                        q.copy_(torch.where(fm, snap, q))
            if step % eval_every == 0 or step >= cfg.max_steps:
                done = evaluate(step)
        if not history:  # max_steps == 0
            evaluate(0)
        with torch.no_grad():
            if frozen.any():  # users frozen at the last evaluation: their frozen weights, not the last step's
                for q, snap in zip(params, snapshot):
                    q[frozen] = snap[frozen]
            rest = (~frozen) & trainable & torch.from_numpy(best > -np.inf)
            if plateau and rest.any():  # users still training at max_steps keep their best evaluation's weights
                for q, snap in zip(params, best_snap):
                    q[rest] = snap[rest]
                accuracy[rest.numpy()] = best[rest.numpy()]
        train_acc = _agreement(_pair_diffs(bank, pool_t, t0, t1), t_y_raw)

    bank.requires_grad_(False)
    below = [u for u in range(n) if not (accuracy[u] >= cfg.target_accuracy) or n_train[u] == 0]
    return FitResult(
        bank=bank,
        accuracy=accuracy,
        train_accuracy=train_acc,
        below_target=below,
        steps=step,
        seconds=time.perf_counter() - t_start,
        history=history,
        n_train=n_train,
        reached_at=reached_at,
    )


# ====================================================================== pool statistics
@dataclass
class BankStats:
    """Per-user statistics of the bank over the pool D."""

    mu: np.ndarray
    """(N,) float64 mean of f_u(s, a) over every (s, a) step of the pool (Eq. zscore)."""
    sigma: np.ndarray
    """(N,) float64 std (ddof 0) of f_u(s, a) over the same steps."""
    sorted_scores: np.ndarray
    """(N, M) float32 each user's pool segment scores f̄_u(ξ), ascending: the ECDF N_u of Eq. comp."""

    def __post_init__(self) -> None:
        n = self.sorted_scores.shape[0]
        if self.sorted_scores.ndim != 2 or self.mu.shape != (n,) or self.sigma.shape != (n,):
            raise ValueError(
                f"BankStats shapes mu {self.mu.shape}, sigma {self.sigma.shape}, "
                f"sorted_scores {self.sorted_scores.shape} disagree"
            )

    @property
    def n_users(self) -> int:
        return int(self.sorted_scores.shape[0])

    def select(self, users: Sequence[int]) -> BankStats:
        idx = np.asarray(users, dtype=np.int64).reshape(-1)
        return BankStats(self.mu[idx].copy(), self.sigma[idx].copy(), self.sorted_scores[idx].copy())


def compute_stats(bank: RewardBank, pool: Segments, chunk: int | None = None) -> BankStats:
    """mu_u, sigma_u of the per-step reward and the sorted segment scores over the pool, in one pass."""
    n = bank.n_users
    seg = np.empty((n, len(pool)), dtype=np.float32)
    shift = None
    s1 = np.zeros(n)
    s2 = np.zeros(n)
    count = 0
    for s, e, steps in bank._iter_step_scores(pool.obs, pool.act, chunk, None):
        seg[:, s:e] = steps.mean(dim=-1).numpy()
        flat = steps.reshape(n, -1).double()
        if shift is None:  # shifted sums: accurate even when |mu| >> sigma
            shift = flat.mean(dim=1, keepdim=True)
        d = flat - shift
        s1 += d.sum(dim=1).numpy()
        s2 += (d * d).sum(dim=1).numpy()
        count += flat.shape[1]
    if count == 0 or shift is None:  # shift is set by the first chunk: None means there was none
        raise ValueError("the pool is empty")
    mean_d = s1 / count
    mu = shift.squeeze(1).numpy() + mean_d
    sigma = np.sqrt(np.maximum(s2 / count - mean_d**2, 0.0))
    return BankStats(mu=mu, sigma=sigma, sorted_scores=np.sort(seg, axis=1))


def zscore(
    bank: RewardBank, stats: BankStats, obs: ArrayLike, act: ArrayLike, users: Sequence[int] | None = None
) -> np.ndarray:
    """r̂_u(s, a) = (f_u(s, a) - mu_u) / sigma_u (Eq. zscore) for obs (B, D), act (B, A):
    -> (N, B), or (len(users), B) for the given users; float32 numpy. sigma is floored at SIGMA_FLOOR."""
    with torch.no_grad():
        f = bank.score_all(obs, act, users).double().numpy()
    idx = slice(None) if users is None else np.asarray(users, dtype=np.int64).reshape(-1)
    mu, sigma = stats.mu[idx], np.maximum(stats.sigma[idx], SIGMA_FLOOR)
    return ((f - mu[:, None]) / sigma[:, None]).astype(np.float32)


def ecdf(stats: BankStats, scores: ArrayLike, users: Sequence[int] | None = None) -> np.ndarray:
    """N_u(x) = P_{ξ∼D}[f̄_u(ξ) <= x] for scores (n, K), row i under user i (or users[i]) -> (n, K)
    float64 in [0, 1]: 0 below the pool's minimum, 1 at or above its maximum."""
    ss = stats.sorted_scores if users is None else stats.sorted_scores[np.asarray(users, dtype=np.int64)]
    v = np.asarray(scores, dtype=np.float32)
    if v.ndim != 2 or v.shape[0] != ss.shape[0]:
        raise ValueError(f"scores must be ({ss.shape[0]}, K), got {v.shape}")
    idx = torch.searchsorted(
        torch.from_numpy(np.ascontiguousarray(ss)), torch.from_numpy(np.ascontiguousarray(v)), right=True
    )
    return idx.numpy().astype(np.float64) / ss.shape[1]


def competence(stats: BankStats, scores: ArrayLike, users: Sequence[int] | None = None) -> np.ndarray:
    """comp(π, u) = mean over the K probe segments of N_u(f̄_u(ξ)) (Eq. comp): scores (n, K) -> (n,)."""
    return ecdf(stats, scores, users).mean(axis=1)


# ====================================================================== save / load
def save_bank(
    path: str | os.PathLike, bank: RewardBank, stats: BankStats | None = None, meta: dict | None = None
) -> None:
    """Write the bank (and optionally its stats and a JSON-able ``meta`` dict) as ONE safetensors
    file: tensors only; config, schema_version and meta as JSON in the file's metadata. Written to
    a temporary file and renamed, so a reader never sees half a file."""
    tensors: dict[str, torch.Tensor] = {
        "input_mean": bank.input_mean.detach().contiguous().clone(),
        "input_std": bank.input_std.detach().contiguous().clone(),
    }
    for i, (w, b) in enumerate(zip(bank.weights, bank.biases)):
        tensors[f"layers.{i}.weight"] = w.detach().contiguous().clone()
        tensors[f"layers.{i}.bias"] = b.detach().contiguous().clone()
    if stats is not None:
        if stats.n_users != bank.n_users:
            raise ValueError(f"stats are for {stats.n_users} users, the bank has {bank.n_users}")
        tensors["stats.mu"] = torch.from_numpy(np.ascontiguousarray(stats.mu, dtype=np.float64))
        tensors["stats.sigma"] = torch.from_numpy(np.ascontiguousarray(stats.sigma, dtype=np.float64))
        tensors["stats.sorted_scores"] = torch.from_numpy(np.ascontiguousarray(stats.sorted_scores, dtype=np.float32))
    try:
        meta_json = json.dumps(meta if meta is not None else {})
    except TypeError as e:
        raise TypeError(f"save_bank meta must be JSON-serialisable: {e}") from e
    metadata = {
        "format": FORMAT_NAME,
        "schema_version": str(SCHEMA_VERSION),
        "config": json.dumps(bank.config()),
        "meta": meta_json,
    }
    atomic_save_safetensors(path, tensors, metadata)


def load_bank(path: str | os.PathLike) -> tuple[RewardBank, BankStats | None, dict]:
    """Read a file written by :func:`save_bank`: (bank with requires_grad False, stats or None, meta)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        metadata = f.metadata() or {}
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if metadata.get("format") != FORMAT_NAME:
        raise ValueError(f"{path} is not a reward bank file (format {metadata.get('format')!r})")
    version = int(metadata.get("schema_version", -1))
    if version != SCHEMA_VERSION:
        raise ValueError(f"{path} has reward bank schema_version {version}, this code reads {SCHEMA_VERSION}")
    cfg = json.loads(metadata["config"])
    bank = RewardBank(**cfg)
    with torch.no_grad():
        bank.input_mean.copy_(tensors["input_mean"])
        bank.input_std.copy_(tensors["input_std"])
        for i, (w, b) in enumerate(zip(bank.weights, bank.biases)):
            w.copy_(tensors[f"layers.{i}.weight"])
            b.copy_(tensors[f"layers.{i}.bias"])
    bank.requires_grad_(False)
    stats = None
    if "stats.mu" in tensors:
        stats = BankStats(
            mu=tensors["stats.mu"].numpy().astype(np.float64),
            sigma=tensors["stats.sigma"].numpy().astype(np.float64),
            sorted_scores=tensors["stats.sorted_scores"].numpy().astype(np.float32),
        )
    return bank, stats, json.loads(metadata.get("meta", "{}"))


def assemble_bank(members: Sequence[tuple[str | os.PathLike, int]]) -> tuple[RewardBank, BankStats]:
    """One bank of the given members, in that order: member i is user ``index`` of the bank file
    ``path`` (each file read once), with its pool statistics as that file stored them. Exact: every
    member scores as it did in its own file. The files must agree on the architecture and the input
    normalisation (fitted on the same pool); a member's stats must be stored."""
    if not members:
        raise ValueError("assemble_bank needs at least one member")
    loaded: dict[str, tuple[RewardBank, BankStats | None]] = {}
    for path, _ in members:
        key = os.fspath(path)
        if key not in loaded:
            bank, stats, _meta = load_bank(key)
            loaded[key] = (bank, stats)
    first, _ = loaded[os.fspath(members[0][0])]
    shape = {k: v for k, v in first.config().items() if k not in ("n_users", "seed")}
    banks: list[RewardBank] = []
    stats_rows: list[BankStats] = []
    for path, index in members:
        bank, stats = loaded[os.fspath(path)]
        if {k: v for k, v in bank.config().items() if k not in ("n_users", "seed")} != shape:
            raise ValueError(f"{path}: its reward models have another architecture than {members[0][0]}'s")
        if not (torch.equal(bank.input_mean, first.input_mean) and torch.equal(bank.input_std, first.input_std)):
            raise ValueError(f"{path}: fitted on another pool than {members[0][0]} (input normalisation differs)")
        if stats is None:
            raise ValueError(f"{path} holds no pool statistics")
        if not 0 <= int(index) < bank.n_users:
            raise ValueError(f"{path} has {bank.n_users} users, no user {index}")
        banks.append(bank.select([int(index)]))
        stats_rows.append(stats.select([int(index)]))
    out = banks[0].select([0])
    with torch.no_grad():
        out.weights = nn.ParameterList(
            [
                nn.Parameter(torch.cat([b.weights[i] for b in banks]), requires_grad=False)
                for i in range(len(out.weights))
            ]
        )
        out.biases = nn.ParameterList(
            [nn.Parameter(torch.cat([b.biases[i] for b in banks]), requires_grad=False) for i in range(len(out.biases))]
        )
    out.n_users = len(banks)
    stats = BankStats(
        np.concatenate([s.mu for s in stats_rows]),
        np.concatenate([s.sigma for s in stats_rows]),
        np.concatenate([s.sorted_scores for s in stats_rows]),
    )
    return out, stats


# ====================================================================== ensembles (K models per user)
def ensemble_preferences(prefs: Preferences, members: int) -> Preferences:
    """User u's pairs once for each of its K members: row u*K + k is user u's, so :func:`fit_bank` fits K
    models per user on the same labels, each from its own initialisation (seed, row), held-out split and
    batches. ``members`` 1 returns ``prefs`` itself."""
    if members < 1:
        raise ValueError(f"members must be at least 1, got {members}")
    if members == 1:
        return prefs

    def rep(a: np.ndarray) -> np.ndarray:
        return np.repeat(np.asarray(a), members, axis=0)

    return Preferences(rep(prefs.idx0), rep(prefs.idx1), rep(prefs.y), rep(prefs.y_oracle))


def n_users_of(bank: RewardBank, members: int) -> int:
    """Users in a bank of ``members`` models per user (its rows in user-major order)."""
    if members < 1 or bank.n_users % members:
        raise ValueError(f"a bank of {bank.n_users} models does not hold {members} models per user")
    return bank.n_users // members


def member_rows(user: int, members: int) -> list[int]:
    """The bank rows of user ``user``'s K members."""
    return list(range(user * members, (user + 1) * members))


def member_bound(values: np.ndarray, members: int, kappa: float) -> np.ndarray:
    """(N*K, ...) values of every member -> (N, ...) mean - kappa * std over each user's K members
    (std with ddof 1: K is small; one member: the value itself)."""
    v = np.asarray(values, dtype=np.float64)
    if members == 1:
        return v
    g = v.reshape(v.shape[0] // members, members, *v.shape[1:])
    return g.mean(axis=1) - kappa * g.std(axis=1, ddof=1)


def user_reward(bank: RewardBank, stats: BankStats, user: int, members: int = 1, kappa: float = 0.0):
    """User ``user``'s z-scored reward model r̂_u (Eq. zscore) as a PPO reward function
    ``(obs (B, D), act (B, A), features) -> (B,)``; the features are ignored: the reward sees only (s, a).
    With K ``members`` per user: the mean of its K members' z-scored rewards minus ``kappa`` times their
    std (a step none of them has been taught about is worth less where they disagree)."""
    if not 0 <= user < n_users_of(bank, members):
        raise ValueError(f"user {user} is not in this bank of {n_users_of(bank, members)} users")
    rows = member_rows(user, members)
    sub, sub_stats = bank.select(rows), stats.select(rows)

    def reward(obs: np.ndarray, act: np.ndarray, features: np.ndarray) -> np.ndarray:
        z = zscore(sub, sub_stats, np.asarray(obs, np.float32), np.asarray(act, np.float32))
        return member_bound(z, members, kappa)[0]  # one member: its own z-scored reward, as float64

    return reward
