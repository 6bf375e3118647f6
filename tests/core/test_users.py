"""Scripted users: utility, sampling, returns and the oracle / B-Pref teachers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from curripo_core.config import TeacherConfig
from curripo_core.data import Segments
from curripo_core.tasks import get_task
from curripo_core.users import (
    Population,
    bpref_labels,
    feasible_region,
    label_pair,
    make_preferences,
    myopic_weights,
    oracle_labels,
    pool_mean_returns,
    sample_population,
    segment_returns,
)


def _pop1(targets, eta=0.5, b=1.0) -> Population:
    t = np.asarray(targets, dtype=np.float64).reshape(-1, 1)
    return Population(t, np.full_like(t, eta), np.full(len(t), b), "hc-1d")


def _segments(features: np.ndarray) -> Segments:
    m, length, _ = features.shape
    return Segments(
        obs=np.zeros((m, length, 1), np.float32),
        act=np.zeros((m, length, 1), np.float32),
        features=features.astype(np.float32),
    )


# ----------------------------------------------------------------------------- utility


def test_utility_hand_values_1d():
    pop = _pop1([2.0], eta=0.5, b=1.0)
    g = pop.utility(np.array([[2.0], [2.5], [3.0], [1.5]]))
    assert g.shape == (1, 4)
    np.testing.assert_allclose(g[0], [1.0, math.exp(-1), math.exp(-4), math.exp(-1)], rtol=1e-12)


def test_utility_bandwidth_and_tiny_values_stay_float64():
    pop = _pop1([0.0], eta=1.0, b=2.0)
    np.testing.assert_allclose(pop.utility(np.array([[2.0]]))[0, 0], math.exp(-2), rtol=1e-12)
    far = _pop1([0.0], eta=0.1, b=1.0).utility(np.array([[1.0]], dtype=np.float32))
    assert far.dtype == np.float64
    np.testing.assert_allclose(far[0, 0], math.exp(-100), rtol=1e-9)
    assert far[0, 0] > 0


def test_utility_2d_two_etas_and_shape():
    pop = Population(
        targets=np.array([[1.0, 2.0], [0.0, 0.0]]),
        eta=np.array([[0.5, 0.25], [1.0, 1.0]]),
        b=np.array([1.0, 1.0]),
        task="hc-2d",
    )
    d = np.array([[1.5, 2.25], [1.0, 2.0]])  # z = (1, 1) for user 0 -> e^-2
    g = pop.utility(d[None])  # (1, 2, 2) -> (N, 1, 2)
    assert g.shape == (2, 1, 2)
    np.testing.assert_allclose(g[0, 0], [math.exp(-2), 1.0], rtol=1e-12)
    np.testing.assert_allclose(g[1, 0], [math.exp(-(1.5**2 + 2.25**2)), math.exp(-5.0)], rtol=1e-12)
    with pytest.raises(ValueError, match="features must have shape"):
        pop.utility(np.zeros((3, 1)))


def test_population_validation_and_round_trip():
    with pytest.raises(ValueError, match="eta"):
        Population(np.zeros((2, 1)), np.zeros((2, 1)), np.ones(2), "hc-1d")
    with pytest.raises(ValueError, match="b shape"):
        Population(np.zeros((2, 1)), np.ones((2, 1)), np.ones(3), "hc-1d")
    pop = sample_population(get_task("hc-1d"), 5, seed=3)
    back = Population.from_dict(json.loads(json.dumps(pop.to_dict())))
    assert back == pop and back.n_users == 5 and back.task == "hc-1d"
    assert back.targets.dtype == np.float64
    with pytest.raises(ValueError, match="keys"):
        Population.from_dict({**pop.to_dict(), "extra": 1})
    with pytest.raises(ValueError):  # frozen arrays
        pop.targets[0, 0] = 1.0


# ----------------------------------------------------------------------------- sampling


def test_sample_population_1d_range_and_seed():
    task = get_task("h-1d")
    a = sample_population(task, 200, seed=7)
    b = sample_population(task, 200, seed=7)
    c = sample_population(task, 200, seed=8)
    lo, hi = task.user_ranges[0]
    assert a.targets.shape == (200, 1)
    assert np.all((a.targets >= lo) & (a.targets <= hi))
    assert a.targets.std() > 0.5  # spread over the range, not a constant
    assert a == b and not np.array_equal(a.targets, c.targets)
    np.testing.assert_array_equal(a.eta, np.full((200, 1), task.eta[0]))
    np.testing.assert_array_equal(a.b, np.full(200, task.bandwidth))


def _diagonal_pool(rng: np.random.Generator, m: int = 3000, length: int = 5) -> np.ndarray:
    """HC-2D-like pool: segment means on the band energy ~ 1.2 * velocity (user box 5 x 6)."""
    v = rng.uniform(0.0, 5.0, m)
    e = 1.2 * v + rng.uniform(-0.2, 0.2, m)
    means = np.stack([v, np.clip(e, 0.0, 6.0)], axis=1)
    noise = rng.normal(0.0, 0.05, (m, length, 2))
    noise -= noise.mean(axis=1, keepdims=True)  # each segment's mean is exactly `means`
    return means[:, None, :] + noise


def test_sample_population_2d_only_from_feasible_bins():
    task = get_task("hc-2d")
    pool = _diagonal_pool(np.random.default_rng(0))
    region = feasible_region(task, pool, bins=10, min_count=5)
    assert region.mask.shape == (10, 10)
    # only bins near the diagonal (cell j of energy vs cell i of velocity, j ~ i) are feasible
    i, j = np.nonzero(region.mask)
    assert len(i) >= 10 and np.all(np.abs(j - i) <= 1)
    pop = sample_population(task, 500, seed=1, pool_features=pool, bins=10, min_count=5)
    assert pop.targets.shape == (500, 2)
    assert np.all(region.contains(pop.targets))
    v, e = pop.targets[:, 0], pop.targets[:, 1]
    # bins are 0.5 x 0.6 wide, the band is |e - 1.2 v| <= 0.2: no target far off the band
    assert np.max(np.abs(e - 1.2 * v)) < 0.2 + 0.6 + 1.2 * 0.5
    assert not np.any((v > 3.5) & (e < 1.0)) and not np.any((v < 1.0) & (e > 3.0))
    # off-band corners are infeasible
    assert not region.contains(np.array([[4.8, 0.2], [0.2, 5.8]])).any()
    again = sample_population(task, 500, seed=1, pool_features=pool, bins=10, min_count=5)
    assert again == pop


def test_sample_population_2d_needs_pool_and_a_feasible_bin():
    task = get_task("h-2d")
    with pytest.raises(ValueError, match="pool"):
        sample_population(task, 10, seed=0)
    outside = np.full((50, 5, 2), 100.0)  # every segment mean outside the user box
    with pytest.raises(ValueError, match="no feasible bin"):
        sample_population(task, 10, seed=0, pool_features=outside)


# ----------------------------------------------------------------------------- returns


def test_myopic_weights():
    w = myopic_weights(25, 0.9)
    assert w.shape == (25,)
    assert w[-1] == 1.0
    assert np.all(np.diff(w) > 0)
    np.testing.assert_allclose(w[0], 0.9**24)
    np.testing.assert_allclose(myopic_weights(3, 0.5), [0.25, 0.5, 1.0])
    with pytest.raises(ValueError):
        myopic_weights(0, 0.9)
    with pytest.raises(ValueError):
        myopic_weights(5, 0.0)


def test_segment_returns_hand_values_and_chunking():
    pop = _pop1([2.0, 3.0], eta=0.5)
    feats = np.array([[[2.0], [2.5], [3.0]], [[3.0], [3.0], [3.0]]])  # (M=2, L=3, 1)
    R = segment_returns(pop, feats)
    e1, e4 = math.exp(-1), math.exp(-4)
    np.testing.assert_allclose(R, [[1 + e1 + e4, 3 * e4], [e4 + e1 + 1, 3.0]], rtol=1e-12)
    Rw = segment_returns(pop, feats, myopic_weights(3, 0.5))
    np.testing.assert_allclose(Rw[0, 0], 0.25 + 0.5 * e1 + e4, rtol=1e-12)
    # chunking over segments (one segment at a time) gives the same numbers
    rng = np.random.default_rng(0)
    pop3 = sample_population(get_task("hc-1d"), 7, seed=0)
    many = rng.uniform(0, 5, (53, 4, 1))
    np.testing.assert_allclose(segment_returns(pop3, many, max_elements=1), segment_returns(pop3, many), rtol=1e-13)
    with pytest.raises(ValueError, match="weights"):
        segment_returns(pop, feats, np.ones(4))


def test_oracle_labels_hand_made_segments():
    pop = _pop1([2.0], eta=0.5)
    near = np.full((4, 1), 2.1)  # close to the target
    far = np.full((4, 1), 3.5)
    feats = np.stack([near, far, near])  # segments 0, 1, 2
    R = segment_returns(pop, feats)
    y = oracle_labels(R[:, [0, 1, 0]], R[:, [1, 0, 2]])
    assert y.dtype == np.float32
    np.testing.assert_array_equal(y, [[0.0, 1.0, 0.0]])  # tie (0 vs 2) is not a preference
    assert label_pair(pop, 0, far, near, "oracle") == 1.0
    assert label_pair(pop, 0, near, far, "oracle") == 0.0


# ----------------------------------------------------------------------------- B-Pref


def _synthetic_returns(n_users=4, n_segments=400, n_pairs=5000, seed=0):
    """Myopic returns of random synthetic segments and random pairs into them."""
    rng = np.random.default_rng(seed)
    pop = sample_population(get_task("hc-1d"), n_users, seed=seed)
    feats = rng.uniform(0.0, 5.0, (n_segments, 1, 1)) + rng.normal(0, 0.3, (n_segments, 10, 1))
    R = segment_returns(pop, feats, myopic_weights(10, 0.9))
    i0 = rng.integers(0, n_segments, (n_users, n_pairs))
    i1 = (i0 + rng.integers(1, n_segments, (n_users, n_pairs))) % n_segments
    R0, R1 = np.take_along_axis(R, i0, 1), np.take_along_axis(R, i1, 1)
    return R0, R1, R.mean(axis=1)


def test_bpref_flip_rate_without_skip_and_equal():
    R0, R1, Rbar = _synthetic_returns()
    assert not np.any(R0 == R1)  # continuous returns: the oracle label is well defined everywhere
    cfg = TeacherConfig(skip=0.0, equal=0.0, rationality=1e9, flip=0.1)
    y = bpref_labels(R0, R1, Rbar, cfg, np.random.default_rng(1))
    assert y.dtype == np.float32 and y.shape == R0.shape
    assert not np.any(np.isnan(y)) and not np.any(y == 0.5)
    # Far from a user's target both returns are ~e^-100 and even a huge rationality leaves
    # sigmoid(beta * dR) = 1/2 there (a coin flip); count flips where the label is decided.
    decided = cfg.rationality * np.abs(R1 - R0) > 40
    assert decided.mean() > 0.5
    flipped = np.mean(y[decided] != oracle_labels(R0, R1)[decided])
    sd = math.sqrt(0.1 * 0.9 / decided.sum())  # >= 10000 labels -> sd <= 0.003
    assert abs(flipped - 0.1) < 5 * sd
    # with no flips and infinite-like rationality the teacher is the oracle
    y0 = bpref_labels(R0, R1, Rbar, TeacherConfig(skip=0, equal=0, rationality=1e9, flip=0.0), np.random.default_rng(1))
    np.testing.assert_array_equal(y0[decided], oracle_labels(R0, R1)[decided])


def test_bpref_skip_and_equal_fractions():
    R0, R1, Rbar = _synthetic_returns()
    cfg = TeacherConfig(skip=0.5, equal=0.3)
    y = bpref_labels(R0, R1, Rbar, cfg, np.random.default_rng(2))
    skip = np.maximum(R0, R1) < cfg.skip * Rbar[:, None]
    equal = ~skip & (np.abs(R1 - R0) < cfg.equal * Rbar[:, None])
    assert 0.02 < skip.mean() < 0.98 and 0.01 < equal.mean() < 0.9  # the test exercises both
    np.testing.assert_array_equal(np.isnan(y), skip)
    np.testing.assert_array_equal(y == 0.5, equal)
    hard = ~skip & ~equal
    assert set(np.unique(y[hard]).tolist()) <= {0.0, 1.0}
    # reproducible from the generator, and sensitive to it
    again = bpref_labels(R0, R1, Rbar, cfg, np.random.default_rng(2))
    np.testing.assert_array_equal(y, again)
    other = bpref_labels(R0, R1, Rbar, cfg, np.random.default_rng(3))
    assert np.any(other[hard] != y[hard])


def test_bpref_stochastic_labels_follow_the_logistic():
    # dR = 0.1 for every query and rationality 12: P(y = 1) = sigmoid(1.2) before flips
    R0 = np.zeros((2, 20000)) + 1.0
    R1 = R0 + 0.1
    cfg = TeacherConfig(skip=0.0, equal=0.0, rationality=12.0, flip=0.0)
    y = bpref_labels(R0, R1, np.ones(2), cfg, np.random.default_rng(0))
    p = 1 / (1 + math.exp(-1.2))
    assert abs(y.mean() - p) < 5 * math.sqrt(p * (1 - p) / y.size)


def test_bpref_input_validation():
    with pytest.raises(ValueError, match="Rbar"):
        bpref_labels(np.zeros((2, 3)), np.zeros((2, 3)), np.ones(3), TeacherConfig(), np.random.default_rng())
    with pytest.raises(ValueError, match="R0 and R1"):
        bpref_labels(np.zeros((2, 3)), np.zeros((2, 4)), np.ones(2), TeacherConfig(), np.random.default_rng())


# ----------------------------------------------------------------------------- make_preferences


def _pool(m=300, length=6, seed=0) -> Segments:
    rng = np.random.default_rng(seed)
    base = rng.uniform(0.0, 5.0, (m, 1, 1))
    return _segments(base + rng.normal(0, 0.4, (m, length, 1)))


def test_make_preferences_oracle():
    pool = _pool()
    pop = sample_population(get_task("hc-1d"), 6, seed=0)
    prefs = make_preferences(pop, pool, 200, "oracle", seed=4)
    assert prefs.idx0.shape == (6, 200) and prefs.idx0.dtype == np.int64
    assert prefs.y.dtype == np.float32 and prefs.y_oracle.dtype == np.float32
    assert np.all(prefs.idx0 != prefs.idx1)
    assert prefs.idx0.min() >= 0 and max(prefs.idx0.max(), prefs.idx1.max()) < len(pool)
    assert len(np.unique(prefs.idx1)) > 200  # pairs spread over the pool
    R = segment_returns(pop, pool.features)
    u = np.arange(6)[:, None]
    expected = (R[u, prefs.idx1] > R[u, prefs.idx0]).astype(np.float32)
    np.testing.assert_array_equal(prefs.y_oracle, expected)
    np.testing.assert_array_equal(prefs.y, prefs.y_oracle)
    assert 0.2 < prefs.y.mean() < 0.8
    again = make_preferences(pop, pool, 200, "oracle", seed=4)
    np.testing.assert_array_equal(again.idx0, prefs.idx0)
    assert not np.array_equal(make_preferences(pop, pool, 200, "oracle", seed=5).idx0, prefs.idx0)


def test_make_preferences_noisy_vs_oracle():
    pool = _pool(m=400)
    pop = sample_population(get_task("hc-1d"), 8, seed=1)
    cfg = TeacherConfig()
    noisy = make_preferences(pop, pool, 1000, "noisy", seed=9, cfg=cfg)
    oracle = make_preferences(pop, pool, 1000, "oracle", seed=9, cfg=cfg)
    np.testing.assert_array_equal(noisy.idx0, oracle.idx0)  # same pairs for the same seed
    np.testing.assert_array_equal(noisy.y_oracle, oracle.y)
    # recompute the B-Pref masks from myopic returns and check the labels obey them
    Rm = segment_returns(pop, pool.features, myopic_weights(pool.length, cfg.myopic_gamma))
    np.testing.assert_allclose(Rm.mean(axis=1), pool_mean_returns(pop, pool.features, cfg.myopic_gamma))
    u = np.arange(8)[:, None]
    R0, R1, Rbar = Rm[u, noisy.idx0], Rm[u, noisy.idx1], Rm.mean(axis=1)[:, None]
    skip = np.maximum(R0, R1) < cfg.skip * Rbar
    equal = ~skip & (np.abs(R1 - R0) < cfg.equal * Rbar)
    np.testing.assert_array_equal(np.isnan(noisy.y), skip)
    np.testing.assert_array_equal(noisy.y == 0.5, equal)
    hard = ~skip & ~equal
    # Hard labels disagree with the oracle by the flips plus stochastic / myopic mistakes:
    # at least about the 10 % flip rate, yet the teacher stays informative.
    disagree = np.mean(noisy.y[hard] != noisy.y_oracle[hard])
    sd = math.sqrt(0.1 * 0.9 / hard.sum())
    assert 0.1 - 5 * sd < disagree < 0.35


def test_make_preferences_bad_input():
    pool = _pool(m=10)
    pop = sample_population(get_task("hc-1d"), 2, seed=0)
    with pytest.raises(ValueError, match="unknown feedback"):
        make_preferences(pop, pool, 5, "human", seed=0)
    pop2 = Population(np.zeros((2, 2)), np.ones((2, 2)), np.ones(2), "hc-2d")
    with pytest.raises(ValueError, match="segment features"):
        make_preferences(pop2, pool, 5, "oracle", seed=0)
    with pytest.raises(ValueError, match="at least 2 segments"):
        make_preferences(pop, _pool(m=1), 5, "oracle", seed=0)


def test_label_pair_noisy_matches_batched_rule():
    pop = _pop1([2.0, 4.0], eta=0.5)
    near, far = np.full((5, 1), 2.0), np.full((5, 1), 4.0)
    cfg = TeacherConfig(rationality=1e9, flip=0.0)
    rbar = 1.0
    # user 0: far is worthless and near is perfect -> prefers xi^0 = near
    assert label_pair(pop, 0, near, far, "noisy", rbar, np.random.default_rng(0), cfg) == 0.0
    assert label_pair(pop, 1, near, far, "noisy", rbar, np.random.default_rng(0), cfg) == 1.0
    # both segments worthless for a user targeting 2.0 -> skipped
    worse = np.full((5, 1), 5.0)
    assert math.isnan(label_pair(pop, 0, far, worse, "noisy", rbar, np.random.default_rng(0), cfg))
    assert label_pair(pop, 0, near, near, "noisy", rbar, np.random.default_rng(0), cfg) == 0.5
    with pytest.raises(ValueError, match="rbar"):
        label_pair(pop, 0, near, far, "noisy")
