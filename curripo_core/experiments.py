"""`curripo run`: one setting end to end (pool -> users -> bank -> method -> ground-truth satisfaction).

The methods live in :mod:`curripo_core.methods` (one module each; its REGISTRY is the one list); this module
prepares their common setting (the pool, the population, its labels and bank, the profile's budgets), hands
it to the method and writes the results.

Every run writes ``<out>/<name>.json`` (the results) and keeps its checkpoints and resumable state in
``<out>/<name>/``; a killed run started again with the same arguments picks up where it stopped.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from .atomic import atomic_write_text
from .compute import Compute, LocalCompute
from .config import BankConfig, EvalConfig, PPOConfig, TeacherConfig, from_dict
from .following import FollowConfig
from .methods import METHODS, REGISTRY, Setting, get_method
from .methods.common import Log
from .metrics import policy_agreement, welfare
from .pipeline import fit_population_bank, population_for
from .pool import build_pool
from .reward_bank import load_bank
from .tasks import get_task
from .traversal import TraversalConfig
from .users import FEEDBACK, Population, make_preferences

__all__ = ["METHODS", "PROFILES", "RunProfile", "run_name", "run_setting"]


@dataclass(frozen=True)
class RunProfile:
    """Budgets of one experiment profile."""

    pool: str
    """pool profile (pool.POOL_PROFILES)."""
    stage_steps: int
    """CurriPO env steps per stage."""
    budget_steps: int
    """CurriPO budget B."""
    rm_steps: int
    """RM / RM+RND env steps per user."""
    probe_episodes: int = 6
    probe_steps: int = 1000
    eval_episodes: int = 10
    eval_horizon: int = 1000
    bank_pairs: int | None = None
    """pairs per user (None: BankConfig's default)."""
    bank_max_steps: int | None = None
    rm_batch: int = 25
    """RM / RM+RND users trained together in one batched PPO loop (speed only; results are identical)."""
    vpl_steps: int = 15_000
    """VPL's Adam steps (the paper's 15K)."""
    cpl_bc_steps: int = 15_000
    """CPL's behaviour-cloning updates (the paper's 15K)."""
    cpl_steps: int = 45_000
    """CPL's fine-tuning updates per user (the paper's 45K)."""
    ipl_steps: int = 60_000
    """IPL's gradient steps per user (the paper's 60K)."""


PROFILES: dict[str, RunProfile] = {
    # the paper's budgets (Implementation Details, Appendix Baselines)
    "paper": RunProfile(pool="paper", stage_steps=400_000, budget_steps=9_600_000, rm_steps=1_200_000),
    # HC-1D N=12 in about 20 minutes per method on 2 cores (~5K PPO steps/s): half of B at the paper's
    # stage budget, and RM / RM+RND at the same total (12 x 400K = 4.8M; the paper's 1.2M per user is `paper`)
    "quick": RunProfile(pool="paper", stage_steps=400_000, budget_steps=4_800_000, rm_steps=400_000),
    # quick, with the offline methods at a third of the paper's update counts (VPL 5K steps, CPL 5K + 15K
    # updates, IPL 20K steps): the tasks other than HC-1D in issue 20's table, declared before they ran
    "quick-third": RunProfile(
        pool="paper",
        stage_steps=400_000,
        budget_steps=4_800_000,
        rm_steps=400_000,
        vpl_steps=5_000,
        cpl_bc_steps=5_000,
        cpl_steps=15_000,
        ipl_steps=20_000,
    ),  # fmt: skip
    # seconds: wiring checks only (tests), nothing to read into the numbers
    "tiny": RunProfile(
        pool="tiny",
        stage_steps=2048,
        budget_steps=6144,
        rm_steps=2048,
        probe_episodes=2,
        probe_steps=100,
        eval_episodes=2,
        eval_horizon=100,
        bank_pairs=300,
        bank_max_steps=100,
        vpl_steps=20,
        cpl_bc_steps=20,
        cpl_steps=20,
        ipl_steps=20,
    ),
}


def run_name(task: str, users: int, feedback: str, method: str, seed: int, profile: str, tag: str = "") -> str:
    return f"{task}-n{users}-{feedback}-{method}{tag}-s{seed}-{profile}"


def run_setting(
    task: str,
    users: int,
    feedback: str,
    method: str,
    seed: int = 0,
    profile: str = "quick",
    out: str | os.PathLike = "runs",
    data_dir=None,
    overrides: dict | None = None,
    tag: str = "",
    log: Log | None = None,
    bank: dict | None = None,
    follow: dict | None = None,
    compute: Compute | None = None,
) -> dict:
    """One results JSON: see the module docstring; returns the same object it writes. ``bank``:
    BankConfig field overrides (e.g. {"stop": "plateau"}) on top of the profile's; ``follow``: FollowConfig
    fields (traversal methods only): the reward models follow the policies (following.py); ``compute``: where
    the PPO runs go (compute.py; default: this process), recorded in the results, not in the setting: a run
    resumes on either."""
    spec = get_method(method)
    if feedback not in FEEDBACK:
        raise ValueError(f"unknown feedback {feedback!r}; choose one of {', '.join(FEEDBACK)}")
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; choose one of {', '.join(PROFILES)}")
    overrides = dict(overrides or {})
    if overrides and not spec.traversal:
        raise ValueError(f"traversal overrides {sorted(overrides)} apply to traversal methods only, not {method}")
    bad = sorted(set(overrides) - set(TraversalConfig.__dataclass_fields__))
    if bad:
        raise ValueError(f"unknown traversal field(s) {bad}; valid: {sorted(TraversalConfig.__dataclass_fields__)}")
    TraversalConfig(**overrides)  # values checked before any work starts
    follow_cfg = None
    if follow is not None:
        if not spec.follows:
            followers = ", ".join(n for n, m in REGISTRY.items() if m.follows)
            raise ValueError(f"--follow applies to {followers}; not {method}")
        follow_cfg = from_dict(FollowConfig, follow)
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    t_all = time.perf_counter()
    prof = PROFILES[profile]
    t = get_task(task)
    out = Path(out)
    name = run_name(t.name, users, feedback, method, seed, profile, tag)
    work = out / name
    source = None
    if spec.needs is not None:
        src = out / f"{run_name(t.name, users, feedback, spec.needs, seed, profile)}.json"
        if not src.exists():
            raise ValueError(
                f"{method} reads the {spec.needs} run's results: run --method {spec.needs} first ({src} is missing)"
            )
        source = json.loads(src.read_text())
        source["_file"] = src.name
    bank_cfg = from_dict(BankConfig, bank or {})  # unknown fields: a ValueError naming the valid ones
    if bank_cfg.ensemble > 1 and not spec.ensemble:
        raise ValueError(
            f"{method} learns from the users' labels itself; --bank ensemble is for methods that read the bank"
        )
    if prof.bank_max_steps:
        bank_cfg = replace(bank_cfg, max_steps=prof.bank_max_steps)
    if prof.bank_pairs:
        bank_cfg = replace(bank_cfg, pairs_per_user=prof.bank_pairs)
    log(f"[{name}] pool ({prof.pool}) and bank ...")
    summary = fit_population_bank(t.name, users, feedback, seed, prof.pool, data_dir, cfg=bank_cfg, use_cache=True)
    rbank, stats, meta = load_bank(summary["path"])  # (``bank`` is the BankConfig overrides)
    pool = build_pool(t, prof.pool, data_dir)
    pop = Population.from_dict(meta["population"])
    assert pop == population_for(pool, users, seed)
    log(
        f"[{name}] bank: mean held-out accuracy {np.mean(summary['accuracy']):.3f}, "
        f"{summary['below_90']} of {len(summary['accuracy'])} models below 0.9"
    )
    ev = EvalConfig(episodes=prof.eval_episodes, horizon=prof.eval_horizon)
    ppo_cfg = PPOConfig()
    L = pool.segments.length
    # a method's own profile fields (Method.budget) are recorded only for that method, so adding one does not
    # stop an earlier run of another method from resuming its work directory
    own = {f for m in REGISTRY.values() for f in m.budget} - set(spec.budget)
    recorded = {k: v for k, v in asdict(prof).items() if k not in own}
    setting = {"bank": summary["path"], "pool": pool.info["key"], "overrides": overrides, "profile": recorded}
    if follow_cfg is not None:  # (absent otherwise, so every earlier run's work directory still resumes)
        setting["follow"] = asdict(follow_cfg)
    _claim_work_dir(work, setting)
    prefs = make_preferences(pop, pool.segments, bank_cfg.pairs_per_user, feedback, seed, TeacherConfig())
    follows = None
    if follow_cfg is not None:
        follows = (follow_cfg, pool.segments, prefs, feedback, bank_cfg)
    body = spec.run(
        Setting(
            method=method,
            params=spec.params,
            task=t,
            bank=rbank,
            stats=stats,
            pop=pop,
            seed=seed,
            prof=prof,
            work=work,
            ev=ev,
            log=log,
            ppo_cfg=ppo_cfg,
            segment_len=L,
            members=bank_cfg.ensemble,
            overrides=overrides,
            follows=follows,
            source=source,
            pool=pool.segments,
            prefs=prefs,
            held_out=bank_cfg.held_out,
            compute=compute or LocalCompute(),
        )
    )
    if spec.table == "analysis":  # (random-order: its own shape, no welfare of a served set)
        result = {
            "method": method + tag,
            "task": t.name,
            "users": users,
            "feedback": feedback,
            "seed": seed,
            "profile": profile,
            **body,
            "wall_time_s": round(time.perf_counter() - t_all, 1),
        }
        return _write_result(out, name, result, log)
    G = np.array([r["G"] for r in body["per_user"]])
    earlier = float(body.pop("earlier_s", 0.0))  # what earlier processes spent on the units this one read back
    result = {
        "method": method + tag,
        "task": t.name,
        "users": users,
        "feedback": feedback,
        "seed": seed,
        "profile": profile,
        **welfare(G),
        **body,
        "agreement": policy_agreement(np.array(body["comp"]), np.array(body["G_nodes"])),
        "labels_per_user": body.get("follow", {}).get("labels_per_user", bank_cfg.pairs_per_user),
        "bank": {"accuracy": summary["accuracy"], "below_90": summary["below_90"], "path": summary["path"]},
        "pool": {"path": str(pool.path), "segments": len(pool.segments), "velocity": pool.velocity_summary()},
        "compute": "ray" if compute is not None and compute.remote else "local",
        "wall_time_s": round(time.perf_counter() - t_all + earlier, 1),
    }
    if earlier:
        result["wall_time_earlier_s"] = round(earlier, 1)
    result["config"] = {
        **result["config"],
        "profile": asdict(prof),
        "eval": asdict(ev),
        "bank": asdict(bank_cfg),
        "overrides": overrides,
    }
    agr = result["agreement"]
    log(
        f"[{name}] W_util {result['W_util']:.3f}  W_nash {result['W_nash']:.3f}  W_egal {result['W_egal']:.3f}  "
        f"agreement mean {agr['mean']} worst {agr['worst']} (user {agr['worst_user']})"
    )
    return _write_result(out, name, result, log)


def _claim_work_dir(work: Path, setting: dict) -> None:
    """Record what a run's work directory belongs to; a later run may resume it only with the same
    setting (same bank file, pool, overrides, profile), so no run continues another one's checkpoints."""
    work.mkdir(parents=True, exist_ok=True)
    path = work / "setting.json"
    setting = json.loads(json.dumps(setting))  # as it reads back from the file (tuples become lists)
    if path.exists():
        have = json.loads(path.read_text())
        if have != setting:
            diff = sorted(k for k in set(have) | set(setting) if have.get(k) != setting.get(k))
            raise ValueError(
                f"{work} holds a run of another setting (differs in {', '.join(diff)}); use another --out or --tag"
            )
        return
    atomic_write_text(path, json.dumps(setting, indent=1))


def _write_result(out: Path, name: str, result: dict, log: Log) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.json"
    atomic_write_text(path, json.dumps(result, indent=1))
    log(f"[{name}] {result['wall_time_s']:.0f}s -> {path}")
    return result
