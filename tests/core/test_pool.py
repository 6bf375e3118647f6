"""The behaviour pool: real MuJoCo rollouts of real PPO checkpoints, cut, cached and reloaded."""

import time

import numpy as np
import pytest

from curripo_core.config import POOL_PROFILES
from curripo_core.pool import build_pool, collect_segments, load_pool, pool_path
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
    # a 1000-step HalfCheetah episode gives 40 segments: steps_per_checkpoint 800 on 8 envs -> 100 steps each
    per_ckpt = (cfg.steps_per_checkpoint // 8 // L) * 8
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


def test_hopper_segments_never_cross_a_fall():
    seg = collect_segments(get_task("h-1d"), None, 2000, seed=0)
    assert len(seg) > 0
    # inside a segment every state is healthy enough to continue: no reset jump in x
    dx = np.abs(np.diff(seg.qpos[:, :, 0], axis=1))
    assert dx.max() < 0.1
