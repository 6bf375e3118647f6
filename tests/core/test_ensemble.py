"""K reward models per user (BankConfig.ensemble): fitted together, read as a lower confidence bound.

The world of test_reward_bank (a linear true reward over random segments), with one input the labels
never vary: the pool holds it at 0, so no gradient ever reaches its first-layer weights and each member
answers it as its own initialisation does. Segments that move it are where the members' labels say
nothing, and the bound must fall there and only there.
"""

from __future__ import annotations

import numpy as np
import pytest

from curripo_core.config import BankConfig
from curripo_core.data import Preferences, Segments
from curripo_core.pipeline import bank_cfg_key
from curripo_core.reward_bank import (
    compute_stats,
    ensemble_preferences,
    fit_bank,
    member_bound,
    member_rows,
    n_users_of,
    user_reward,
    zscore,
)
from curripo_core.traversal import segment_competence

D, A, L, M, K, N = 4, 2, 5, 600, 4, 2
UNSEEN = 3
"""the observation dimension the pool holds at 0."""


def _segments(seed: int, m: int = M, unseen: float = 0.0) -> Segments:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(m, L, D)).astype(np.float32) * 2.0 + 1.0
    obs[..., UNSEEN] = unseen
    act = rng.uniform(-1, 1, size=(m, L, A)).astype(np.float32)
    return Segments(obs=obs, act=act, features=np.zeros((m, L, 1), np.float32))


def _true(seg: Segments, w: np.ndarray) -> np.ndarray:
    x = np.concatenate([seg.obs, seg.act], axis=-1).astype(np.float64)
    return np.einsum("mld,nd->nm", x, w) / L


def _prefs(pool: Segments, w: np.ndarray, p: int = 400) -> Preferences:
    rng = np.random.default_rng(2)
    idx0, idx1 = rng.integers(0, len(pool), size=(2, w.shape[0], p))
    r = _true(pool, w)
    rows = np.arange(w.shape[0])[:, None]
    y = (r[rows, idx1] > r[rows, idx0]).astype(np.float32)
    return Preferences(idx0=idx0, idx1=idx1, y=y.copy(), y_oracle=y.copy())


CFG = BankConfig(hidden=32, n_layers=2, held_out=0.25, max_steps=800, eval_every=100, stop="target")


@pytest.fixture(scope="module")
def ensemble():
    pool = _segments(0)
    w = np.random.default_rng(1).normal(size=(N, D + A))
    w[:, UNSEEN] = 3.0  # the truth cares about it; the labels cannot show it, the pool never moves it
    prefs = _prefs(pool, w)
    fit = fit_bank(pool, ensemble_preferences(prefs, K), CFG, seed=0)
    return pool, w, prefs, fit, compute_stats(fit.bank, pool)


def test_an_ensemble_holds_k_distinct_members_per_user_each_recovering_its_users_reward(ensemble):
    pool, w, prefs, fit, _ = ensemble
    assert fit.bank.n_users == N * K and n_users_of(fit.bank, K) == N
    assert (fit.accuracy >= 0.9).all(), fit.accuracy
    learned, true = fit.bank.segment_scores(pool.obs, pool.act), _true(pool, w)
    for u in range(N):
        rows = member_rows(u, K)
        assert all(np.corrcoef(learned[r], true[u])[0, 1] > 0.9 for r in rows)
        first = fit.bank.weights[0].detach().numpy()[rows]
        assert all(not np.allclose(first[0], first[j]) for j in range(1, K))  # own initialisations
    one = ensemble_preferences(prefs, 1)
    assert one is prefs
    with pytest.raises(ValueError, match="does not hold 4 models per user"):
        n_users_of(fit.bank.select([0, 1, 2]), K)


def test_the_bound_falls_where_the_members_disagree_and_only_there(ensemble):
    pool, w, _, fit, stats = ensemble
    seen, unseen = _segments(5, 200), _segments(5, 200, unseen=4.0)
    alive = np.ones(200, dtype=bool)
    spread = {}
    for name, seg in (("seen", seen), ("unseen", unseen)):
        per_member, _ = segment_competence(fit.bank, stats, seg.obs, seg.act, alive)  # (N*K,): one model each
        spread[name] = per_member.reshape(N, K).std(axis=1, ddof=1)
        mean, _ = segment_competence(fit.bank, stats, seg.obs, seg.act, alive, K, 0.0)
        lcb, se = segment_competence(fit.bank, stats, seg.obs, seg.act, alive, K, 1.0)
        np.testing.assert_allclose(mean, per_member.reshape(N, K).mean(axis=1))
        np.testing.assert_allclose(lcb, np.clip(mean - spread[name], 0, 1))
        assert se.shape == (N,) and (se > 0).all()
    # where the labels spoke the members agree; where they were silent they do not, for every user
    assert (spread["seen"] < 0.05).all(), spread
    assert (spread["unseen"] > 4 * spread["seen"]).all(), spread


def test_one_member_is_the_model_itself_whatever_kappa(ensemble):
    pool, _, _, fit, stats = ensemble
    seg = _segments(6, 50, unseen=4.0)
    alive = np.r_[np.ones(40, bool), np.zeros(10, bool)]
    a, sa = segment_competence(fit.bank, stats, seg.obs, seg.act, alive, 1, 0.0)
    b, sb = segment_competence(fit.bank, stats, seg.obs, seg.act, alive, 1, 5.0)
    assert np.array_equal(a, b) and np.array_equal(sa, sb)
    v = np.arange(6.0)
    assert member_bound(v, 1, 3.0) is not None and np.array_equal(member_bound(v, 1, 3.0), v)
    np.testing.assert_allclose(member_bound(v, 3, 1.0), [1.0 - 1.0, 4.0 - 1.0])  # means 1, 4; std 1


def test_a_users_stage_reward_is_its_members_mean_minus_kappa_std(ensemble):
    pool, _, _, fit, stats = ensemble
    obs, act = pool.obs[:3].reshape(-1, D), pool.act[:3].reshape(-1, A)
    z = zscore(fit.bank, stats, obs, act)  # (N*K, B)
    for u in range(N):
        zu = z[member_rows(u, K)].astype(np.float64)
        got = user_reward(fit.bank, stats, u, K, 0.5)(obs, act, np.zeros((len(obs), 1)))
        np.testing.assert_allclose(got, zu.mean(axis=0) - 0.5 * zu.std(axis=0, ddof=1), rtol=1e-6)
    single = user_reward(fit.bank, stats, 5)(obs, act, None)  # one model per user: row 5 is a user
    np.testing.assert_allclose(single, z[5].astype(np.float64), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="user 2 is not in this bank of 2 users"):
        user_reward(fit.bank, stats, 2, K)


def test_the_default_bank_keeps_the_name_every_bank_fitted_before_ensembles_had():
    # e2efcd58: the BankConfig() key in every bank path of docs/runs/ (before the field existed)
    assert bank_cfg_key(BankConfig()) == "e2efcd58"
    assert bank_cfg_key(BankConfig(ensemble=3)) != "e2efcd58"
    with pytest.raises(ValueError, match="ensemble must be in"):
        BankConfig(ensemble=0)
