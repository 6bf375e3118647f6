"""Reward model bank: batched network == per-user MLPs, Bradley-Terry fit, pool statistics, files."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from safetensors import safe_open
from torch import nn

from curripo_core.config import BankConfig
from curripo_core.data import Preferences, Segments
from curripo_core.reward_bank import (
    BankStats,
    RewardBank,
    assemble_bank,
    competence,
    compute_stats,
    ecdf,
    fit_bank,
    load_bank,
    pool_input_stats,
    save_bank,
    zscore,
)

D, A, L, M = 4, 2, 5, 600


def _pool(seed: int = 0, m: int = M) -> Segments:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(m, L, D)).astype(np.float32) * 2.0 + 1.0
    act = rng.uniform(-1, 1, size=(m, L, A)).astype(np.float32)
    return Segments(obs=obs, act=act, features=np.zeros((m, L, 1), np.float32))


def _true_w(n: int, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, D + A))


def _true_segment_scores(pool: Segments, w: np.ndarray) -> np.ndarray:
    x = np.concatenate([pool.obs, pool.act], axis=-1).astype(np.float64)  # (M, L, D+A)
    return np.einsum("mld,nd->nm", x, w) / L  # (N, M) mean over steps of w . [s, a]


def _prefs(pool: Segments, w: np.ndarray, p: int = 400, seed: int = 2) -> Preferences:
    rng = np.random.default_rng(seed)
    n = w.shape[0]
    idx0 = rng.integers(0, len(pool), size=(n, p))
    idx1 = rng.integers(0, len(pool), size=(n, p))
    r = _true_segment_scores(pool, w)
    rows = np.arange(n)[:, None]
    y = (r[rows, idx1] > r[rows, idx0]).astype(np.float32)
    return Preferences(idx0=idx0, idx1=idx1, y=y.copy(), y_oracle=y.copy())


CFG = BankConfig(
    hidden=32,
    n_layers=2,
    held_out=0.25,
    batch_pairs=32,
    learning_rate=3e-3,
    max_steps=800,
    eval_every=100,
    target_accuracy=0.9,
    stop="target",
)  # the paper's rule; plateau tested apart


@pytest.fixture(scope="module")
def linear_fit():
    pool = _pool()
    w = _true_w(3)
    prefs = _prefs(pool, w)
    return pool, w, prefs, fit_bank(pool, prefs, CFG, seed=0)


def _bank(n=3, hidden=8, n_layers=3, seed=0) -> RewardBank:
    bank = RewardBank(n, D, A, hidden=hidden, n_layers=n_layers, seed=seed)
    bank.set_input_stats(np.linspace(-0.5, 0.5, D + A), np.linspace(0.5, 2.0, D + A))
    return bank


# --------------------------------------------------------------------------- batched == loop
def test_batched_bank_equals_per_user_loop():
    n = 4
    bank = _bank(n)
    mlps = []
    for u in range(n):
        layers: list[nn.Module] = []
        for i, (w, b) in enumerate(zip(bank.weights, bank.biases)):
            lin = nn.Linear(w.shape[1], w.shape[2])
            with torch.no_grad():
                lin.weight.copy_(w[u].T)
                lin.bias.copy_(b[u])
            layers.append(lin)
            if i < len(bank.weights) - 1:
                layers.append(nn.LeakyReLU())
        mlps.append(nn.Sequential(*layers))
    assert len(mlps[0]) == 2 * bank.n_layers + 1

    rng = np.random.default_rng(3)
    obs, act = rng.normal(size=(7, D)).astype(np.float32), rng.normal(size=(7, A)).astype(np.float32)
    x = (torch.cat([torch.from_numpy(obs), torch.from_numpy(act)], -1) - bank.input_mean) / bank.input_std
    with torch.no_grad():
        loop = torch.stack([mlps[u](x).squeeze(-1) for u in range(n)])
        got = bank.score_all(obs, act)
    assert got.shape == (n, 7)
    torch.testing.assert_close(got, loop, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(got[0], got[1])  # users really differ

    obs_u, act_u = rng.normal(size=(n, 5, D)).astype(np.float32), rng.normal(size=(n, 5, A)).astype(np.float32)
    xu = (torch.cat([torch.from_numpy(obs_u), torch.from_numpy(act_u)], -1) - bank.input_mean) / bank.input_std
    with torch.no_grad():
        loop_u = torch.stack([mlps[u](xu[u]).squeeze(-1) for u in range(n)])
        got_u = bank.score_per_user(obs_u, act_u)
    torch.testing.assert_close(got_u, loop_u, atol=1e-5, rtol=1e-5)

    # a user subset / slice is the same function
    with torch.no_grad():
        torch.testing.assert_close(bank.user(2).score_all(obs, act)[0], got[2])
        torch.testing.assert_close(bank.select([3, 1]).score_all(obs, act), got[[3, 1]])
        torch.testing.assert_close(bank.score_all(obs, act, users=[3, 1]), got[[3, 1]])


def test_init_matches_linear_default_and_is_per_user_deterministic():
    big, small = RewardBank(5, D, A, 16, 2, seed=7), RewardBank(2, D, A, 16, 2, seed=7)
    for wb, ws in zip(big.weights, small.weights):
        torch.testing.assert_close(wb[:2], ws, atol=0, rtol=0)  # user u's init does not depend on N
        bound, top = 1 / np.sqrt(wb.shape[1]), float(wb.detach().abs().max())
        assert 0.8 * bound < top <= bound
    other = RewardBank(2, D, A, 16, 2, seed=8)
    assert not torch.equal(other.weights[0], small.weights[0])


def test_segment_scores_are_step_means_and_chunking_is_exact():
    bank = _bank(3)
    pool = _pool(m=37)
    full = bank.segment_scores(pool.obs, pool.act)
    assert full.shape == (3, 37) and full.dtype == np.float32
    with torch.no_grad():
        steps = bank.score_all(pool.obs.reshape(-1, D), pool.act.reshape(-1, A)).reshape(3, 37, L)
    np.testing.assert_allclose(full, steps.mean(-1).numpy(), atol=1e-6)
    np.testing.assert_allclose(bank.segment_scores(pool.obs, pool.act, chunk=5), full, atol=1e-6)
    np.testing.assert_allclose(bank.segment_scores(pool.obs, pool.act, users=[2]), full[[2]], atol=1e-6)


# --------------------------------------------------------------------------- Bradley-Terry fit
def test_bt_recovers_known_linear_reward(linear_fit):
    pool, w, prefs, res = linear_fit
    assert res.accuracy.shape == (3,)
    assert (res.accuracy >= 0.9).all(), res.accuracy
    assert res.below_target == []
    assert (res.train_accuracy >= 0.9).all()
    assert res.steps <= CFG.max_steps and res.history and res.history[-1][0] == res.steps
    assert (res.reached_at > 0).all()
    learned = res.bank.segment_scores(pool.obs, pool.act)
    true = _true_segment_scores(pool, w)
    for u in range(3):
        assert np.corrcoef(learned[u], true[u])[0, 1] > 0.9
        # and not just any user's reward: the other users' true rewards fit worse
        others = [np.corrcoef(learned[u], true[v])[0, 1] for v in range(3) if v != u]
        assert max(others) < np.corrcoef(learned[u], true[u])[0, 1]
    # input stats were taken from the pool
    mean, std = pool_input_stats(pool)
    np.testing.assert_allclose(res.bank.input_mean.numpy(), mean, rtol=1e-5)
    np.testing.assert_allclose(res.bank.input_std.numpy(), std, rtol=1e-5)


def test_frozen_users_keep_their_weights_and_accuracy():
    pool = _pool()
    w = _true_w(3)
    prefs = _prefs(pool, w)
    seen = []
    cfg = dataclasses.replace(CFG, max_steps=400, eval_every=50, target_accuracy=0.8)
    res = fit_bank(pool, prefs, cfg, seed=0, progress=lambda s, t, a: seen.append((s, t, a)))
    assert [s for s, _, _ in seen] == [h[0] for h in res.history] and all(t == 400 for _, t, _ in seen)
    assert (res.accuracy >= 0.8).all() and res.steps < 400  # stopped early once all reached 0.8
    assert res.steps == res.reached_at.max()


def test_soft_labels_half_pull_logit_differences_to_zero(linear_fit):
    pool, _, prefs, res = linear_fit
    half = Preferences(prefs.idx0, prefs.idx1, np.full_like(prefs.y, 0.5), prefs.y_oracle)
    rows = np.arange(3)[:, None]

    def mean_abs_diff(bank):
        s = bank.segment_scores(pool.obs, pool.act)
        return np.abs(s[rows, prefs.idx1] - s[rows, prefs.idx0]).mean(axis=1)

    before = mean_abs_diff(res.bank)
    cfg = dataclasses.replace(CFG, max_steps=300, learning_rate=3e-3)
    soft = fit_bank(pool, half, cfg, seed=0, init=res.bank)
    after = mean_abs_diff(soft.bank)
    assert (before > 1.0).all()
    assert (after < 0.1 * before).all() and (after < 0.3).all(), (before, after)
    assert soft.below_target == [0, 1, 2]  # it forgot the preference, so accuracy collapsed
    # the warm start copied init and did not modify it
    np.testing.assert_allclose(mean_abs_diff(res.bank), before)


def test_skipped_labels_are_dropped_and_unlabelled_user_is_below_target():
    pool = _pool()
    w = _true_w(3)
    prefs = _prefs(pool, w, p=600)
    y = prefs.y.copy()
    rng = np.random.default_rng(5)
    y[0, rng.random(600) < 0.5] = np.nan  # user 0: half skipped
    y[1, rng.random(600) < 0.2] = np.nan  # user 1: a fifth skipped (different valid counts)
    y[2, :] = np.nan  # user 2: nothing labelled
    res = fit_bank(pool, Preferences(prefs.idx0, prefs.idx1, y, prefs.y_oracle), CFG, seed=0)
    n_hold = int(round(CFG.held_out * 600))
    assert res.n_train[2] == 0 and 0 < res.n_train[0] < res.n_train[1] < 600 - n_hold
    assert res.accuracy[0] >= 0.9 and res.accuracy[1] >= 0.9
    assert res.below_target == [2]
    assert np.isnan(res.train_accuracy[2]) and np.isfinite(res.accuracy[2])  # oracle still scores it
    # user 2 cannot hold up early stopping: the fit ends once users 0 and 1 have reached the target
    assert res.reached_at[2] == -1 and (res.reached_at[:2] > 0).all() and res.steps == res.reached_at.max()
    # user 2 learned nothing: its weights are exactly its initial ones
    fresh = RewardBank(3, D, A, CFG.hidden, CFG.n_layers, seed=0)
    for wf, wr in zip(fresh.weights, res.bank.weights):
        torch.testing.assert_close(wr[2], wf[2], atol=0, rtol=0)
        assert not torch.equal(wr[0], wf[0])


def test_nan_labels_really_are_excluded():
    """Labels that are NaN would poison the loss if used: a bank trained with NaNs must stay finite,
    and a user whose labelled pairs are all wrong learns the reverse (proving the NaN ones carried
    no weight)."""
    pool = _pool()
    w = _true_w(1)
    prefs = _prefs(pool, w, p=400)
    y = 1.0 - prefs.y  # every label reversed ...
    y[0, ::2] = np.nan  # ... and half skipped
    cfg = dataclasses.replace(CFG, max_steps=300)
    res = fit_bank(pool, Preferences(prefs.idx0, prefs.idx1, y, prefs.y_oracle), cfg, seed=0)
    assert all(torch.isfinite(p).all() for p in res.bank.parameters())
    assert res.accuracy[0] < 0.1 and res.train_accuracy[0] > 0.9


def test_same_seed_same_fit_and_different_seed_differs():
    pool = _pool()
    prefs = _prefs(pool, _true_w(2))
    cfg = dataclasses.replace(CFG, max_steps=60, eval_every=30)
    a, b = fit_bank(pool, prefs, cfg, seed=11), fit_bank(pool, prefs, cfg, seed=11)
    c = fit_bank(pool, prefs, cfg, seed=12)
    sa, sb, sc = (r.bank.segment_scores(pool.obs, pool.act) for r in (a, b, c))
    np.testing.assert_array_equal(sa, sb)
    np.testing.assert_array_equal(a.accuracy, b.accuracy)
    assert a.history == b.history
    assert not np.allclose(sa, sc)


# --------------------------------------------------------------------------- pool statistics
def test_zscore_over_pool_is_standardised(linear_fit):
    pool, _, _, res = linear_fit
    stats = compute_stats(res.bank, pool, chunk=64)
    obs, act = pool.obs.reshape(-1, D), pool.act.reshape(-1, A)
    with torch.no_grad():
        f = res.bank.score_all(obs, act).double().numpy()
    np.testing.assert_allclose(stats.mu, f.mean(1), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(stats.sigma, f.std(1), rtol=1e-5, atol=1e-5)
    z = zscore(res.bank, stats, obs, act)
    assert z.shape == (3, M * L)
    np.testing.assert_allclose(z.mean(1), 0, atol=1e-4)
    np.testing.assert_allclose(z.std(1), 1, atol=1e-4)
    np.testing.assert_allclose(zscore(res.bank, stats, obs[:9], act[:9], users=[2, 0]), z[[2, 0], :9], atol=1e-5)
    seg = res.bank.segment_scores(pool.obs, pool.act)
    np.testing.assert_array_equal(stats.sorted_scores, np.sort(seg, axis=1))


def test_ecdf_hand_case():
    stats = BankStats(
        mu=np.zeros(2),
        sigma=np.ones(2),
        sorted_scores=np.array([[1.0, 2.0, 3.0, 4.0], [1.0, 1.0, 2.0, 5.0]], np.float32),
    )
    q = np.array([[0.0, 1.0, 2.5, 4.0, 9.0], [0.5, 1.0, 1.5, 5.0, 4.9]], np.float32)
    got = ecdf(stats, q)
    np.testing.assert_allclose(got, [[0, 0.25, 0.5, 1, 1], [0, 0.5, 0.5, 1, 0.75]])
    grid = np.linspace(-1, 6, 50, dtype=np.float32)[None].repeat(2, 0)
    e = ecdf(stats, grid)
    assert (np.diff(e, axis=1) >= 0).all() and e[:, 0].max() == 0 and e[:, -1].min() == 1
    np.testing.assert_allclose(competence(stats, q), got.mean(1))
    np.testing.assert_allclose(ecdf(stats, q[[1]], users=[1]), got[[1]])
    with pytest.raises(ValueError):
        ecdf(stats, q[:1])


def test_competence_of_pool_itself_is_half(linear_fit):
    pool, _, _, res = linear_fit
    stats = compute_stats(res.bank, pool)
    comp = competence(stats, res.bank.segment_scores(pool.obs, pool.act))
    assert comp.shape == (3,)
    np.testing.assert_allclose(comp, (M + 1) / (2 * M), atol=1e-6)  # ranks 1..M over M, no ties
    # the pool's best segments are near the top
    top = np.sort(res.bank.segment_scores(pool.obs, pool.act), axis=1)[:, -10:]
    assert (competence(stats, top) > 0.98).all()


# --------------------------------------------------------------------------- files
def test_save_load_round_trip(tmp_path, linear_fit):
    pool, _, _, res = linear_fit
    stats = compute_stats(res.bank, pool)
    path = tmp_path / "bank.safetensors"
    save_bank(path, res.bank, stats, meta={"task": "HC-1D", "accuracy": res.accuracy.tolist()})
    bank, st, meta = load_bank(path)
    assert bank.config() == res.bank.config()
    np.testing.assert_array_equal(bank.segment_scores(pool.obs, pool.act), res.bank.segment_scores(pool.obs, pool.act))
    np.testing.assert_array_equal(st.mu, stats.mu)
    np.testing.assert_array_equal(st.sigma, stats.sigma)
    np.testing.assert_array_equal(st.sorted_scores, stats.sorted_scores)
    assert meta == {"task": "HC-1D", "accuracy": res.accuracy.tolist()}
    with safe_open(str(path), framework="pt") as f:  # one plain safetensors file, config in metadata
        md = f.metadata()
        assert md["schema_version"] == "1" and '"hidden": 32' in md["config"]
        assert "layers.0.weight" in f.keys() and "stats.sorted_scores" in f.keys()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bank.safetensors"]

    save_bank(tmp_path / "bare.safetensors", res.bank.user(1))
    b1, s1, m1 = load_bank(tmp_path / "bare.safetensors")
    assert s1 is None and m1 == {} and b1.n_users == 1
    np.testing.assert_allclose(
        b1.segment_scores(pool.obs, pool.act)[0],  # other N: other matmul blocking
        res.bank.segment_scores(pool.obs, pool.act)[1],
        rtol=1e-5,
        atol=1e-5,
    )
    with pytest.raises(TypeError):
        save_bank(tmp_path / "x.safetensors", res.bank, meta={"bad": object()})


def _held_out_accuracy(bank: RewardBank, pool: Segments, prefs: Preferences, cfg: BankConfig, seed: int) -> np.ndarray:
    """Recompute fit_bank's held-out accuracy from the returned bank (same seeded split)."""
    n, p = prefs.idx0.shape
    s_split, _ = np.random.SeedSequence([int(seed), 0x5EED]).generate_state(2)
    perm = np.argsort(np.random.default_rng(int(s_split)).random((n, p)), axis=1)
    hold = perm[:, : min(max(int(round(cfg.held_out * p)), 1), p - 1)]
    sc = bank.segment_scores(pool.obs, pool.act)
    rows = np.arange(n)[:, None]
    d = sc[rows, np.take_along_axis(prefs.idx1, hold, 1)] - sc[rows, np.take_along_axis(prefs.idx0, hold, 1)]
    y = np.take_along_axis(prefs.y_oracle, hold, 1)
    return (((d > 0) & (y > 0.5)) | ((d < 0) & (y < 0.5))).mean(axis=1)


@pytest.mark.slow  # a long fit (~30 s)
def test_plateau_stop_trains_past_the_bar_and_keeps_each_users_best_weights():
    pool = _pool()
    w = _true_w(3)
    prefs = _prefs(pool, w, p=600)
    bar = dataclasses.replace(CFG, max_steps=1500, eval_every=50, target_accuracy=0.8)
    plat = dataclasses.replace(bar, stop="plateau", patience=4)
    at_bar, at_plateau = fit_bank(pool, prefs, bar, seed=0), fit_bank(pool, prefs, plat, seed=0)
    assert at_plateau.steps > at_bar.steps  # it did not stop at the first 0.8
    assert (at_plateau.accuracy >= at_bar.accuracy).all() and at_plateau.accuracy.mean() > at_bar.accuracy.mean()
    # the reported accuracy is that of the weights returned (the best evaluation), not of the last step
    np.testing.assert_allclose(_held_out_accuracy(at_plateau.bank, pool, prefs, plat, 0), at_plateau.accuracy)
    assert (at_plateau.reached_at > 0).all() and at_plateau.below_target == []


def test_bank_config_refuses_an_unknown_stop_rule():
    with pytest.raises(ValueError, match="stop"):
        BankConfig(stop="early")


def _saved(path, n: int, seed: int, mean: float = 0.0):
    bank = RewardBank(n, 5, 2, hidden=8, n_layers=2, seed=seed)
    bank.set_input_stats(np.full(7, mean), np.ones(7))
    rng = np.random.default_rng(seed)
    stats = BankStats(rng.normal(size=n), rng.uniform(1, 2, n), np.sort(rng.normal(size=(n, 6)), 1).astype(np.float32))
    save_bank(path, bank, stats)
    return bank, stats


def test_an_assembled_bank_scores_each_member_exactly_as_its_own_file_did(tmp_path):
    """Users trained in different jobs live in different files; a traversal over all of them reads one
    bank assembled from each user's latest model: same scores, same pool statistics, in member order."""
    a, sa = _saved(tmp_path / "a.safetensors", 3, seed=1)
    b, sb = _saved(tmp_path / "b.safetensors", 2, seed=2)
    members = [(tmp_path / "b.safetensors", 1), (tmp_path / "a.safetensors", 2), (tmp_path / "a.safetensors", 0)]
    bank, stats = assemble_bank(members)
    x = torch.randn(32, 7)
    with torch.no_grad():
        want = torch.stack([b(x)[1], a(x)[2], a(x)[0]])
        assert bank.n_users == 3 and torch.equal(bank(x), want)
    assert np.array_equal(stats.mu, [sb.mu[1], sa.mu[2], sa.mu[0]])
    assert np.array_equal(
        stats.sorted_scores, np.stack([sb.sorted_scores[1], sa.sorted_scores[2], sa.sorted_scores[0]])
    )
    # and it round-trips like any bank
    save_bank(tmp_path / "joined.safetensors", bank, stats)
    again, again_stats, _ = load_bank(tmp_path / "joined.safetensors")
    with torch.no_grad():
        assert torch.equal(again(x), want)
    assert np.array_equal(again_stats.sigma, stats.sigma)


def test_assembling_banks_fitted_on_another_pool_or_a_missing_user_is_refused(tmp_path):
    _saved(tmp_path / "a.safetensors", 2, seed=1)
    _saved(tmp_path / "other.safetensors", 2, seed=2, mean=0.5)  # another pool's input normalisation
    with pytest.raises(ValueError, match="another pool"):
        assemble_bank([(tmp_path / "a.safetensors", 0), (tmp_path / "other.safetensors", 0)])
    with pytest.raises(ValueError, match="no user 2"):
        assemble_bank([(tmp_path / "a.safetensors", 2)])
    with pytest.raises(ValueError, match="at least one"):
        assemble_bank([])


def test_segments_beyond_the_pool_with_the_pools_input_stats_fit_the_bank_the_pool_alone_fits():
    """The service fits on the pool, then probe segments (issue 19): with the pool's normaliser given, segments
    no label names change nothing, so a person's labels on the pool alone give the same bank as before."""
    pool, extra = _pool(), _pool(seed=9, m=50)
    w = _true_w(2)
    prefs = _prefs(pool, w, p=120)
    cfg = dataclasses.replace(CFG, max_steps=200)
    alone = fit_bank(pool, prefs, cfg, seed=3)
    both = Segments(
        np.concatenate([pool.obs, extra.obs * 5.0]),  # far from the pool: their own stats would differ
        np.concatenate([pool.act, extra.act]),
        np.concatenate([pool.features, extra.features]),
    )
    same = fit_bank(both, prefs, cfg, seed=3, input_stats=pool_input_stats(pool))
    moved = fit_bank(both, prefs, cfg, seed=3)
    assert torch.equal(same.bank.input_mean, alone.bank.input_mean)
    assert np.array_equal(same.bank.segment_scores(pool.obs, pool.act), alone.bank.segment_scores(pool.obs, pool.act))
    assert not torch.equal(moved.bank.input_mean, alone.bank.input_mean)  # the extra segments' own stats do move it
