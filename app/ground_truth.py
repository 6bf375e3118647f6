"""Ground truth of scripted users in the service: their profile -> a core Population -> G(w, u).

A person has no ground truth; a scripted user declares one at creation (``POST /users`` with
``scripted``), stored in ``user.scripted``. The traversal executor measures G(w, u) of every new
wake checkpoint for the traversal's scripted users (``competence.g``), and ``GET /traversals/{id}``
reports the policy-level agreement of their reward models with it (``curripo_core.metrics``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from curripo_core.config import EvalConfig
from curripo_core.metrics import evaluate_policy, policy_agreement
from curripo_core.users import Population

G_EPISODES = EvalConfig().episodes
"""fresh stochastic episodes per checkpoint (the core's default); each lasts the traversal's probe_steps."""


def scripted_population(task, profiles: Sequence[Mapping[str, Any]]) -> Population:
    """The Population of these stored profiles ({target, eta, bandwidth}, one per user, in order)."""
    return Population(
        targets=np.array([p["target"] for p in profiles], np.float64),
        eta=np.array([p["eta"] for p in profiles], np.float64),
        b=np.array([p["bandwidth"] for p in profiles], np.float64),
        task=task.name,
    )


def g_seed(traversal_id: int, wake_index: int) -> int:
    """The evaluation seed of one checkpoint: fixed by the traversal and the checkpoint's place in its wake."""
    return 1_000_003 * int(traversal_id) + int(wake_index)


def checkpoint_g(task, policy, pop: Population, horizon: int, traversal_id: int, wake_index: int) -> np.ndarray:
    """G(w, u) of one checkpoint for every user of ``pop`` (one set of rollouts shared by all): (N,)."""
    G, _, _ = evaluate_policy(
        task, policy, pop, episodes=G_EPISODES, horizon=horizon, seed=g_seed(traversal_id, wake_index)
    )
    return G


def agreement(user_ids: list[int], checkpoint_ids: list[int], comp: np.ndarray, G: np.ndarray) -> dict:
    """``policy_agreement`` of (checkpoints, users) tables, its per-user values keyed by user id (str, as
    the traversal's other tables) and ``worst_user`` as a user id. No checkpoint yet: nothing defined."""
    if len(checkpoint_ids) == 0:
        none = {str(u): None for u in user_ids}
        return {
            "user_ids": user_ids,
            "checkpoint_ids": [],
            "per_user": none,
            "mean": None,
            "worst": None,
            "worst_user": None,
            "defined": 0,
            "checkpoints": 0,
            "serve_regret": dict(none),
            "mean_serve_regret": None,
        }
    a = policy_agreement(comp, G)
    return {
        **a,
        "user_ids": user_ids,
        "checkpoint_ids": checkpoint_ids,
        "per_user": {str(u): r for u, r in zip(user_ids, a["per_user"])},
        "serve_regret": {str(u): r for u, r in zip(user_ids, a["serve_regret"])},
        "worst_user": None if a["worst_user"] is None else user_ids[a["worst_user"]],
    }
