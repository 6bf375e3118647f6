"""What every method of `curripo run` takes (:class:`Setting`) and the measurements they share."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..atomic import atomic_write_text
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
    task, policies: list[ActorCritic], pop: Population, ev: EvalConfig, seed: int, compute: Compute | None = None,
    indices: Sequence[int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """G_u of every user under every policy, each policy's rollouts shared by all users: (P, N) G and se; one
    call per policy through ``compute`` (Ray tasks at once, or in turn here: the same numbers). Policy w's
    rollouts are seeded by its index ``indices[w]`` (default w), so a policy measured alone, by its index, gets
    the numbers it gets among all of them."""
    where = range(len(policies)) if indices is None else indices
    calls = [(task, pol, pop, ev, seed * 977 + w) for w, pol in zip(where, policies, strict=True)]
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


MEASURED = "measured"
"""The folder of a run's work directory that holds its measured policies, a file per policy
(``row_IIII.json``): a unit of work a later process (a later session, through scripts/carry.py) reads back
instead of fitting and measuring that policy again."""


CPL_BC_FILE = "cpl_bc.safetensors"
"""CPL's behaviour-cloned actor, which every user's fine-tuning starts from, in the run's work directory."""

CARRIED: tuple[str, ...] = ("setting.json", f"{MEASURED}/row_*.json", CPL_BC_FILE)
"""The files of a run's work directory that scripts/carry.py carries into a later session (through the
repository, as a session's runs/ does not survive it): each small, each a finished unit (a measured policy, the
cloned actor), with the setting they belong to, so a run longer than a session still finishes."""


def row_path(work: Path, index: int) -> Path:
    return work / MEASURED / f"row_{index:04d}.json"


def measured_row(work: Path, index: int, config: dict | None = None) -> dict | None:
    """Policy ``index``'s measured row, if a process measured it (else None). With ``config`` (the method's own
    settings, as :func:`measure_rows` recorded them in the row's ``config``): a row of other settings is refused,
    as is a file that is not a row of this index (a damaged or hand-edited carried file)."""
    path = row_path(work, index)
    if not path.exists():
        return None
    try:
        row = json.loads(path.read_text())
        ok = row["index"] == index and all(isinstance(row[k], list) for k in ("comp", "G", "se"))
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path} is not a measured row ({e}); remove it to measure that policy again") from e
    if not ok:
        raise ValueError(f"{path} is not the measured row of policy {index}; remove it to measure that policy again")
    if config is not None and row.get("config") != json.loads(json.dumps(config)):
        raise ValueError(
            f"{path} was measured with {row.get('config')}, this run asks for {config}: use another --out or --tag"
        )
    return row


def measure_rows(s: Setting, policies: Mapping[int, Any], extra: Mapping[int, dict] | None = None) -> None:
    """Measure each policy ``policies[i]`` (anything with the PPO policies' ``act(obs, rng, deterministic)``)
    and write its row: its competence for every user under the bank ``s.bank`` (the probe of index i), every
    user's G under it (rollouts seeded by i) and ``extra[i]`` (what else the method keeps of that unit: its
    fit's accuracy, its seconds). The numbers equal those of measuring all the policies together."""
    from ..traversal import TraversalConfig, probe_competence

    if not policies:
        return
    t0 = time.perf_counter()
    tcfg = TraversalConfig(probe_episodes=s.prof.probe_episodes, probe_steps=s.prof.probe_steps)
    probe = probe_competence(s.task, s.bank, s.stats, tcfg, s.seed, s.segment_len, s.members)
    keys = sorted(policies)
    comp = [probe(policies[i], i)[0] for i in keys]
    G, se = evaluate_nodes(s.task, [policies[i] for i in keys], s.pop, s.ev, s.seed, s.compute, keys)
    each = (time.perf_counter() - t0) / len(keys)
    for k, i in enumerate(keys):
        row = {"index": i, "comp": comp[k].tolist(), "G": G[k].tolist(), "se": se[k].tolist(), "measure_s": each}
        atomic_write_text(row_path(s.work, i), json.dumps({**row, **((extra or {}).get(i) or {})}))


def fit_and_measure_by_user(
    s: Setting, config: dict, fit_user: Callable[[int], tuple[Any, float, float]]
) -> tuple[list[dict], float]:
    """A method that fits each user alone (CPL, IPL): for every user without a measured row of this ``config``,
    ``fit_user(u)`` -> (its policy, its held-out accuracy, the seconds its fit took in all processes), then
    that policy is measured and its row written at once (with the config, the accuracy and ``fit_s``), so a run
    resumes by user. -> (every user's row, the seconds earlier processes spent on what this one read back: the
    fits and measurements of the rows read back, and of a fit read from its file the part of its seconds not
    spent here; counted unit by unit, not as the difference of two totals, which this process's own extra work,
    such as IPL's pool replay, could make 0)."""
    earlier = 0.0
    for u in range(s.pop.n_users):
        row = measured_row(s.work, u, config)
        if row is not None:
            earlier += float(row.get("fit_s", 0.0)) + float(row.get("measure_s", 0.0))
            continue
        t0 = time.perf_counter()
        policy, accuracy, fit_s = fit_user(u)
        earlier += max(0.0, fit_s - (time.perf_counter() - t0))  # a fit read back: its seconds were spent before
        measure_rows(s, {u: policy}, {u: {"config": config, "accuracy": float(accuracy), "fit_s": float(fit_s)}})
    rows = [measured_row(s.work, u, config) or {} for u in range(s.pop.n_users)]
    return rows, earlier


def measure_policies(s: Setting, policies: Sequence[Any], train_s: float) -> dict:
    """User u's satisfaction under its own policy, policy u, and the "served from own pool" variant (Tables
    3/4): Eq. serve over the method's own policies under the bank ``s.bank``, the same ruler for every method.
    Each policy is measured once (:func:`measure_rows`); a row already written is read back, so ``policies``
    need hold only the rows missing (none: ``[]``, once :func:`fit_and_measure_by_user` measured every user)."""
    from ..metrics import welfare
    from ..traversal import serve

    pop = s.pop
    n = pop.n_users
    missing = [i for i in range(n) if not row_path(s.work, i).exists()]
    measure_rows(s, {i: policies[i] for i in missing})
    rows = [measured_row(s.work, i) for i in range(n)]
    comp = np.array([r["comp"] for r in rows])  # type: ignore[index]
    G_table = np.array([r["G"] for r in rows])  # type: ignore[index]
    se_table = np.array([r["se"] for r in rows])  # type: ignore[index]
    own = np.arange(n)
    pooled = serve(comp)
    G, G_pool = G_table[own, own], G_table[pooled, own]
    return {
        "per_user": per_user(pop, G, se_table[own, own], own, comp),
        "train_time_s": round(train_s, 1),
        "served_from_pool": {
            **welfare(G_pool),
            "per_user": per_user(pop, G_pool, se_table[pooled, own], pooled, comp),
        },
        "comp": comp.tolist(),
        "G_nodes": G_table.tolist(),
    }
