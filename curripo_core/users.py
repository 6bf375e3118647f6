"""Scripted users: their ground-truth utility g_u, how they are sampled, and their pairwise labels.

* Utility (paper, Evaluation Metrics, Eq. per-step-utility):
  g_u(d) = exp(-|| (d - c_u) / eta_u ||^2 / b_u).
* User Sampling (paper, Experiments): 1-D targets uniform over the task's range; 2-D targets only
  from the feasible region of the behaviour pool (:func:`feasible_region`).
* Teachers (Appendix A, Preference Noise Configuration, Eq. teacher-return):
  R_u(xi) = sum_t w_t g_u(d_t); the oracle uses w_t = 1 and y = 1[R_u(xi^1) > R_u(xi^0)]; the
  B-Pref noisy teacher applies myopia, skip, equal, stochastic labelling and mistakes, in that order.

All utilities and returns are float64: g_u is often as small as e^-100 and must not underflow early.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from curripo_core.config import TeacherConfig
from curripo_core.data import Preferences, Segments
from curripo_core.tasks import Task

FEEDBACK = ("oracle", "noisy")

# Elements of (users x segments x steps) evaluated at once by segment_returns; with F = 2 the
# float64 intermediates stay around 50 MB.
_MAX_ELEMENTS = 2**21


def _as_float64(name: str, a: Any, ndim: int) -> np.ndarray:
    arr = np.array(a, dtype=np.float64)  # a copy: the population never aliases caller memory
    if arr.ndim != ndim:
        raise ValueError(f"Population.{name} must be {ndim}-D, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"Population.{name} must be finite")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Population:
    """N scripted users: target c_u, per-feature tolerance eta_u and bandwidth b_u (Eq. per-step-utility)."""

    targets: np.ndarray
    """(N, F) float64 preferred feature vector c_u."""
    eta: np.ndarray
    """(N, F) float64 per-feature tolerance eta_u (> 0)."""
    b: np.ndarray
    """(N,) float64 bandwidth b_u (> 0)."""
    task: str
    """name of the task the users belong to."""

    def __post_init__(self) -> None:
        targets = _as_float64("targets", self.targets, 2)
        eta = _as_float64("eta", self.eta, 2)
        b = _as_float64("b", self.b, 1)
        if eta.shape != targets.shape:
            raise ValueError(f"Population.eta shape {eta.shape} != targets shape {targets.shape}")
        if b.shape != (targets.shape[0],):
            raise ValueError(f"Population.b shape {b.shape}, expected ({targets.shape[0]},)")
        if targets.shape[0] < 1 or targets.shape[1] < 1:
            raise ValueError(f"Population needs at least one user and one feature, got {targets.shape}")
        if np.any(eta <= 0) or np.any(b <= 0):
            raise ValueError("Population.eta and Population.b must be > 0")
        object.__setattr__(self, "targets", targets)
        object.__setattr__(self, "eta", eta)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "task", str(self.task))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Population):
            return NotImplemented
        return (
            self.task == other.task
            and np.array_equal(self.targets, other.targets)
            and np.array_equal(self.eta, other.eta)
            and np.array_equal(self.b, other.b)
        )

    __hash__ = None  # type: ignore[assignment]  # holds arrays

    @property
    def n_users(self) -> int:
        return int(self.targets.shape[0])

    @property
    def n_features(self) -> int:
        return int(self.targets.shape[1])

    def select(self, users: int | np.ndarray | list[int]) -> Population:
        """The sub-population of the given user row indices (an int keeps one user)."""
        idx = np.atleast_1d(np.asarray(users, dtype=np.int64))
        if idx.size == 0 or np.any(idx < -self.n_users) or np.any(idx >= self.n_users):
            raise ValueError(f"user indices {idx.tolist()} out of range for {self.n_users} users")
        return Population(self.targets[idx], self.eta[idx], self.b[idx], self.task)

    def utility(self, features: np.ndarray) -> np.ndarray:
        """g_u(d) of Eq. per-step-utility for every user: features (..., F) -> (N, ...) float64."""
        x = np.asarray(features, dtype=np.float64)
        if x.ndim < 1 or x.shape[-1] != self.n_features:
            raise ValueError(f"features must have shape (..., {self.n_features}), got {x.shape}")
        flat = x.reshape(-1, self.n_features)
        z = (flat[None, :, :] - self.targets[:, None, :]) / self.eta[:, None, :]
        sq = np.einsum("nkf,nkf->nk", z, z)
        g = np.exp(-sq / self.b[:, None])
        return g.reshape((self.n_users,) + x.shape[:-1])

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (lists of floats)."""
        return {
            "task": self.task,
            "targets": self.targets.tolist(),
            "eta": self.eta.tolist(),
            "b": self.b.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Population:
        """Inverse of :meth:`to_dict`; missing or unknown keys are an error."""
        keys = {"task", "targets", "eta", "b"}
        if set(data) != keys:
            raise ValueError(f"Population dict needs exactly the keys {sorted(keys)}, got {sorted(data)}")
        return cls(
            targets=np.asarray(data["targets"], dtype=np.float64),
            eta=np.asarray(data["eta"], dtype=np.float64),
            b=np.asarray(data["b"], dtype=np.float64),
            task=data["task"],
        )


# ---------------------------------------------------------------------------------------------
# User sampling
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class FeasibleRegion:
    """Bins of the task's user_ranges box that hold pool behaviour (paper, User Sampling)."""

    edges: tuple[np.ndarray, ...]
    """per feature, the bins + 1 bin edges spanning task.user_ranges."""
    counts: np.ndarray
    """(bins, ..., bins) number of pool segments whose mean feature vector falls in each bin."""
    mask: np.ndarray
    """(bins, ..., bins) bool, counts >= min_count."""

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(K,) bool: whether each point (K, F) lies inside the box in a feasible bin."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != len(self.edges):
            raise ValueError(f"points must have shape (K, {len(self.edges)}), got {p.shape}")
        inside = np.ones(p.shape[0], dtype=bool)
        cells = []
        for f, e in enumerate(self.edges):
            inside &= (p[:, f] >= e[0]) & (p[:, f] <= e[-1])
            # right-closed last bin, as np.histogramdd
            cells.append(np.clip(np.searchsorted(e, p[:, f], side="right") - 1, 0, len(e) - 2))
        return inside & self.mask[tuple(cells)]


def feasible_region(task: Task, pool_features: np.ndarray, bins: int = 10, min_count: int = 5) -> FeasibleRegion:
    """Grid task.user_ranges into ``bins`` per feature; a bin is feasible if at least ``min_count``
    pool segments' mean feature vectors (over their L steps) fall in it. pool_features: (M, L, F)."""
    x = np.asarray(pool_features, dtype=np.float64)
    nf = task.n_features
    if x.ndim != 3 or x.shape[2] != nf:
        raise ValueError(f"pool_features must have shape (M, L, {nf}) for task {task.name}, got {x.shape}")
    if bins < 1 or min_count < 1:
        raise ValueError(f"bins and min_count must be >= 1, got bins={bins}, min_count={min_count}")
    means = x.mean(axis=1)
    means = means[np.all(np.isfinite(means), axis=1)]
    counts, edges = np.histogramdd(means, bins=bins, range=[(lo, hi) for lo, hi in task.user_ranges])
    counts = counts.astype(np.int64)
    return FeasibleRegion(tuple(np.asarray(e) for e in edges), counts, counts >= min_count)


def sample_population(
    task: Task,
    n: int,
    seed: int,
    pool_features: np.ndarray | None = None,
    *,
    bins: int = 10,
    min_count: int = 5,
) -> Population:
    """N users of ``task`` (paper, User Sampling), reproducible from ``seed``.

    1-D: targets uniform over task.user_ranges[0]. Multi-D: a feasible bin of
    :func:`feasible_region` uniformly at random, then a uniform point inside it; needs the pool.
    Every user gets eta = task.eta and b = task.bandwidth.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    rng = np.random.default_rng(seed)
    nf = task.n_features
    if nf == 1:
        lo, hi = task.user_ranges[0]
        targets = rng.uniform(lo, hi, size=(n, 1))
    else:
        if pool_features is None:
            raise ValueError(
                f"task {task.name} has {nf} features: its users are sampled from the pool's feasible "
                "region, so pool_features (M, L, F) of the behaviour pool is needed"
            )
        region = feasible_region(task, pool_features, bins=bins, min_count=min_count)
        cells = np.flatnonzero(region.mask)
        if cells.size == 0:
            raise ValueError(
                f"no feasible bin for task {task.name}: no bin of the {bins}^{nf} grid over "
                f"{task.user_ranges} holds >= {min_count} pool segment means"
            )
        pick = np.unravel_index(rng.choice(cells, size=n), region.mask.shape)
        u = rng.random((n, nf))
        targets = np.empty((n, nf))
        for f, e in enumerate(region.edges):
            lo_f, hi_f = e[pick[f]], e[pick[f] + 1]
            targets[:, f] = lo_f + u[:, f] * (hi_f - lo_f)
    eta = np.tile(np.asarray(task.eta, dtype=np.float64), (n, 1))
    b = np.full(n, float(task.bandwidth))
    return Population(targets, eta, b, task.name)


# ---------------------------------------------------------------------------------------------
# Segment returns (Eq. teacher-return)
# ---------------------------------------------------------------------------------------------


def myopic_weights(L: int, gamma: float) -> np.ndarray:
    """Myopic B-Pref weights w_t = gamma^(L - t), t = 1..L (last step weighs 1)."""
    if L < 1:
        raise ValueError(f"segment length L must be >= 1, got {L}")
    if not 0 < gamma <= 1:
        raise ValueError(f"myopic gamma must be in (0, 1], got {gamma}")
    return float(gamma) ** (L - np.arange(1, L + 1, dtype=np.float64))


def _check_features(pop: Population, features: np.ndarray) -> np.ndarray:
    x = np.asarray(features)
    if x.ndim != 3 or x.shape[2] != pop.n_features:
        raise ValueError(f"segment features must have shape (M, L, {pop.n_features}), got {x.shape}")
    return x


def _returns(
    pop: Population, features: np.ndarray, weights: np.ndarray, max_elements: int = _MAX_ELEMENTS
) -> np.ndarray:
    """(K, N, M) returns sum_t w_kt g_u(d_t) for K weight vectors (K, L), chunked over segments."""
    x = _check_features(pop, features)
    m, length, _ = x.shape
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != length:
        raise ValueError(f"weights must have shape (K, {length}) for segments of length {length}, got {w.shape}")
    out = np.empty((w.shape[0], pop.n_users, m), dtype=np.float64)
    chunk = max(1, int(max_elements) // max(1, pop.n_users * length))
    for s in range(0, m, chunk):
        g = pop.utility(x[s : s + chunk])  # (N, c, L)
        out[:, :, s : s + chunk] = np.einsum("ncl,kl->knc", g, w)
    return out


def segment_returns(
    pop: Population,
    features: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    max_elements: int = _MAX_ELEMENTS,
) -> np.ndarray:
    """R_u(xi) = sum_t w_t g_u(d_t) (Eq. teacher-return): features (M, L, F) -> (N, M) float64.

    ``weights`` (L,) defaults to the oracle's w_t = 1. Works in chunks of segments so that
    at most about ``max_elements`` utilities (users x segments x steps) are held at once.
    """
    x = _check_features(pop, features)
    length = x.shape[1]
    w = np.ones(length) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (length,):
        raise ValueError(f"weights must have shape ({length},), got {w.shape}")
    return _returns(pop, x, w[None, :], max_elements)[0]


def pool_mean_returns(pop: Population, features: np.ndarray, gamma: float) -> np.ndarray:
    """R-bar_u: each user's mean myopic-weighted segment return over the pool (N,) (Appendix A)."""
    x = _check_features(pop, features)
    return segment_returns(pop, x, myopic_weights(x.shape[1], gamma)).mean(axis=1)


# ---------------------------------------------------------------------------------------------
# Teachers
# ---------------------------------------------------------------------------------------------


def oracle_labels(R0: np.ndarray, R1: np.ndarray) -> np.ndarray:
    """Oracle label y = 1[R(xi^1) > R(xi^0)] (uniform weights; ties give 0), float32."""
    r0, r1 = np.asarray(R0), np.asarray(R1)
    if r0.shape != r1.shape:
        raise ValueError(f"R0 shape {r0.shape} != R1 shape {r1.shape}")
    return (r1 > r0).astype(np.float32)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # overflow-free logistic


def bpref_labels(
    R0: np.ndarray,
    R1: np.ndarray,
    Rbar: np.ndarray,
    cfg: TeacherConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """B-Pref noisy labels (Appendix A), float32 (N, P): NaN skipped, 0.5 equal, else 0/1.

    R0, R1 (N, P) are *myopic* returns (the caller applies :func:`myopic_weights`); Rbar (N,) the
    users' mean myopic pool return. In order: skip if max(R0, R1) < skip * Rbar_u; 0.5 if
    |R1 - R0| < equal * Rbar_u; else y ~ Bernoulli(sigmoid(rationality * (R1 - R0))); finally each
    hard label flips with probability ``flip``.
    """
    r0 = np.asarray(R0, dtype=np.float64)
    r1 = np.asarray(R1, dtype=np.float64)
    if r0.ndim != 2 or r0.shape != r1.shape:
        raise ValueError(f"R0 and R1 must be (N, P) of equal shape, got {r0.shape} and {r1.shape}")
    rbar = np.asarray(Rbar, dtype=np.float64)
    if rbar.shape != (r0.shape[0],):
        raise ValueError(f"Rbar must have shape ({r0.shape[0]},) (one per user), got {rbar.shape}")
    if not 0 <= cfg.flip <= 1:
        raise ValueError(f"TeacherConfig.flip must be in [0, 1], got {cfg.flip}")
    if cfg.rationality < 0:
        raise ValueError(f"TeacherConfig.rationality must be >= 0, got {cfg.rationality}")
    rbar = rbar[:, None]
    d = r1 - r0
    # one draw per query for each random step, whatever the masks, so labels depend only on the seed
    u_label = rng.random(r0.shape)
    u_flip = rng.random(r0.shape)
    skip = np.maximum(r0, r1) < cfg.skip * rbar
    equal = ~skip & (np.abs(d) < cfg.equal * rbar)
    hard = ~skip & ~equal
    y = (u_label < _sigmoid(cfg.rationality * d)).astype(np.float64)
    y = np.where(u_flip < cfg.flip, 1.0 - y, y)
    y = np.where(hard, y, np.where(equal, 0.5, np.nan))
    return y.astype(np.float32)


def _check_feedback(feedback: str) -> None:
    if feedback not in FEEDBACK:
        raise ValueError(f"unknown feedback {feedback!r}; choose one of {', '.join(FEEDBACK)}")


def make_preferences(
    pop: Population,
    pool: Segments,
    n_pairs: int,
    feedback: str,
    seed: int,
    cfg: TeacherConfig = TeacherConfig(),
) -> Preferences:
    """F_u for every user: ``n_pairs`` uniform random pairs of distinct pool segments, labelled by
    the oracle or the B-Pref teacher; y_oracle is always the oracle label of the same pairs.

    The pairs depend only on (seed, N, n_pairs, M), not on ``feedback``.
    """
    _check_feedback(feedback)
    m = len(pool)
    if m < 2:
        raise ValueError(f"the pool needs at least 2 segments to form pairs, has {m}")
    if n_pairs < 1:
        raise ValueError(f"n_pairs must be >= 1, got {n_pairs}")
    x = _check_features(pop, pool.features)
    rng = np.random.default_rng(seed)
    shape = (pop.n_users, int(n_pairs))
    idx0 = rng.integers(0, m, size=shape)
    idx1 = rng.integers(0, m - 1, size=shape)
    idx1 = idx1 + (idx1 >= idx0)  # uniform over the other m - 1 segments
    w = [np.ones(x.shape[1])]
    if feedback == "noisy":
        w.append(myopic_weights(x.shape[1], cfg.myopic_gamma))
    R = _returns(pop, x, np.stack(w))
    y_oracle = oracle_labels(np.take_along_axis(R[0], idx0, 1), np.take_along_axis(R[0], idx1, 1))
    if feedback == "oracle":
        y = y_oracle.copy()
    else:
        Rm = R[1]
        y = bpref_labels(np.take_along_axis(Rm, idx0, 1), np.take_along_axis(Rm, idx1, 1), Rm.mean(axis=1), cfg, rng)
    return Preferences(idx0.astype(np.int64), idx1.astype(np.int64), y, y_oracle)


def label_pair(
    pop: Population,
    user: int,
    feats0: np.ndarray,
    feats1: np.ndarray,
    feedback: str,
    rbar: float | None = None,
    rng: np.random.Generator | None = None,
    cfg: TeacherConfig = TeacherConfig(),
) -> float:
    """The label user row ``user`` gives the pair (xi^0, xi^1) of (L, F) feature arrays.

    'oracle': 1.0 if xi^1 is better, else 0.0. 'noisy': B-Pref label (NaN skipped, 0.5 equal),
    which needs the user's mean pool return ``rbar`` (see :func:`pool_mean_returns`) and ``rng``.
    """
    _check_feedback(feedback)
    f0, f1 = np.asarray(feats0), np.asarray(feats1)
    if f0.shape != f1.shape or f0.ndim != 2:
        raise ValueError(f"feats0 and feats1 must both be (L, F), got {f0.shape} and {f1.shape}")
    sub = pop.select(user)
    segs = np.stack([f0, f1])
    if feedback == "oracle":
        r = segment_returns(sub, segs)
        return float(oracle_labels(r[:, :1], r[:, 1:])[0, 0])
    if rbar is None or rng is None:
        raise ValueError("noisy feedback needs rbar (the user's mean myopic pool return) and rng")
    r = segment_returns(sub, segs, myopic_weights(f0.shape[0], cfg.myopic_gamma))
    return float(bpref_labels(r[:, :1], r[:, 1:], np.array([float(rbar)]), cfg, rng)[0, 0])
