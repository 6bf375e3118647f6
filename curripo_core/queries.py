"""Which pairs to ask a person (issue 19 part 1): the pairs an ensemble of the person's reward models
disagrees on most (B-Pref / PEBBLE's disagreement sampling), a fixed diversity-spread first set for a person
with no model yet, and a fixed held-out set of uniform pairs on which accuracy is measured.

Every list here is a pure, seeded function of its inputs (the segments, the models, the seed), so the service's
worker prepares a list once and the request handler only reads it: the same labels and seed give the same pairs,
and anyone can recompute them outside the service.
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np

from .reward_bank import RewardBank, member_rows

FIRST_SET = 8
"""pairs in a new person's fixed first set (before any model)."""
HELDOUT_EVERY = 5
"""every HELDOUT_EVERY-th query a person is asked is the next pair of the person's held-out set: one in five,
BankConfig.held_out's 20 %, so a model trains on as many labels as with a random split."""
HELDOUT_SIZE = 200
"""the held-out set's size: after 1,000 queries a person is asked no more held-out pairs."""
HELDOUT_SHOWN = 10
"""the label page shows a person's held-out accuracy once it rests on this many decided held-out answers (50
queries): before, one wrong answer in two reads 0.50 (a binomial's standard error at 10 is 0.16 at most)."""
PLAN_SIZE = 100
"""pairs in a trained model's prepared list (the next active queries until the next training)."""
PLAN_CANDIDATES = 20
"""random candidate pairs scored per prepared pair."""
QueryStrategy = Literal["active", "uniform"]
QUERY_STRATEGIES: tuple[str, ...] = get_args(QueryStrategy)
"""how a person's next pair is chosen: "active" (the first set, then the ensemble's most disagreed pairs) or
"uniform" (pairs drawn at random, as rl-teacher and the paper's experiments do)."""


def plan_seed(user: int, version: int) -> int:
    """The seed of a user's prepared list for its model ``version`` (the service: the user's id)."""
    return (int(user) << 20) | (int(version) & 0xFFFFF)


def members_prefer(
    bank: RewardBank, members: int, obs: np.ndarray, act: np.ndarray, user: int, a: np.ndarray, b: np.ndarray
) -> np.ndarray:
    """(K, C): each of user ``user``'s K members' Bradley-Terry probability that segment b[c] beats a[c], for
    segments obs (S, L, D), act (S, L, A) of one candidate set (a, b index it). Each distinct segment is scored
    once."""
    a, b = np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)
    uniq, inv = np.unique(np.concatenate([a, b]), return_inverse=True)
    sc = bank.segment_scores(obs[uniq], act[uniq], users=member_rows(user, members)).astype(np.float64)
    sa, sb = sc[:, inv[: len(a)]], sc[:, inv[len(a) :]]
    return 1.0 / (1.0 + np.exp(-np.clip(sb - sa, -50, 50)))


def disagreement(p: np.ndarray, members: int) -> np.ndarray:
    """(N*K, C) members' probabilities -> (N, C) their standard deviation per user (ddof 1): how much the
    user's models disagree about each pair; 0 with one member (the spread member_bound subtracts)."""
    v = np.asarray(p, dtype=np.float64)
    if members == 1:
        return np.zeros_like(v)
    g = v.reshape(v.shape[0] // members, members, *v.shape[1:])
    return (g - g[:, :1]).std(axis=1, ddof=1)  # shifted by the first member: agreeing members give exactly 0


def most_disagreed(
    bank: RewardBank,
    members: int,
    obs: np.ndarray,
    act: np.ndarray,
    user: int,
    n: int,
    seed: int,
    candidates: int = 20,
    exclude: set[tuple[int, int]] | frozenset = frozenset(),
) -> np.ndarray:
    """(n', 2) segment indices: of ``candidates * n`` uniform random pairs of distinct segments (seeded by
    ``seed``; none in ``exclude``, either way round), the n on which user ``user``'s K members disagree most,
    most first (ties: drawing order), with no pair twice. Fewer than n only if the candidates run out."""
    if members < 2:
        raise ValueError("disagreement needs an ensemble: at least 2 models per user")
    s = len(obs)
    if s < 2:
        raise ValueError("need at least 2 segments to pair")
    rng = np.random.default_rng([int(seed), 0xA5C])
    c = max(1, int(candidates)) * int(n)
    a = rng.integers(0, s, size=c)
    b = (a + rng.integers(1, s, size=c)) % s  # never a itself
    seen: set[tuple[int, int]] = set()
    keep = []
    for i, (x, y) in enumerate(zip(a.tolist(), b.tolist())):
        key = (min(x, y), max(x, y))
        if key in seen or (x, y) in exclude or (y, x) in exclude:
            continue
        seen.add(key)
        keep.append(i)
    a, b = a[keep], b[keep]
    if not len(a):
        return np.zeros((0, 2), dtype=np.int64)
    spread = disagreement(members_prefer(bank, members, obs, act, user, a, b), members)[0]
    top = np.argsort(-spread, kind="stable")[:n]
    return np.stack([a[top], b[top]], axis=1)


def first_set(features: np.ndarray, n: int) -> np.ndarray:
    """(n, 2) segment indices of the fixed first pairs every new person is asked (no model yet): the segments
    at 2n evenly spaced quantiles of their mean first feature (velocity in every task here), the j-th paired
    with the (j + n)-th, so each pair compares a slower with a faster gait half the range apart and the pairs'
    midpoints sweep the whole range. Deterministic in the segments alone. features: (S, L, F)."""
    f = np.asarray(features, dtype=np.float64)[:, :, 0].mean(axis=1)
    s = len(f)
    if s < 2 * n:
        raise ValueError(f"a first set of {n} pairs needs {2 * n} segments, got {s}")
    order = np.argsort(f, kind="stable")
    at = order[np.round(np.linspace(0, s - 1, 2 * n)).astype(np.int64)]
    return np.stack([at[:n], at[n:]], axis=1)


def held_out_pairs(n_segments: int, n: int, seed: int) -> np.ndarray:
    """(n, 2) segment indices: a person's fixed held-out set, n uniform random pairs of distinct segments
    seeded by ``seed`` (the service: the user's id), no pair twice."""
    if n_segments < 2:
        raise ValueError("need at least 2 segments to pair")
    rng = np.random.default_rng([int(seed), 0x4E1D])
    out: list[tuple[int, int]] = []
    seen: set[tuple[int, int]] = set()
    while len(out) < n and len(seen) < n_segments * (n_segments - 1) // 2:
        a = int(rng.integers(0, n_segments))
        b = (a + int(rng.integers(1, n_segments))) % n_segments
        if (min(a, b), max(a, b)) not in seen:
            seen.add((min(a, b), max(a, b)))
            out.append((a, b))
    return np.asarray(out, dtype=np.int64).reshape(-1, 2)
