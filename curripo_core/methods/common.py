"""What every method of `curripo run` takes (:class:`Setting`) and the measurements they share."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..compute import Compute, LocalCompute
from ..config import BankConfig, EvalConfig, PPOConfig
from ..data import Preferences, Segments
from ..users import Population

if TYPE_CHECKING:
    from ..experiments import RunProfile
    from ..policy import ActorCritic

Log = Callable[[str], None]
RewardFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""What a PPO run reads as its reward: (obs (B, D), act (B, A), features (B, F)) -> (B,). The one interface every
reward model gives PPO (the bank's reward_bank.user_reward, VPL's vpl.latent_reward)."""


@dataclass
class Setting:
    """One run's inputs, as run_setting prepared them: the task, the users' bank (their reward models fitted
    on the pool's labels) and its pool statistics, the ground-truth population, the profile's budgets, the
    run's work directory (checkpoints and resumable state) and how to evaluate."""

    method: str
    params: Mapping[str, Any]
    """the method's own fixed settings (methods.Method.params)."""
    task: Any
    bank: Any
    stats: Any
    pop: Population
    seed: int
    prof: RunProfile
    work: Path
    ev: EvalConfig
    log: Log
    ppo_cfg: PPOConfig
    segment_len: int
    members: int = 1
    """reward models per user in ``bank`` (an ensemble: rows u*K .. u*K+K-1)."""
    overrides: dict | None = None
    """TraversalConfig fields (traversal methods only)."""
    follows: tuple | None = None
    """(FollowConfig, pool segments, the bank's pool labels, feedback, BankConfig): the reward models follow
    the policies (following.py); None: the paper's frozen bank."""
    source: dict | None = None
    """the results another method's run wrote, for a method that reads one (Method.needs)."""
    pool: Segments | None = None
    """the pool's segments, the ones the users' labels are about."""
    prefs: Preferences | None = None
    """every user's labelled pool pairs, the ones the bank was fitted on (for a method that learns from the
    labels itself: VPL)."""
    held_out: float = BankConfig.held_out
    """the share of each user's pairs the bank held out (BankConfig.held_out): a method that learns from the
    labels itself holds out the same pairs (reward_bank.held_out_mask, the run's seed), so every method
    trains on the same labels."""
    compute: Compute = field(default_factory=LocalCompute)
    """where the method's PPO runs go: a traversal's stages, the per-user runs (compute.py)."""


def evaluate_nodes(
    task, policies: list[ActorCritic], pop: Population, ev: EvalConfig, seed: int, compute: Compute | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """G_u of every user under every policy, each policy's rollouts shared by all users: (P, N) G and se; one
    call per policy through ``compute`` (Ray tasks at once, or in turn here: the same numbers)."""
    calls = [(task, pol, pop, ev, seed * 977 + w) for w, pol in enumerate(policies)]
    got = (compute or LocalCompute()).map(_evaluate_one, calls)
    if not got:
        return np.zeros((0, pop.n_users)), np.zeros((0, pop.n_users))
    return np.stack([g for g, _ in got]), np.stack([e for _, e in got])


def _evaluate_one(task, pol: ActorCritic, pop: Population, ev: EvalConfig, seed: int) -> tuple[np.ndarray, np.ndarray]:
    from ..metrics import evaluate_policy

    G, se, _ = evaluate_policy(task, pol, pop, ev.episodes, ev.horizon, seed=seed, deterministic=ev.deterministic)
    return np.asarray(G, dtype=np.float64), np.asarray(se, dtype=np.float64)


def per_user(
    pop: Population, G: np.ndarray, se: np.ndarray, assignment: np.ndarray, comp: np.ndarray | None = None
) -> list[dict]:
    out = []
    for u in range(pop.n_users):
        row: dict[str, Any] = {
            "target": [float(x) for x in pop.targets[u]],
            "G": float(G[u]),
            "G_se": float(se[u]),
            "checkpoint": int(assignment[u]),
        }
        if len(row["target"]) == 1:
            row["target"] = row["target"][0]
        if comp is not None:
            row["competence"] = float(comp[assignment[u], u])
        out.append(row)
    return out
