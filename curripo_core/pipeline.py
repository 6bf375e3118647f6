"""One setting end to end, up to the bank: pool -> scripted population -> teacher labels -> bank.

Used by ``curripo bank fit`` and the demo; the traversal runner builds on it.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from .atomic import atomic_write_text
from .config import BankConfig, TeacherConfig, to_dict
from .pool import Pool, build_pool
from .reward_bank import compute_stats, ensemble_preferences, fit_bank, save_bank
from .tasks import get_task
from .users import FEEDBACK, Population, make_preferences, sample_population


def population_for(pool: Pool, n_users: int, seed: int) -> Population:
    """The seeded scripted population of a task (2-D tasks: only where the pool has behaviour)."""
    feats = pool.segments.features if pool.task.n_features > 1 else None
    return sample_population(pool.task, n_users, seed, pool_features=feats)


def bank_cfg_key(cfg: BankConfig) -> str:
    """The 8 hex digits of a bank file's name that stand for its BankConfig. ``ensemble`` 1 (the default)
    is left out, so every bank fitted before the field existed keeps its name and its cache."""
    d = to_dict(cfg)
    if d.get("ensemble") == 1:
        del d["ensemble"]
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:8]


def fit_population_bank(
    task_name: str,
    n_users: int,
    feedback: str,
    seed: int,
    profile: str = "paper",
    data_dir: Path | str | None = None,
    pairs: int | None = None,
    progress: Callable[[float, str], None] | None = None,
    cfg: BankConfig | None = None,
    use_cache: bool = False,
) -> dict:
    """Fit the bank of ``n_users`` scripted users of ``task_name``; write it beside the pool.

    Returns a JSON-ready summary: ``users``, ``accuracy`` (per-user held-out accuracy against oracle
    labels), ``below_90`` (count under the target), ``seconds`` (labelling + fit), ``path``.
    With ``use_cache`` an existing bank of the same setting, pool and config is returned as it is.
    """
    if feedback not in FEEDBACK:
        raise ValueError(f"unknown feedback {feedback!r}; choose one of {', '.join(FEEDBACK)}")
    task = get_task(task_name)
    cfg = cfg or BankConfig()
    if pairs:
        cfg = replace(cfg, pairs_per_user=pairs)
    pool = build_pool(task, profile, data_dir, progress=progress)
    out_dir = pool.path.parent.parent / "banks"
    cfg_key = bank_cfg_key(cfg)
    path = out_dir / f"{task.name}-n{n_users}-{feedback}-s{seed}-{pool.info['key']}-{cfg_key}.safetensors"
    if use_cache and path.exists() and path.with_suffix(".json").exists():
        return json.loads(path.with_suffix(".json").read_text())
    t0 = time.perf_counter()
    pop = population_for(pool, n_users, seed)
    prefs = make_preferences(pop, pool.segments, cfg.pairs_per_user, feedback, seed, TeacherConfig())

    def fit_progress(step: int, max_steps: int, acc: float) -> None:
        if progress:
            progress(step / max_steps, f"step {step}, mean held-out accuracy {acc:.3f}")

    fit = fit_bank(pool.segments, ensemble_preferences(prefs, cfg.ensemble), cfg, seed, progress=fit_progress)
    stats = compute_stats(fit.bank, pool.segments)
    seconds = time.perf_counter() - t0
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = {
        "task": task.name,
        "feedback": feedback,
        "seed": seed,
        "pool": str(pool.path),
        "population": pop.to_dict(),
        "config": to_dict(cfg),
    }
    save_bank(path, fit.bank, stats, meta)
    acc = [float(a) for a in fit.accuracy]  # one per model: user u's K members at u*K .. u*K + K - 1
    summary = {
        "task": task.name,
        "users": n_users,
        "feedback": feedback,
        "seed": seed,
        "accuracy": acc,
        "below_90": int(sum(1 for a in acc if not a >= cfg.target_accuracy)),
        "below_users": [int(u) for u in fit.below_target],
        "steps": fit.steps,
        "seconds": round(seconds, 2),
        "fit_seconds": round(fit.seconds, 2),
        "targets": pop.targets.tolist(),
        "path": str(path),
    }
    atomic_write_text(path.with_suffix(".json"), json.dumps(summary, indent=1))
    return summary
