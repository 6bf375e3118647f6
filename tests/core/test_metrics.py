"""Ground-truth satisfaction G_u and the welfare criteria (Eq. welfare)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from curripo_core.metrics import policy_agreement, rank, satisfaction, spearman, welfare
from curripo_core.users import Population


def _pop(targets, eta=0.5) -> Population:
    t = np.asarray(targets, dtype=np.float64).reshape(-1, 1)
    return Population(t, np.full_like(t, eta), np.ones(len(t)), "hc-1d")


def test_episode_dying_halfway_scores_half():
    pop = _pop([2.0, 3.0])
    T = 10
    feats = np.full((1, T, 1), 2.0)
    feats[0, T // 2 :] = np.nan  # after termination the features are garbage; must not leak
    alive = np.zeros((1, T), dtype=bool)
    alive[0, : T // 2] = True
    G, se = satisfaction(pop, feats, alive)
    np.testing.assert_allclose(G, [0.5, 0.5 * math.exp(-4)], rtol=1e-12)
    np.testing.assert_array_equal(se, [0.0, 0.0])  # one episode -> SE 0


def test_dead_steps_count_zero_even_at_the_target():
    pop = _pop([2.0])
    feats = np.full((1, 4, 1), 2.0)  # still exactly on target after falling
    alive = np.array([[True, False, False, False]])
    G, _ = satisfaction(pop, feats, alive)
    np.testing.assert_allclose(G, [0.25])


def test_standard_error_two_episodes():
    pop = _pop([2.0])
    T = 4
    feats = np.stack([np.full((T, 1), 2.0), np.full((T, 1), 2.5)])  # g = 1 and e^-1
    alive = np.ones((2, T), dtype=bool)
    alive[1, 2:] = False  # second episode: 2 of 4 steps alive at e^-1 -> e^-1 / 2
    G, se = satisfaction(pop, feats, alive)
    a, b = 1.0, math.exp(-1) / 2
    np.testing.assert_allclose(G, [(a + b) / 2], rtol=1e-12)
    # std with ddof=1 of two values is |a - b| / sqrt(2); / sqrt(E = 2) gives |a - b| / 2
    np.testing.assert_allclose(se, [abs(a - b) / 2], rtol=1e-12)


def test_per_user_rollouts():
    pop = _pop([2.0, 4.0])
    feats = np.empty((2, 3, 5, 1))
    feats[0] = 2.0  # user 0's own policy hits their target
    feats[1] = 4.5  # user 1's policy is half a tolerance off -> e^-1
    alive = np.ones((2, 3, 5), dtype=bool)
    G, se = satisfaction(pop, feats, alive)
    np.testing.assert_allclose(G, [1.0, math.exp(-1)], rtol=1e-12)
    np.testing.assert_allclose(se, [0.0, 0.0], atol=1e-15)


def test_satisfaction_bad_input():
    pop = _pop([2.0])
    with pytest.raises(ValueError, match="bool"):
        satisfaction(pop, np.zeros((2, 3, 1)), np.ones((2, 3)))
    with pytest.raises(ValueError, match="alive"):
        satisfaction(pop, np.zeros((2, 3, 1)), np.ones((2, 4), dtype=bool))
    with pytest.raises(ValueError, match="features"):
        satisfaction(pop, np.zeros((3, 1)), np.ones(3, dtype=bool))


def test_welfare_hand_values():
    w = welfare(np.array([0.25, 1.0, 0.5]))
    assert set(w) == {"W_util", "W_nash", "W_egal"}
    np.testing.assert_allclose(w["W_util"], 1.75 / 3)
    np.testing.assert_allclose(w["W_nash"], 0.125 ** (1 / 3))
    assert w["W_egal"] == 0.25
    assert w["W_egal"] <= w["W_nash"] <= w["W_util"]


def test_welfare_nash_zero_and_underflow():
    w = welfare(np.array([0.9, 0.0, 0.8]))
    assert w["W_nash"] == 0.0 and w["W_egal"] == 0.0
    np.testing.assert_allclose(w["W_util"], 1.7 / 3)
    # 100 users at 1e-5: the plain product underflows to 0, the log-space mean does not
    tiny = np.full(100, 1e-5)
    assert np.prod(tiny) == 0.0
    np.testing.assert_allclose(welfare(tiny)["W_nash"], 1e-5, rtol=1e-10)


def test_welfare_bad_input():
    for bad in (np.array([]), np.array([0.5, -0.1]), np.array([np.nan]), np.ones((2, 2))):
        with pytest.raises(ValueError):
            welfare(bad)


def test_spearman_matches_known_values_and_handles_ties():
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # scipy.stats.spearmanr([1, 2, 2, 3], [1, 3, 2, 4]) = 0.9486832980505138
    assert spearman([1, 2, 2, 3], [1, 3, 2, 4]) == pytest.approx(0.9486832980505138)
    assert np.isnan(spearman([1, 1, 1], [1, 2, 3])) and np.isnan(spearman([1.0], [2.0]))
    np.testing.assert_allclose(rank([3, 1, 1, 2]), [4, 1.5, 1.5, 3])


def test_policy_agreement_finds_the_user_whose_model_ranks_checkpoints_wrongly():
    # seed 3's 1.18 m/s user in miniature: the bank prefers checkpoint 2, the truth checkpoint 1
    comp = np.array([[0.1, 0.2], [0.5, 0.83], [0.9, 0.95]])
    G = np.array([[0.0, 0.1], [0.4, 0.83], [0.8, 0.56]])
    agr = policy_agreement(comp, G)
    assert agr["per_user"][0] == pytest.approx(1.0)
    assert agr["per_user"][1] == pytest.approx(0.5)
    assert agr["worst_user"] == 1 and agr["worst"] == pytest.approx(0.5)
    assert agr["serve_regret"] == pytest.approx([0.0, 0.83 - 0.56])
    assert agr["mean"] == pytest.approx(0.75) and agr["defined"] == 2 and agr["checkpoints"] == 3


def test_policy_agreement_leaves_a_user_with_constant_truth_undefined():
    comp = np.array([[0.1, 0.3], [0.6, 0.9]])
    G = np.array([[0.0, 0.2], [0.0, 0.7]])
    agr = policy_agreement(comp, G)
    assert agr["per_user"][0] is None and agr["defined"] == 1 and agr["worst_user"] == 1
    with pytest.raises(ValueError, match="shape"):
        policy_agreement(comp, G[:1])
