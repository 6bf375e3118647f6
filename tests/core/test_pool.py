"""The behaviour pool: real MuJoCo rollouts of real PPO checkpoints, cut, cached and reloaded."""

import time
from dataclasses import replace

import numpy as np
import pytest

from curripo_core.config import POOL_PROFILES
from curripo_core.pool import (
    bin_counts,
    build_pool,
    collect_segments,
    coverage,
    coverage_edges,
    load_pool,
    locate_pool,
    pool_key,
    pool_path,
    pool_policies,
    segment_velocity,
    stratify,
)
from curripo_core.ppo import target_speed_reward
from curripo_core.tasks import get_task


@pytest.fixture(scope="module")
def hc_pool(tmp_path_factory):
    return build_pool("hc-2d", "tiny", tmp_path_factory.mktemp("data"))


def test_pool_segments_are_consistent_replayable_steps(hc_pool):
    seg = hc_pool.segments
    cfg = POOL_PROFILES["tiny"]
    m, L = len(seg), cfg.segment_len
    assert seg.obs.shape == (m, L, 17) and seg.act.shape == (m, L, 6) and seg.features.shape == (m, L, 2)
    assert seg.qpos.shape == (m, L, 9) and seg.qvel.shape == (m, L, 9)
    # observation = (qpos without x, qvel) of the same state
    np.testing.assert_allclose(seg.obs[..., :8], seg.qpos[..., 1:], atol=1e-6)
    np.testing.assert_allclose(seg.obs[..., 8:], seg.qvel, atol=1e-6)
    # consecutive steps inside a segment: velocity feature = dx / dt between stored states
    dt = 0.05
    v = (seg.qpos[:, 1:, 0] - seg.qpos[:, :-1, 0]) / dt
    np.testing.assert_allclose(seg.features[:, :-1, 0], v, atol=1e-3)
    np.testing.assert_allclose(seg.features[..., 1], np.sum(seg.act.astype(np.float64) ** 2, axis=-1), rtol=1e-5)
    assert np.abs(seg.act).max() <= 1.0
    # every policy and checkpoint contributes; the random policy is marked (-1, -1)
    src = {tuple(s) for s in seg.source}
    assert {(0, 0), (0, 1), (1, 0), (1, 1), (-1, -1)} <= src
    # steps_per_checkpoint 800 on 8 envs -> 100 steps each = 4 segments each, plus one 100-step episode
    # (4 segments) per exploration noise level
    per_ckpt = (cfg.steps_per_checkpoint // 8 // L) * 8 + len(cfg.noise_stds) * (cfg.episode_steps // L)
    assert np.sum(np.all(seg.source == [0, 0], axis=1)) == per_ckpt


def test_pool_is_cached_and_shared_by_the_tasks_of_an_env(hc_pool):
    t0 = time.perf_counter()
    again = build_pool("hc-1d", "tiny", hc_pool.path.parent.parent)
    assert time.perf_counter() - t0 < 1.0  # loaded, not rebuilt
    assert again.path == hc_pool.path
    np.testing.assert_array_equal(again.segments.obs, hc_pool.segments.obs)
    assert again.segments.features.shape[-1] == 1  # hc-1d sees velocity only
    np.testing.assert_array_equal(again.segments.features[..., 0], hc_pool.segments.features[..., 0])
    s = again.velocity_summary()
    assert s["min"] <= s["median"] <= s["max"]


def test_pool_refuses_the_wrong_env_and_unknown_profiles(hc_pool):
    with pytest.raises(ValueError, match="HalfCheetah"):
        load_pool("h-1d", hc_pool.path)
    with pytest.raises(ValueError, match="unknown pool profile"):
        build_pool("hc-1d", "huge", hc_pool.path.parent.parent)
    assert pool_path(get_task("h-1d"), POOL_PROFILES["tiny"], "x", "tiny") != hc_pool.path


def test_exploration_noise_episodes_spend_more_effort_than_the_policys_own():
    from curripo_core.policy import ActorCritic

    task = get_task("hc-2d")
    pol = ActorCritic(17, 6, 64, seed=0, init_log_std=-2.0)
    own = collect_segments(task, pol, 400, seed=0, n_envs=1)
    noisy = collect_segments(task, pol, 400, seed=0, n_envs=1, noise_std=1.0)
    assert noisy.features[..., 1].mean() > 3 * own.features[..., 1].mean()  # energy = sum of squared actions
    assert np.abs(noisy.act).max() <= 1.0


def test_hopper_segments_never_cross_a_fall():
    seg = collect_segments(get_task("h-1d"), None, 2000, seed=0)
    assert len(seg) > 0
    # inside a segment every state is healthy enough to continue: no reset jump in x
    dx = np.abs(np.diff(seg.qpos[:, :, 0], axis=1))
    assert dx.max() < 0.1


# ---------------------------------------------------------------- the coverage rule, on hand-made histograms
EDGES = np.linspace(0.0, 5.0, 11)


def test_coverage_holds_when_every_bin_has_its_share_and_floor():
    counts = [50] + [100] * 10 + [30]  # 1080 policy segments, each bin 9.3 %
    rep = coverage(counts, EDGES, min_count=100)
    assert rep["ok"] and rep["failing"] == [] and rep["total"] == 1080
    assert rep["bins"][0] == "0-0.5" and rep["bins"][-1] == "4.5-5"


def test_coverage_fails_a_bin_below_the_share_even_with_many_segments():
    counts = [0] + [2000] * 9 + [120] + [0]  # the fast bin: 120 of 18120 = 0.66 %
    rep = coverage(counts, EDGES, min_count=100)
    assert not rep["ok"] and rep["failing"] == ["4.5-5"]


def test_coverage_fails_a_bin_below_the_count_floor_even_with_its_share():
    counts = [0] + [90] * 10 + [0]  # every bin 10 %, but under 100 segments
    assert coverage(counts, EDGES, min_count=0)["ok"]
    rep = coverage(counts, EDGES, min_count=100)
    assert not rep["ok"] and len(rep["failing"]) == 10


def test_coverage_counts_segments_outside_the_range_in_the_total():
    # 10 bins of 60 = 600 inside; 400 below 0 m/s: 6 % of 1000 holds, 400 more below breaks it
    assert coverage([400] + [60] * 10 + [0], EDGES)["ok"]
    assert not coverage([800] + [60] * 10 + [0], EDGES)["ok"]


def test_coverage_of_an_empty_histogram_fails_and_shape_is_checked():
    assert not coverage([0] * 12, EDGES)["ok"]
    with pytest.raises(ValueError, match="entries"):
        coverage([1] * 10, EDGES)


def test_bin_counts_puts_an_edge_into_the_bin_it_starts():
    v = np.array([-0.1, 0.0, 0.49, 0.5, 4.99, 5.0, 7.0])
    c = bin_counts(v, EDGES)
    assert c[0] == 1 and c[1] == 2 and c[2] == 1 and c[10] == 1 and c[11] == 2 and c.sum() == 7


def test_stratify_caps_every_bin_and_keeps_small_bins_whole():
    rng = np.random.default_rng(0)
    v = np.concatenate([rng.uniform(0, 0.5, 500), rng.uniform(4.5, 5, 20), rng.uniform(-1, 0, 300)])
    keep = stratify(v, EDGES, cap=100, seed=1)
    c = bin_counts(v[keep], EDGES)
    assert c[1] == 100 and c[10] == 20 and c[0] == 100
    assert np.all(np.diff(keep) > 0)
    np.testing.assert_array_equal(keep, stratify(v, EDGES, cap=100, seed=1))  # seeded
    assert not np.array_equal(keep, stratify(v, EDGES, cap=100, seed=2))


# ---------------------------------------------------------------- reproducibility and the cache key
@pytest.mark.slow  # two pool builds (~25 s)
def test_the_tiny_pool_builds_identically_twice_and_its_processes_ppo_beats_reach_the_builder(tmp_path):
    """Here and in two worker processes, the same bits; and the processes' PPO rollouts beat into the builder's
    thread (compute.beat), which is what a pool build job's stall watch reads (it was not watched at all)."""
    from curripo_core.compute import beating

    here: list[int] = []
    there: list[int] = []
    with beating(lambda: here.append(1), every=0.0):
        a = build_pool("hc-1d", "tiny", tmp_path / "a", workers=1)
    with beating(lambda: there.append(1), every=0.0):
        b = build_pool("hc-1d", "tiny", tmp_path / "b", workers=2)
    assert len(here) >= 2 and len(there) >= 2  # (the workers throttle their own: one a second each)
    assert a.path.name == b.path.name
    for f in ("obs", "act", "features", "qpos", "qvel", "source"):
        np.testing.assert_array_equal(getattr(a.segments, f), getattr(b.segments, f), err_msg=f)


def test_the_pool_key_covers_ppo_settings_reward_targets_and_selection():
    task, cfg = get_task("hc-1d"), POOL_PROFILES["tiny"]
    base = pool_key(task, cfg)
    assert pool_key(get_task("hc-2d"), cfg) == base  # one pool per env
    assert pool_key(task, replace(cfg, ppo=replace(cfg.ppo, learning_rate=3e-4))) != base
    assert pool_key(task, replace(cfg, episode_steps=200)) != base
    assert pool_key(task, replace(cfg, bin_cap=50)) != base
    assert pool_key(replace(task, pool_targets=(1.0, 2.0)), cfg) != base
    assert pool_key(replace(task, pool_energy_targets=(4.0,)), cfg) != base
    assert pool_key(get_task("h-1d"), cfg) != base


def test_a_pool_without_effort_targets_keeps_the_key_it_had_before_they_existed():
    """Hopper has no effort policies, so its shipped pool (built before they existed) stays valid."""
    assert get_task("h-1d").pool_energy_targets == ()
    assert pool_key(get_task("h-1d"), POOL_PROFILES["paper"]) == "715a172818b6326c"


def test_every_target_speed_gets_one_more_policy_per_effort_target():
    cfg = POOL_PROFILES["paper"]
    hc = pool_policies(get_task("hc-1d"), cfg)
    speeds = list(get_task("hc-1d").pool_targets)
    assert hc == [(c, None) for c in speeds] + [(c, 5.5) for c in speeds]
    assert pool_policies(get_task("h-1d"), cfg) == [(c, None) for c in get_task("h-1d").pool_targets]


def test_the_effort_term_rewards_the_asked_for_control_effort():
    r = target_speed_reward(2.0, energy_target=5.0)
    feats = np.array([[2.0, 5.0, 0.0], [2.0, 1.0, 0.0], [2.0, 6.0, 0.0]], np.float32)
    np.testing.assert_allclose(r(None, None, feats), [1.0, 1.0 - 4.0 / 5.0, 1.0 - 1.0 / 5.0], rtol=1e-6)
    np.testing.assert_allclose(target_speed_reward(2.0)(None, None, feats), [1.0, 1.0, 1.0])


def test_a_capped_pool_is_a_seeded_selection_of_its_raw_build(tmp_path):
    cfg = replace(POOL_PROFILES["tiny"], bin_cap=10)
    capped = build_pool("hc-1d", ("tiny", cfg), tmp_path, workers=1)
    raw = build_pool("hc-1d", ("tiny-raw", replace(cfg, bin_cap=None)), tmp_path, workers=1)
    policy = capped.segments.source[:, 0] >= 0
    c = bin_counts(segment_velocity(capped.segments.features[policy]), coverage_edges(capped.task))
    assert c.max() <= 10
    assert capped.info["coverage_raw"] == raw.info["coverage"]
    assert capped.coverage()["counts"] == capped.info["coverage"]["counts"]
    # every kept segment is a raw segment, and every random-policy segment is kept
    raw_rows = {r.tobytes() for r in raw.segments.obs.reshape(len(raw.segments), -1)}
    assert all(r.tobytes() in raw_rows for r in capped.segments.obs.reshape(len(capped.segments), -1))
    assert (capped.segments.source[:, 0] < 0).sum() == (raw.segments.source[:, 0] < 0).sum()


@pytest.mark.parametrize("task", ["hc-1d", "h-1d"])
def test_a_shipped_pool_is_found_checked_and_refused_when_damaged(task, tmp_path, monkeypatch):
    import json

    import curripo_core.pool as pool_mod

    built = build_pool(task, "tiny", tmp_path / "build", workers=1)
    ship = tmp_path / "shipped"
    compact = pool_mod.write_compact(built, ship / built.path.name)
    assert compact.stat().st_size < built.path.stat().st_size / 3
    (ship / "MANIFEST.json").write_text(json.dumps({compact.name: {"sha256": pool_mod.file_sha256(compact)}}))
    monkeypatch.setattr(pool_mod, "SHIPPED_DIR", ship)
    fresh = tmp_path / "fresh"
    t0 = time.perf_counter()
    loaded = build_pool(task, "tiny", fresh)  # replayed from the package, no policy trained
    assert time.perf_counter() - t0 < 10
    assert loaded.path == pool_path(get_task(task), POOL_PROFILES["tiny"], fresh, "tiny")
    for f in ("obs", "act", "features", "qpos", "qvel", "source", "start"):  # bit for bit
        np.testing.assert_array_equal(getattr(loaded.segments, f), getattr(built.segments, f), err_msg=f)
    np.testing.assert_array_equal(loaded.full_features, built.full_features)
    assert loaded.info["coverage"] == built.info["coverage"] and loaded.info["key"] == built.info["key"]
    damaged = bytearray(compact.read_bytes())
    damaged[len(damaged) // 2] ^= 0xFF
    compact.write_bytes(bytes(damaged))
    with pytest.raises(ValueError, match="damaged"):
        locate_pool(task, "tiny", tmp_path / "other")


def test_policies_trained_together_are_bit_for_bit_the_policies_trained_alone():
    """The builder trains its policies in PPO batches; the shipped pools were built one policy at
    a time: each policy's segments must be the same either way (so pool keys stay valid)."""
    from curripo_core.config import to_dict
    from curripo_core.pool import _train_pool_group, _train_pool_policy

    cfg = to_dict(POOL_PROFILES["tiny"])
    together = _train_pool_group(("hc-1d", cfg, [1, 2]))  # a speed-only and an effort policy
    for i in (1, 2):
        alone, _ = _train_pool_policy(("hc-1d", cfg, i, None))
        assert len(alone) == len(together[i])
        for a, b in zip(alone, together[i]):
            for f in ("obs", "act", "features", "qpos", "qvel", "source", "start"):
                np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f"policy {i} {f}")
