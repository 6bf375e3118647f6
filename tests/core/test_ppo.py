"""PPO: GAE by hand, gradients against torch autograd, KL, determinism, checkpoints, learning (one run, a
batch of one; batches of several: test_ppo_batches.py)."""

import math

import numpy as np
import pytest
import torch

from curripo_core.config import PPOConfig
from curripo_core.policy import ActorCritic, ServedPolicy, gaussian_kl, load_checkpoint, save_checkpoint
from curripo_core.ppo import PPO, _Work, compute_gae, target_speed_reward, train_ppo
from curripo_core.tasks import get_task

HC = get_task("hc-1d")


def test_gae_matches_hand_computation():
    g, lam = 0.9, 0.8
    r = np.array([[1.0], [2.0], [3.0]])
    v = np.array([[0.5], [1.0], [1.5]])
    dones = np.array([[0.0], [1.0], [0.0]])  # episode ends after step 1
    last = np.array([2.0])
    adv, ret = compute_gae(r, v, dones, last, g, lam)
    d2 = 3.0 + g * 2.0 - 1.5
    d1 = 2.0 - 1.0  # no bootstrap across the end
    d0 = 1.0 + g * 1.0 - 0.5
    a2, a1 = d2, d1
    a0 = d0 + g * lam * a1
    np.testing.assert_allclose(adv[:, 0], [a0, a1, a2])
    np.testing.assert_allclose(ret, adv + v)


def test_gae_with_constant_critic_and_lambda_one_is_discounted_return():
    T, g = 5, 0.95
    r = np.ones((T, 1))
    v = np.full((T, 1), 0.0)
    adv, ret = compute_gae(r, v, np.zeros((T, 1)), np.array([0.0]), g, 1.0)
    expected = [sum(g**k for k in range(T - t)) for t in range(T)]
    np.testing.assert_allclose(ret[:, 0], expected)


def _torch_loss(pol: ActorCritic, cfg: PPOConfig, x, a, old_logp, adv, ret, mu_ref, ref_log_std):
    P = {k: torch.tensor(v, dtype=torch.float64, requires_grad=True) for k, v in pol.p.items()}
    X = torch.tensor(x, dtype=torch.float64)
    h1 = torch.tanh(X @ P["actor.w1"] + P["actor.b1"])
    h2 = torch.tanh(h1 @ P["actor.w2"] + P["actor.b2"])
    mu = h2 @ P["actor.w3"] + P["actor.b3"]
    dist = torch.distributions.Normal(mu, P["log_std"].exp())
    logp = dist.log_prob(torch.tensor(a, dtype=torch.float64)).sum(-1)
    ratio = (logp - torch.tensor(old_logp, dtype=torch.float64)).exp()
    A = torch.tensor(adv, dtype=torch.float64)
    pg = -torch.min(ratio * A, ratio.clamp(1 - cfg.clip_range, 1 + cfg.clip_range) * A).mean()
    c1 = torch.tanh(X @ P["critic.w1"] + P["critic.b1"])
    c2 = torch.tanh(c1 @ P["critic.w2"] + P["critic.b2"])
    v = (c2 @ P["critic.w3"])[:, 0] + P["critic.b3"][0]
    loss = pg + cfg.vf_coef * ((v - torch.tensor(ret, dtype=torch.float64)) ** 2).mean()
    loss = loss - cfg.ent_coef * dist.entropy().sum(-1).mean()
    if cfg.kl_mode == "loss" and cfg.kl_beta > 0:
        ref = torch.distributions.Normal(
            torch.tensor(mu_ref, dtype=torch.float64), torch.tensor(ref_log_std, dtype=torch.float64).exp()
        )
        loss = loss + cfg.kl_beta * torch.distributions.kl_divergence(dist, ref).sum(-1).mean()
    loss.backward()
    return {k: t.grad.numpy() for k, t in P.items()}


@pytest.mark.parametrize("kl_mode", ["logratio", "loss"])
def test_analytic_gradient_equals_autograd(kl_mode):
    cfg = PPOConfig(kl_beta=0.3, kl_mode=kl_mode, ent_coef=0.01, minibatch_size=32)
    ppo = PPO(HC, [target_speed_reward(1.0)], cfg, seeds=[3])
    pol, pref = ppo.policies[0], ppo.refs[0]
    assert pref is not None
    rng = np.random.default_rng(0)
    pol.p["log_std"][:] = rng.normal(-0.3, 0.2, size=pol.act_dim)
    pol.p["actor.w3"][:] = rng.normal(0, 0.3, size=pol.p["actor.w3"].shape)
    pref.p["log_std"][:] = -0.5
    ppo.ref_inv_var = np.exp(-2 * pref.log_std)[None]  # as __init__ stacks it
    m = 32
    x = rng.standard_normal((m, pol.obs_dim)).astype(np.float32)
    a = rng.standard_normal((m, pol.act_dim)).astype(np.float32)
    old_logp = (pol.log_prob(x, a) + rng.normal(0, 0.3, m)).astype(np.float32)  # some ratios clip
    adv = rng.standard_normal(m).astype(np.float32)
    ret = rng.standard_normal(m).astype(np.float32)
    mu_ref = rng.standard_normal((m, pol.act_dim)).astype(np.float32)
    w = _Work(ppo, np.arange(1))
    ppo._grad(w, x[None], a[None], old_logp[None], adv[None], ret[None], mu_ref[None])
    ref = _torch_loss(pol, cfg, x, a, old_logp, adv, ret, mu_ref, pref.log_std)
    for k, gk in ref.items():
        np.testing.assert_allclose(w.G[k][0], gk, rtol=2e-3, atol=2e-5, err_msg=k)


def test_kl_is_zero_at_the_reference_and_positive_elsewhere():
    pol = ActorCritic(17, 6, seed=0)
    x = np.random.default_rng(0).standard_normal((50, 17)).astype(np.float32)
    mu = pol.actor(x).mu
    assert np.abs(gaussian_kl(mu, pol.log_std, mu, pol.log_std)).max() < 1e-6
    assert gaussian_kl(mu + 0.1, pol.log_std, mu, pol.log_std).min() > 0
    # a stage starts at its reference: identical policies before any step
    ppo = PPO(HC, [target_speed_reward(1.0)], PPOConfig(kl_beta=0.5, n_steps=16), seeds=[1])
    pol, pref = ppo.policies[0], ppo.refs[0]
    assert pref is not None
    obs = ppo.obs
    mu_p = pol.actor(pol.normalize(obs)).mu
    mu_r = pref.actor(pref.normalize(obs)).mu
    assert np.abs(gaussian_kl(mu_p, pol.log_std, mu_r, pref.log_std)).max() < 1e-7
    # during the first rollout only the running obs normaliser moves pi away from pi_ref (frozen)
    bro = ppo.collect_rollouts()
    log = ppo.compute_rewards(bro)[0]
    assert 0 <= log["kl_ref"] < 1e-3
    ro = bro.runs[0]
    np.testing.assert_allclose(ro.rewards, ro.extrinsic, atol=0.05)


def test_same_seed_same_actions_and_different_seed_differs():
    cfg = PPOConfig(n_steps=32)
    r1 = train_ppo(HC, target_speed_reward(1.0), 2 * cfg.batch_size, cfg, seed=5)
    r2 = train_ppo(HC, target_speed_reward(1.0), 2 * cfg.batch_size, cfg, seed=5)
    r3 = train_ppo(HC, target_speed_reward(1.0), 2 * cfg.batch_size, cfg, seed=6)
    np.testing.assert_array_equal(r1.policy.theta, r2.policy.theta)
    assert not np.array_equal(r1.policy.theta, r3.policy.theta)
    obs = np.random.default_rng(0).standard_normal((8, 17))
    np.testing.assert_array_equal(
        r1.policy.act(obs, np.random.default_rng(1)), r2.policy.act(obs, np.random.default_rng(1))
    )


def test_checkpoint_round_trip_gives_identical_actions(tmp_path):
    cfg = PPOConfig(n_steps=32)
    pol = train_ppo(HC, target_speed_reward(1.0), cfg.batch_size, cfg, seed=2).policy
    path = tmp_path / "p.safetensors"
    save_checkpoint(path, pol, {"task": "hc-1d"})
    back, meta = load_checkpoint(path)
    assert meta == {"task": "hc-1d"}
    obs = np.random.default_rng(0).standard_normal((16, 17)) * 3
    np.testing.assert_array_equal(pol.act(obs, deterministic=True), back.act(obs, deterministic=True))
    np.testing.assert_array_equal(pol.act(obs, np.random.default_rng(4)), back.act(obs, np.random.default_rng(4)))
    np.testing.assert_array_equal(back.obs_rms.mean, pol.obs_rms.mean)
    assert back.obs_rms.count == pol.obs_rms.count
    # a file that is not a checkpoint is refused with a reason
    from safetensors.numpy import save_file

    save_file({"x": np.zeros(1)}, str(tmp_path / "bad.safetensors"))
    with pytest.raises(ValueError, match="not a curripo policy"):
        load_checkpoint(tmp_path / "bad.safetensors")


def test_served_policy_acts_as_the_policy():
    """The serving copy (normaliser folded in, float32 weights) gives the policy's own actions, also
    for observations far outside the normaliser's clip, and the same noise for the same rng."""
    cfg = PPOConfig(n_steps=32)
    pol = train_ppo(HC, target_speed_reward(1.0), cfg.batch_size, cfg, seed=2).policy
    served = ServedPolicy(pol)
    obs = np.random.default_rng(0).standard_normal((64, 17)) * np.geomspace(0.1, 1e3, 17)
    np.testing.assert_allclose(served.act(obs), pol.act(obs, deterministic=True), atol=1e-6)
    np.testing.assert_allclose(
        served.act(obs, np.random.default_rng(3), deterministic=False),
        pol.act(obs, np.random.default_rng(3)),
        atol=1e-6,
    )
    assert np.abs(served.act(obs)).max() <= 1.0
    pol.theta[:] = 0  # a frozen copy: later training of the source does not leak into what is served
    assert not np.allclose(served.act(obs), pol.act(obs, deterministic=True))
    with pytest.raises(ValueError, match="must be"):
        served.act(obs[:, :5])


def test_warm_start_rejects_wrong_env():
    with pytest.raises(ValueError, match="warm-start"):
        PPO(get_task("h-1d"), [target_speed_reward(1.0)], PPOConfig(), inits=[ActorCritic(17, 6)])


def test_large_beta_keeps_a_stage_near_its_reference_and_zero_beta_does_not():
    """A stage pushed toward a new speed: KL to the frozen start stays small only with a large beta."""
    cfg = PPOConfig(n_steps=128)
    start = train_ppo(HC, target_speed_reward(1.0), 4 * cfg.batch_size, cfg, seed=0).policy
    kl = {}
    for beta in (0.0, 2.0):
        stage_cfg = PPOConfig(n_steps=128, kl_beta=beta)
        res = train_ppo(
            HC, target_speed_reward(4.0), 10 * stage_cfg.batch_size, stage_cfg, seed=1, init=start, ref=start
        )
        kl[beta] = np.mean([log["kl_ref"] for log in res.logs[-3:]])
    assert kl[2.0] < 0.5 * kl[0.0], kl


@pytest.mark.slow  # a learning run (~30-75 s)
def test_short_ppo_run_raises_mean_velocity():
    cfg = PPOConfig()
    res = train_ppo(HC, target_speed_reward(3.0), 40 * cfg.batch_size, cfg, seed=0)
    first = np.mean([log["mean_velocity"] for log in res.logs[:3]])
    last = np.mean([log["mean_velocity"] for log in res.logs[-3:]])
    assert last > first + 0.3, (first, last)
    for log in res.logs:
        assert math.isfinite(log["approx_kl"]) and 0 <= log["clipfrac"] <= 1


def test_rnd_bonus_shrinks_on_states_the_predictor_has_seen():
    from curripo_core.rnd import RND

    rnd = RND(obs_dim=5, hidden=64, features=16, lr=1e-3, seed=0)
    rng = np.random.default_rng(0)
    seen = rng.normal(size=(512, 5))
    novel = rng.normal(loc=4.0, size=(512, 5))
    rnd.bonus(seen)  # fixes the observation statistics on the seen states
    before = rnd.prediction_error(seen).mean()
    for _ in range(30):
        rnd.train(seen)
    after_seen, after_novel = rnd.prediction_error(seen).mean(), rnd.prediction_error(novel).mean()
    assert after_seen < 0.5 * before
    assert after_novel > 2 * after_seen


def test_ppo_with_rnd_adds_a_logged_bonus():
    cfg = PPOConfig(n_steps=32, rnd_coef=1.0)
    ppo = PPO(HC, [target_speed_reward(1.0)], cfg, seeds=[0])
    ppo.learn(2 * cfg.batch_size)
    assert all(log["rnd_bonus"] > 0 for log in ppo.logs[0])
    bro = ppo.collect_rollouts()
    ppo.compute_rewards(bro)
    assert not np.allclose(bro.runs[0].rewards, bro.runs[0].extrinsic)


def test_a_fresh_policys_weights_come_from_a_stream_apart_from_its_runs_action_noise():
    """A run of seed s draws its action noise and permutations from default_rng(s); its fresh policy's weights
    come from fresh_policy_seed(s), not from the same draws (they once did). The pool keeps its own policies'
    old seeds, so the shipped pools still rebuild from their commands."""
    from curripo_core.config import POOL_PROFILES
    from curripo_core.pool import _pool_start
    from curripo_core.ppo import fresh_policy, fresh_policy_seed

    cfg = PPOConfig(n_steps=16)
    ppo = PPO(HC, [target_speed_reward(1.0)], cfg, seeds=[5])
    np.testing.assert_array_equal(ppo.policies[0].theta, fresh_policy(17, 6, cfg, fresh_policy_seed(5)).theta)
    assert fresh_policy_seed(5) != 5 and fresh_policy_seed(5) != fresh_policy_seed(6)
    coupled = ActorCritic(17, 6, seed=5)
    assert not np.array_equal(ppo.policies[0].theta, coupled.theta)
    pool_cfg = POOL_PROFILES["tiny"]
    old = ActorCritic(17, 6, pool_cfg.ppo.hidden, seed=pool_cfg.seed + 1, init_log_std=pool_cfg.ppo.init_log_std)
    np.testing.assert_array_equal(_pool_start(HC, pool_cfg, 1).theta, old.theta)
