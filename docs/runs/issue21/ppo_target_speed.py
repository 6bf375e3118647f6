"""The slow test's PPO run (tests/core/test_slow.py::test_ppo_learns_a_target_speed_from_scratch) on other seeds,
and the start it learns from (one 2,048-step rollout). Results: ppo-target-speed-s0-4.json.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python docs/runs/issue21/ppo_target_speed.py <seed> [steps]``.
"""

import json
import sys

import numpy as np

from curripo_core.config import PPOConfig
from curripo_core.metrics import evaluate_policy
from curripo_core.ppo import target_speed_reward, train_ppo
from curripo_core.tasks import get_task
from curripo_core.users import Population


def main(seed: int, steps: int) -> dict:
    task = get_task("hc-1d")
    res = train_ppo(task, target_speed_reward(1.0), steps, PPOConfig(), seed=seed)
    pop = Population(np.array([[1.0]]), np.array([[0.5]]), np.array([1.0]), task.name)
    G, _se, info = evaluate_policy(task, res.policy, pop, episodes=10, seed=1)
    return {"seed": seed, "steps": steps, "G": float(G[0]), **info}


if __name__ == "__main__":
    print(json.dumps(main(int(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) > 2 else 400_000)))
