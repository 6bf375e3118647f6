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
    task = get_task("hc-1d")
    res = train_ppo(task, target_speed_reward(1.0), 400_000, PPOConfig(), seed=0)
    pop = Population(np.array([[1.0]]), np.array([[0.5]]), np.array([1.0]), task.name)
    G, se, info = evaluate_policy(task, res.policy, pop, episodes=10, seed=1)
    assert G[0] > 0.5, (G, info)
