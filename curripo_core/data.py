"""Plain containers passed between curripo_core's parts (no behaviour beyond validation)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Segments:
    """M segments of L steps each (the behaviour pool D, or probe rollouts).

    Step t of a segment is the transition s_t --a_t--> s_{t+1}; ``features[:, t]`` is d_t of it.
    """

    obs: np.ndarray
    """(M, L, obs_dim) float32, s_t as the policy sees it (before normalisation)."""
    act: np.ndarray
    """(M, L, act_dim) float32, the applied (clipped) action a_t."""
    features: np.ndarray
    """(M, L, F) float32, the task's feature vector d_t, velocity first."""
    qpos: np.ndarray | None = None
    """(M, L, nq) float32 MuJoCo qpos of s_t, to replay the segment on screen."""
    qvel: np.ndarray | None = None
    """(M, L, nv) float32 MuJoCo qvel of s_t."""
    source: np.ndarray | None = None
    """(M, 2) int32: (pool policy index, checkpoint index); (-1, -1) for the random policy."""
    start: np.ndarray | None = None
    """(M, nq + 2 nv) float64 exact MuJoCo state at each segment's first step: qpos, qvel and the
    solver's qacc_warmstart, so the segment replays bit for bit from its actions (pool.expand_pool)."""

    def __post_init__(self) -> None:
        m, length = self.obs.shape[:2]
        for name in ("act", "features", "qpos", "qvel"):
            a = getattr(self, name)
            if a is not None and a.shape[:2] != (m, length):
                raise ValueError(f"Segments.{name} has shape {a.shape}, expected ({m}, {length}, ...)")
        for name in ("source", "start"):
            a = getattr(self, name)
            if a is not None and a.shape[0] != m:
                raise ValueError(f"Segments.{name} has {a.shape[0]} rows, expected {m}")

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def length(self) -> int:
        return int(self.obs.shape[1])

    def take(self, idx: np.ndarray) -> Segments:
        """The segments at ``idx``, in that order (copies)."""

        def pick(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[idx]

        return Segments(
            self.obs[idx],
            self.act[idx],
            self.features[idx],
            qpos=pick(self.qpos),
            qvel=pick(self.qvel),
            source=pick(self.source),
            start=pick(self.start),
        )


@dataclass
class Preferences:
    """Labelled segment pairs for N users: F_u for every u, as index arrays into a Segments pool.

    Row u holds user u's pairs. ``y[u, p] = 1`` means segment ``idx1[u, p]`` is preferred
    (xi^1 > xi^0), 0 the reverse, 0.5 equal, NaN a skipped query (no label, trains on nothing).
    """

    idx0: np.ndarray
    """(N, P) int64 index of xi^0."""
    idx1: np.ndarray
    """(N, P) int64 index of xi^1."""
    y: np.ndarray
    """(N, P) float32 label the teacher gave (NaN = skipped)."""
    y_oracle: np.ndarray
    """(N, P) float32 oracle label 1[R(xi^1) > R(xi^0)] for the same pairs (for accuracy)."""

    def __post_init__(self) -> None:
        shape = self.idx0.shape
        for name in ("idx1", "y", "y_oracle"):
            if getattr(self, name).shape != shape:
                raise ValueError(f"Preferences.{name} shape {getattr(self, name).shape} != idx0 shape {shape}")

    @property
    def n_users(self) -> int:
        return int(self.idx0.shape[0])

    def rows(self, users: list[int]) -> Preferences:
        """The labels of the users ``users`` only, in that order (row j: user ``users[j]``)."""
        return Preferences(self.idx0[users], self.idx1[users], self.y[users], self.y_oracle[users])
