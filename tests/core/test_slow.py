"""Long checks (minutes): `make test-slow`. They back the figures in docs/."""

import numpy as np
import pytest

from curripo_core.config import PPOConfig
from curripo_core.metrics import evaluate_policy
from curripo_core.pipeline import fit_population_bank
from curripo_core.ppo import target_speed_reward, train_ppo
from curripo_core.tasks import get_task
from curripo_core.users import Population

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("feedback", ["oracle"])
def test_bank_of_100_users_on_the_paper_pool_reaches_90_percent(tmp_path, feedback):
    out = fit_population_bank("hc-1d", 100, feedback, 0, "paper", tmp_path)
    assert len(out["accuracy"]) == 100
    assert out["below_90"] <= 5, out["below_users"]


def test_ppo_learns_a_target_speed_from_scratch():
    """400K steps on the 1 m/s target-speed reward take a fresh policy from standing (G 0.18-0.19, -0.06 to
    -0.02 m/s after one rollout, seeds 0-2) to running near the target. Measured on seeds 0-4 (2026-12-21, after
    the fresh policy's weights got a seed stream of their own): G 0.499, 0.548, 0.914, 0.881, 0.517 and
    0.70-0.98 m/s, so the bar is twice the start's G and 0.6 m/s; G > 0.5 on seed 0 alone (the test before) sat
    on that spread's lower edge and failed at 0.499 (docs/runs/issue21/ppo-target-speed-s0-4.json)."""
    task = get_task("hc-1d")
    res = train_ppo(task, target_speed_reward(1.0), 400_000, PPOConfig(), seed=0)
    pop = Population(np.array([[1.0]]), np.array([[0.5]]), np.array([1.0]), task.name)
    G, se, info = evaluate_policy(task, res.policy, pop, episodes=10, seed=1)
    assert G[0] > 0.4 and info["mean_velocity"] > 0.6, (G, info)
