"""Which pairs a person is asked (curripo_core.queries): the first set, the held-out set and the ensemble's
most disagreed pairs, on a real reward bank."""

import numpy as np
import pytest

from curripo_core.queries import disagreement, first_set, held_out_pairs, members_prefer, most_disagreed, plan_seed
from curripo_core.reward_bank import RewardBank

RNG = np.random.default_rng(0)
S, L, D, A = 60, 5, 4, 2
OBS = RNG.normal(size=(S, L, D)).astype(np.float32)
ACT = RNG.normal(size=(S, L, A)).astype(np.float32)


def test_the_first_set_pairs_slower_with_faster_gaits_half_the_range_apart_and_sweeps_the_range():
    v = RNG.permutation(np.linspace(0.0, 5.0, S))
    feats = np.repeat(v[:, None, None], L, axis=1)  # (S, L, 1): each segment at its own velocity
    pairs = first_set(feats, 6)
    assert pairs.shape == (6, 2) and len({int(x) for x in pairs.ravel()}) == 12  # 12 distinct segments
    lo, hi = v[pairs[:, 0]], v[pairs[:, 1]]
    assert np.all(hi - lo > 2.0)  # half the range apart (12 quantiles: 6 of 11 steps of 5/11)
    mid = (lo + hi) / 2
    assert np.all(np.diff(mid) > 0) and lo.min() == v.min() and hi.max() == v.max()
    assert np.array_equal(first_set(feats, 6), pairs)  # a fixed set: the segments alone decide it
    with pytest.raises(ValueError, match="needs 122 segments"):
        first_set(feats, 61)


def test_a_held_out_set_is_fixed_by_its_seed_and_never_repeats_a_pair_either_way_round():
    a = held_out_pairs(S, 200, seed=7)
    assert a.shape == (200, 2) and np.all(a[:, 0] != a[:, 1])
    assert len({frozenset(p) for p in a.tolist()}) == 200
    assert np.array_equal(a, held_out_pairs(S, 200, seed=7)) and not np.array_equal(a, held_out_pairs(S, 200, 8))
    assert len(held_out_pairs(4, 100, seed=1)) == 6  # every pair of 4 segments, then no more


def _bank(members: int, same: bool = False) -> RewardBank:
    bank = RewardBank(members, D, A, hidden=16, n_layers=2, seed=3)
    if same:  # every member a copy of the first: they agree on every pair
        with np.errstate(all="ignore"):
            for w in (*bank.weights, *bank.biases):
                w.data[:] = w.data[:1].clone()
    return bank


def test_the_prepared_pairs_are_the_candidates_the_members_disagree_on_most():
    bank = _bank(4)
    n, cands = 10, 20
    got = most_disagreed(bank, 4, OBS, ACT, 0, n, seed=plan_seed(5, 2), candidates=cands)
    assert got.shape == (n, 2) and len({frozenset(p) for p in got.tolist()}) == n
    # recomputed from the members' own scores: each member's P(b beats a), their spread (ddof 1) per pair
    sc = bank.segment_scores(OBS, ACT).astype(np.float64)  # (4, S)
    spread = lambda a, b: np.std(1 / (1 + np.exp(-(sc[:, b] - sc[:, a]))), axis=0, ddof=1)  # noqa: E731
    rng = np.random.default_rng([plan_seed(5, 2), 0xA5C])
    a = rng.integers(0, S, size=cands * n)
    b = (a + rng.integers(1, S, size=cands * n)) % S
    first = {}
    for x, y in zip(a.tolist(), b.tolist()):
        first.setdefault(frozenset((x, y)), (x, y))
    allc = np.array(list(first.values()))
    s_all = spread(allc[:, 0], allc[:, 1])
    s_got = spread(got[:, 0], got[:, 1])
    assert np.all(np.diff(s_got) <= 1e-12)  # most first
    assert s_got.min() >= np.sort(s_all)[-n] - 1e-12  # no candidate left out beats one kept
    assert np.allclose(disagreement(members_prefer(bank, 4, OBS, ACT, 0, got[:, 0], got[:, 1]), 4)[0], s_got)
    # a pair already asked (either way round) is never prepared again
    again = most_disagreed(bank, 4, OBS, ACT, 0, n, plan_seed(5, 2), cands, exclude={tuple(got[0][::-1])})
    assert frozenset(got[0]) not in {frozenset(p) for p in again.tolist()} and again.shape == (n, 2)


def test_members_that_agree_everywhere_leave_the_drawing_order_and_one_model_is_refused():
    bank = _bank(3, same=True)
    got = most_disagreed(bank, 3, OBS, ACT, 0, 5, seed=1, candidates=4)
    rng = np.random.default_rng([1, 0xA5C])
    a = rng.integers(0, S, size=20)
    b = (a + rng.integers(1, S, size=20)) % S
    assert got.tolist() == np.stack([a, b], 1)[:5].tolist()  # no spread anywhere: the first drawn, in order
    with pytest.raises(ValueError, match="needs an ensemble"):
        most_disagreed(_bank(1), 1, OBS, ACT, 0, 5, seed=1)
