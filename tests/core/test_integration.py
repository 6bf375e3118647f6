"""Pool -> users -> labels -> bank -> PPO on a user's z-scored reward model, on real MuJoCo."""

import numpy as np
import pytest

from curripo_core.config import BankConfig, PPOConfig
from curripo_core.metrics import evaluate_policy, welfare
from curripo_core.pipeline import population_for
from curripo_core.pool import build_pool
from curripo_core.ppo import train_ppo
from curripo_core.reward_bank import compute_stats, fit_bank, user_reward
from curripo_core.users import make_preferences


@pytest.fixture(scope="module")
def setting(tmp_path_factory):
    pool = build_pool("hc-1d", "tiny", tmp_path_factory.mktemp("data"))
    pop = population_for(pool, 3, seed=0)
    prefs = make_preferences(pop, pool.segments, 400, "oracle", 0)
    cfg = BankConfig(max_steps=300, eval_every=100)
    fit = fit_bank(pool.segments, prefs, cfg, 0)
    return pool, pop, fit, compute_stats(fit.bank, pool.segments)


def test_user_reward_is_standardised_over_the_pool(setting):
    pool, pop, fit, stats = setting
    seg = pool.segments
    r = user_reward(fit.bank, stats, 1)
    obs, act = seg.obs.reshape(-1, seg.obs.shape[-1]), seg.act.reshape(-1, seg.act.shape[-1])
    z = r(obs, act, None)
    assert z.shape == (obs.shape[0],)
    assert abs(z.mean()) < 1e-3 and abs(z.std() - 1) < 1e-3
    with pytest.raises(ValueError, match="not in this bank"):
        user_reward(fit.bank, stats, 3)


def test_ppo_on_a_reward_model_and_ground_truth_evaluation(setting):
    pool, pop, fit, stats = setting
    cfg = PPOConfig(n_steps=64)
    res = train_ppo(pool.task, user_reward(fit.bank, stats, 0), 3 * cfg.batch_size, cfg, seed=0)
    assert len(res.logs) == 3 and np.isfinite(res.logs[-1]["mean_reward"])
    G, se, info = evaluate_policy(pool.task, res.policy, pop, episodes=3, horizon=200, seed=0)
    assert G.shape == (3,) and np.all((0 <= G) & (G <= 1)) and np.all(se >= 0)
    assert set(welfare(G)) == {"W_util", "W_nash", "W_egal"}
    assert info["alive_fraction"] == 1.0  # HalfCheetah never terminates
