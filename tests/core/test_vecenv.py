"""Our MuJoCo stepping against gymnasium's own v5 envs, and features against hand-set states."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from curripo_core.tasks import HALF_CHEETAH, HOPPER, get_task, load_model
from curripo_core.vecenv import VecEnv


@pytest.mark.parametrize("spec", [HALF_CHEETAH, HOPPER], ids=lambda s: s.env_id)
def test_stepping_equals_gymnasium(spec):
    """Same seed, same actions: identical observations, x_velocity, terminations and truncations."""
    n, seed = 3, 11
    ours = VecEnv(spec, n_envs=n, seed=seed)
    obs = ours.reset()
    envs = [gym.make(spec.env_id) for _ in range(n)]
    ref_obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)])
    np.testing.assert_allclose(obs, ref_obs, rtol=0, atol=1e-12)
    rng = np.random.default_rng(0)
    n_term = 0
    for t in range(1100):
        a = rng.uniform(-1, 1, size=(n, ours.act_dim))
        out = ours.step(a)
        for i, e in enumerate(envs):
            o, _, term, trunc, info = e.step(a[i])
            assert term == out.terminated[i] and trunc == out.truncated[i], (t, i)
            np.testing.assert_allclose(out.final_obs[i], o, rtol=0, atol=1e-9)
            np.testing.assert_allclose(out.features[i, 0], info["x_velocity"], rtol=0, atol=1e-9)
            if term or trunc:
                n_term += 1
                # both sides reset with the continuing generator of that env
                o2, _ = e.reset()
                np.testing.assert_allclose(out.obs[i], o2, rtol=0, atol=1e-12)
    assert n_term > 0  # Hopper falls under random actions; HalfCheetah truncates at 1000
    for e in envs:
        e.close()


def test_features_from_hand_set_states():
    """velocity = dx/dt, energy = sum a^2, height = qpos[1], for a state we set by hand."""
    env = VecEnv(HOPPER, n_envs=1, seed=0)
    env.reset()
    d = env.datas[0]
    d.qpos[:] = [0.0, 1.25, 0.0, 0.0, 0.0, 0.0]
    d.qvel[:] = [2.0, 0, 0, 0, 0, 0]
    mujoco.mj_forward(env.model, d)
    a = np.array([[0.5, -1.0, 0.0]])
    out = env.step(a)
    assert out.features[0, 1] == pytest.approx(1.25)
    assert out.features[0, 0] == pytest.approx((d.qpos[0] - 0.0) / env.dt, abs=1e-12)
    assert out.features[0, 0] == pytest.approx(2.0, abs=0.3)  # moving forward at ~2 m/s for 8 ms
    assert out.features[0, 2] == pytest.approx(d.qpos[1]) or out.terminated[0]
    # HalfCheetah: height is rootz, energy on six actuators
    hc = VecEnv(HALF_CHEETAH, n_envs=1, seed=0)
    hc.reset()
    out = hc.step(np.full((1, 6), 0.5))
    assert out.features[0, 1] == pytest.approx(6 * 0.25)


def test_tasks_name_their_features():
    assert get_task("HC-2D").features == ("velocity", "energy")
    assert get_task("h-2d").features == ("velocity", "height")
    with pytest.raises(ValueError, match="unknown task"):
        get_task("ant-1d")
    m = load_model(HALF_CHEETAH)
    assert m.nu == 6


def test_no_mujoco_log_left_behind(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    env = VecEnv(HALF_CHEETAH, n_envs=1, seed=0)
    env.reset()
    env.step(np.zeros((1, 6)))
    gym.make("HalfCheetah-v5").reset(seed=0)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


@pytest.mark.parametrize("spec", [HALF_CHEETAH, HOPPER], ids=lambda s: s.env_id)
def test_threaded_stepping_gives_identical_results(spec):
    a = np.random.default_rng(3).uniform(-1, 1, size=(300, 4, spec and load_model(spec).nu))
    outs = []
    for threads in (1, 2):
        env = VecEnv(spec, n_envs=4, seed=5, threads=threads)
        obs = [env.reset()]
        for t in range(300):
            r = env.step(a[t])
            obs.append(np.concatenate([r.obs, r.final_obs, r.features, r.terminated[:, None]], axis=1))
        outs.append(np.stack(obs[1:]))
    np.testing.assert_array_equal(outs[0], outs[1])


def test_set_states_repeats_a_trajectory_bit_for_bit_and_checks_its_shape():
    task = get_task("hc-1d")
    env = VecEnv(task, 2, seed=3)
    env.reset()
    env.step(np.full((2, 6), 0.3, np.float32))
    state = np.concatenate([env.qpos(), env.qvel(), env.warmstart()], axis=1)
    acts = np.random.default_rng(0).uniform(-1, 1, size=(5, 2, 6)).astype(np.float32)
    first = [env.step(a).obs for a in acts]
    again = VecEnv(task, 2, seed=99)
    again.set_states(state)
    for a, want in zip(acts, first):
        np.testing.assert_array_equal(again.step(a).obs, want)
    with pytest.raises(ValueError, match="states must be"):
        again.set_states(state[:, :-1])
