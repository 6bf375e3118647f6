"""`curripo run`: one setting end to end (pool -> users -> bank -> method -> ground-truth satisfaction).

Methods: ``curripo`` and its ablations ``chain``, ``no-reuse``, ``no-kl`` (and any c_lo through
``overrides``), the baselines ``rm`` and ``rm-rnd`` (per-user PPO from pi_0, each also "served from
its own pool" by Eq. serve over its policies). New methods register in ``METHODS``.

Every run writes ``<out>/<name>.json`` (the results) and keeps its checkpoints and resumable state in
``<out>/<name>/``; a killed run started again with the same arguments picks up where it stopped.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import atomic_write_text
from .config import BankConfig, EvalConfig, PPOConfig, TeacherConfig, from_dict
from .following import FollowConfig, FollowingRuler
from .metrics import evaluate_policy, policy_agreement, welfare
from .pipeline import fit_population_bank, population_for
from .policy import ActorCritic, load_checkpoint, make_pi0, save_checkpoint
from .pool import build_pool
from .reward_bank import load_bank, user_reward
from .tasks import get_task
from .traversal import (
    SERVICE_TRAVERSAL_DEFAULTS,
    TraversalConfig,
    build_traversal,
    ppo_stage,
    probe_competence,
    serve,
    stage_ppo_config,
    wake_is_tree,
)
from .users import FEEDBACK, Population, make_preferences

Log = Callable[[str], None]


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


PROFILES: dict[str, RunProfile] = {
    # the paper's budgets (Implementation Details, Appendix Baselines)
    "paper": RunProfile(pool="paper", stage_steps=400_000, budget_steps=9_600_000, rm_steps=1_200_000),
    # HC-1D N=12 in about 20 minutes per method on 2 cores (~5K PPO steps/s): half of B at the paper's
    # stage budget, and RM / RM+RND at the same total (12 x 400K = 4.8M; the paper's 1.2M per user is `paper`)
    "quick": RunProfile(pool="paper", stage_steps=400_000, budget_steps=4_800_000, rm_steps=400_000),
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
    ),
}

TRAVERSAL_METHODS: dict[str, dict[str, Any]] = {
    "curripo": {},
    "curripo-service": SERVICE_TRAVERSAL_DEFAULTS,  # what a user of the service gets, at the profile's budgets
    "chain": {"branch": False},
    "no-reuse": {"q": 0},
    "no-kl": {"beta": 0.0},
}
BASELINE_METHODS = {"rm": 0.0, "rm-rnd": 1.0}
METHODS = tuple(TRAVERSAL_METHODS) + tuple(BASELINE_METHODS) + ("random-order",)


def run_name(task: str, users: int, feedback: str, method: str, seed: int, profile: str, tag: str = "") -> str:
    return f"{task}-n{users}-{feedback}-{method}{tag}-s{seed}-{profile}"


def _evaluate_nodes(
    task, policies: list[ActorCritic], pop: Population, ev: EvalConfig, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """G_u of every user under every policy, each policy's rollouts shared by all users: (P, N) G and se."""
    G = np.zeros((len(policies), pop.n_users))
    se = np.zeros_like(G)
    for w, pol in enumerate(policies):
        G[w], se[w], _ = evaluate_policy(
            task, pol, pop, ev.episodes, ev.horizon, seed=seed * 977 + w, deterministic=ev.deterministic
        )
    return G, se


def _per_user(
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


def run_traversal_method(
    task,
    bank,
    stats,
    pop,
    method: str,
    seed: int,
    prof: RunProfile,
    work: Path,
    overrides: dict,
    ev: EvalConfig,
    log: Log,
    ppo_cfg: PPOConfig,
    segment_len: int,
    members: int = 1,
    follows: tuple | None = None,
) -> dict:
    """A traversal method's run; ``follows`` = (FollowConfig, pool segments, the bank's pool labels,
    feedback, BankConfig): its reward models follow the policies (following.FollowingRuler)."""
    fields: dict[str, Any] = {
        "stage_steps": prof.stage_steps,
        "budget_steps": prof.budget_steps,
        "probe_episodes": prof.probe_episodes,
        "probe_steps": prof.probe_steps,
    }
    fields.update(TRAVERSAL_METHODS[method])
    fields.update(overrides)
    tcfg = TraversalConfig(**fields)
    targets = pop.targets[:, 0]

    def callback(ev_: dict) -> None:
        if ev_["event"] == "stage_start":
            log(
                f"stage {ev_['stage']}: user {ev_['user']} (target {targets[ev_['user']]:.2f}) from checkpoint "
                f"{ev_['start']}{' (reuse)' if ev_['reuse'] else ''}"
                f"{' (fallback: no user admissible)' if ev_.get('fallback') else ''}; "
                f"{ev_['steps_used']:,}/{tcfg.budget_steps:,} steps, "
                f"min coverage {ev_['min_coverage']:.2f}"
            )
        elif ev_["event"] == "stage_done":
            log(f"  done: comp gain {ev_['comp_gain']:+.3f}, mean coverage {ev_['mean_coverage']:.3f}")
        elif ev_["event"] == "done":
            warn = "WARNING: the traversal ran no stage; every user is served pi_0. " if ev_["stage"] == 0 else ""
            log(f"{warn}stop ({ev_['stop_reason']}): {ev_['stop_detail']}")

    ruler = None
    if follows is not None:
        fcfg, pool_seg, prefs, feedback, bank_cfg = follows
        ruler = FollowingRuler(
            task, pool_seg, bank, stats, prefs, pop, feedback, fcfg, bank_cfg, seed, work,
            tcfg.probe_episodes, tcfg.probe_steps, members, tcfg.lcb_kappa,
        )  # fmt: skip
    t0 = time.perf_counter()
    trav = build_traversal(
        task,
        bank,
        stats,
        tcfg,
        ppo_cfg,
        seed,
        segment_len,
        out_dir=work,
        callback=callback,
        members=members,
        ruler=ruler,
    )
    res = trav.run()
    train_s = time.perf_counter() - t0
    assert wake_is_tree(res.wake)
    comp = res.state.comp_array
    # G of every user at every wake node (for the wake figure and diagnosis), then the served G
    G_nodes, se_nodes = _evaluate_nodes(task, res.policies, pop, ev, seed)
    idx = np.arange(pop.n_users)
    G, se = G_nodes[res.assignment, idx], se_nodes[res.assignment, idx]
    out = {
        "config": {"traversal": asdict(tcfg), "ppo": asdict(stage_ppo_config(ppo_cfg, tcfg))},
        "per_user": _per_user(pop, G, se, res.assignment, comp),
        "env_steps": int(res.state.steps_used),
        "train_time_s": round(train_s, 1),
        "stop_reason": res.state.stop_reason,
        "stop_detail": res.state.stop_detail,
        "stages": len(res.wake) - 1,
        "coverage": [float(x) for x in res.coverage],
        "wake": [
            {
                "checkpoint": n.index,
                "parent": n.parent,
                "user": n.user,
                "stage": n.stage,
                "steps": n.steps,
                "kl_ref": n.kl_ref,
                "wall_time_s": round(n.wall_time_s, 1),
                "target": None if n.user is None else float(targets[n.user]),
                "mean_velocity": n.info.get("mean_velocity"),
                "fallback": bool(n.info.get("fallback")),
                "race": n.info.get("race"),
                "G_user": None if n.user is None else float(G_nodes[n.index, n.user]),
                "G_user_at_parent": None if n.user is None else float(G_nodes[n.parent, n.user]),
            }
            for n in res.wake
        ],
        "comp": comp.tolist(),
        "G_nodes": G_nodes.tolist(),
        "mean_kl_ref": float(np.mean([n.kl_ref for n in res.wake[1:] if n.kl_ref is not None] or [0.0])),
    }
    if ruler is not None:
        out["follow"] = ruler.summary()
    return out


def run_baseline_method(
    task,
    bank,
    stats,
    pop,
    method: str,
    seed: int,
    prof: RunProfile,
    work: Path,
    ev: EvalConfig,
    log: Log,
    ppo_cfg: PPOConfig,
    segment_len: int,
    members: int = 1,
    follows: tuple | None = None,
) -> dict:
    """RM / RM+RND (Appendix, Baselines): one PPO run per user from pi_0 on its z-scored model, trained
    ``prof.rm_batch`` users at a time in one batched loop (BatchedPPO: run k is bit for bit the separate
    PPO run of its seed, so batching changes the speed, never the result). A batch checkpoints every
    few rollouts and each user's policy is saved when its batch ends, so a killed run resumes mid-batch.
    With ``follows`` (as :func:`run_traversal_method`'s): :func:`_train_following`."""
    from .batched_ppo import batch_members, train_batched

    cfg = replace(ppo_cfg, rnd_coef=BASELINE_METHODS[method], kl_beta=0.0)
    pi0 = make_pi0(bank.obs_dim, bank.act_dim, ppo_cfg, seed)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ruler = None
    if follows is not None:
        ruler = _train_following(task, bank, stats, pop, seed, prof, work, log, cfg, pi0, segment_len, members, follows)
        bank, stats = ruler.bank, ruler.stats  # served and probed by the models as they ended
    paths = [work / f"user_{u:03d}.safetensors" for u in range(pop.n_users)]
    for lo in range(0, pop.n_users, prof.rm_batch):
        batch = [u for u in range(lo, min(pop.n_users, lo + prof.rm_batch)) if not paths[u].exists()]
        if not batch:
            continue
        t1 = time.perf_counter()
        state_dir = work / f"batch_{lo:03d}"
        batch = batch_members(state_dir / "users.json", batch)
        results = train_batched(
            task,
            [user_reward(bank, stats, u, members) for u in batch],
            prof.rm_steps,
            cfg,
            seeds=[seed * 1000 + 500 + u for u in batch],
            inits=[pi0] * len(batch),
            checkpoint_dir=state_dir,
        )
        for u, res in zip(batch, results, strict=True):
            if paths[u].exists():  # saved before a kill
                continue
            meta = {
                "user": u,
                "steps": res.steps,
                "mean_velocity": float(np.mean([x["mean_velocity"] for x in res.logs[-5:]])),
            }
            save_checkpoint(paths[u], res.policy, meta)
            log(f"user {u} (target {pop.targets[u, 0]:.2f}): rollout velocity {meta['mean_velocity']:.2f}")
        shutil.rmtree(state_dir, ignore_errors=True)
        log(f"users {batch[0]}-{batch[-1]}: {len(batch)} x {prof.rm_steps:,} steps in {time.perf_counter() - t1:.0f}s")
    policies: list[ActorCritic] = []
    velocities = []
    real_steps = 0
    for path in paths:
        pol, meta = load_checkpoint(path)
        policies.append(pol)
        velocities.append(meta.get("mean_velocity"))
        real_steps += int(meta.get("steps", prof.rm_steps))
    train_s = time.perf_counter() - t0
    own = np.arange(pop.n_users)
    # the "served from own pool" variant (Tables 3/4): Eq. serve over the method's own policies
    tcfg = TraversalConfig(probe_episodes=prof.probe_episodes, probe_steps=prof.probe_steps)
    probe = probe_competence(task, bank, stats, tcfg, seed, segment_len, members)
    comp = np.stack([probe(p, i)[0] for i, p in enumerate(policies)])
    pooled = serve(comp)
    G_table, se_table = _evaluate_nodes(task, policies, pop, ev, seed)
    G, G_pool = G_table[own, own], G_table[pooled, own]
    return {
        "config": {"ppo": asdict(cfg), "rm_steps": prof.rm_steps},
        "per_user": _per_user(pop, G, se_table[own, own], own, comp),
        "env_steps": real_steps if ruler is not None else int(prof.rm_steps * pop.n_users),  # rounds: as they ran
        "train_time_s": round(train_s, 1),
        "served_from_pool": {
            **welfare(G_pool),
            "per_user": _per_user(pop, G_pool, se_table[pooled, own], pooled, comp),
        },
        "comp": comp.tolist(),
        "G_nodes": G_table.tolist(),
        "rollout_velocity": velocities,
        **({"follow": ruler.summary()} if ruler is not None else {}),
    }


def _train_following(
    task, bank, stats, pop, seed: int, prof: RunProfile, work: Path, log: Log, cfg: PPOConfig, pi0,
    segment_len: int, members: int, follows: tuple,
):  # fmt: skip
    """RM with the following bank, the fair peer of a following traversal: every user's PPO from pi_0 in
    ``FollowConfig.rm_rounds`` rounds of rm_steps / rounds env steps (all users batched), each round from the
    last one's policies on the current models; after each round every user labels pairs of its *own*
    policy's probe segments against the pool, as many labels in all as a traversal of the profile's
    budget_steps // stage_steps stages asks for, and the bank is refitted (following.FollowingRuler.ask).
    Each round's policies, probes, bank and labels are saved, so a killed run resumes at its last round.
    Writes user_UUU.safetensors (the last round's policies) and returns the ruler."""
    from .batched_ppo import train_batched
    from .traversal import probe_rollout

    fcfg, pool_seg, prefs, feedback, bank_cfg = follows
    rounds = fcfg.rm_rounds
    stages = max(1, prof.budget_steps // prof.stage_steps)
    per_round = max(1, fcfg.pairs_per_stage * stages // rounds)
    rcfg = replace(fcfg, pairs_per_stage=per_round)
    tcfg = TraversalConfig(probe_episodes=prof.probe_episodes, probe_steps=prof.probe_steps)
    ruler = FollowingRuler(
        task, pool_seg, bank, stats, prefs, pop, feedback, rcfg, bank_cfg, seed, work,
        tcfg.probe_episodes, tcfg.probe_steps, members, 0.0,
    )  # fmt: skip
    n = pop.n_users
    steps = max(1, prof.rm_steps // rounds)

    def round_paths(r: int) -> list[Path]:
        return [work / f"round_{r:02d}" / f"user_{u:03d}.safetensors" for u in range(n)]

    done = [r for r in range(rounds) if all(p.exists() for p in round_paths(r)) and ruler.bank_path(r).exists()]
    last = max(done) if done else None  # rounds finish in order, so the last complete one is where to go on
    if last is not None:
        ruler.take_up(list(range((last + 1) * n)), last)
    policies = [load_checkpoint(p)[0] for p in round_paths(last)] if last is not None else [pi0] * n
    for r in range(0 if last is None else last + 1, rounds):
        t1 = time.perf_counter()
        results = train_batched(
            task,
            [user_reward(ruler.bank, ruler.stats, u, members) for u in range(n)],
            steps,
            cfg,
            seeds=[seed * 1000 + 500 + u + 7919 * r for u in range(n)],
            inits=policies,
            checkpoint_dir=work / f"round_{r:02d}" / "batch",
        )
        policies = [res.policy for res in results]
        for u, pol in enumerate(policies):
            seg, alive = probe_rollout(
                task, pol, tcfg.probe_episodes, tcfg.probe_steps, seed * 7919 + 100_000 + r * n + u, segment_len
            )
            ruler.store(r * n + u, seg, alive)
        ruler.ask(r, [r * n + u for u in range(n)])
        for u, (pol, res) in enumerate(zip(policies, results, strict=True)):
            vel = float(np.mean([x["mean_velocity"] for x in res.logs[-5:]]))
            before = load_checkpoint(round_paths(r - 1)[u])[1]["steps"] if r else 0
            meta = {"user": u, "round": r, "mean_velocity": vel, "steps": before + res.steps}
            save_checkpoint(round_paths(r)[u], pol, meta)
        shutil.rmtree(work / f"round_{r:02d}" / "batch", ignore_errors=True)
        h = ruler.history[-1]
        log(
            f"round {r + 1}/{rounds}: {n} x {steps:,} steps, {h['new_labels']} labels a user "
            f"(prior agreement {h['prior_agreement']}), refit held-out {h['held_out_accuracy']}, "
            f"{time.perf_counter() - t1:.0f}s"
        )
    for u, path in enumerate(round_paths(rounds - 1)):
        pol, meta = load_checkpoint(path)
        save_checkpoint(work / f"user_{u:03d}.safetensors", pol, meta)  # meta["steps"]: its env steps, all rounds
    return ruler


def curriculum_of(wake: list[dict], checkpoint: int) -> list[int]:
    """The users of the stages on the wake path from pi_0 to ``checkpoint``, in order."""
    users = []
    w = checkpoint
    while wake[w]["parent"] is not None:
        users.append(wake[w]["user"])
        w = wake[w]["parent"]
    return users[::-1]


def run_random_order(
    task,
    bank,
    stats,
    pop,
    seed: int,
    prof: RunProfile,
    work: Path,
    curripo: dict,
    ev: EvalConfig,
    log: Log,
    ppo_cfg: PPOConfig,
    n_targets: int = 3,
    members: int = 1,
) -> dict:
    """Random Order (Appendix, Analysis on Ordering): for the hardest users CurriPO served through a
    curriculum of at least two stages, permute the curriculum's intermediate reward models (the final
    stage's stays last), run the same number of KL-anchored stages of the same budget, each from the
    preceding checkpoint, and measure the target user's G at the end against CurriPO's."""
    tcfg = TraversalConfig(**curripo["config"]["traversal"])
    stage = ppo_stage(task, bank, stats, ppo_cfg, tcfg, seed + 7777, members=members)
    wake = curripo["wake"]
    cands = []
    for u, row in enumerate(curripo["per_user"]):
        cur = curriculum_of(wake, row["checkpoint"])
        if len(cur) >= 3:  # at least two intermediate stages, so a permutation can differ
            cands.append((float(pop.targets[u, 0]), u, cur))
    chosen = sorted(cands, reverse=True)[:n_targets]
    if not chosen:
        raise ValueError("CurriPO served no user through a curriculum of 3 or more stages; nothing to permute")
    rng = np.random.default_rng(seed + 4242)
    work.mkdir(parents=True, exist_ok=True)
    rows, steps_all = [], 0
    for target, u, cur in chosen:
        inter = list(cur[:-1])
        perm = list(inter)
        for _ in range(100):  # a permutation that differs from CurriPO's order
            rng.shuffle(perm)
            if perm != inter:
                break
        order = perm + [cur[-1]]
        path = work / f"user_{u:03d}.safetensors"
        if path.exists():
            pol, _ = load_checkpoint(path)
        else:
            pol = make_pi0(bank.obs_dim, bank.act_dim, ppo_cfg, seed)
            for k, v in enumerate(order, start=1):
                pol, steps, _ = stage(pol, v, 1000 * (u + 1) + k, tcfg.stage_steps)
                steps_all += steps
                log(
                    f"random order for user {u} ({target:.2f}): stage {k}/{len(order)} on user {v} "
                    f"({pop.targets[v, 0]:.2f})"
                )
            save_checkpoint(path, pol, {"user": u, "order": order})
        G, se, _ = evaluate_policy(task, pol, pop, ev.episodes, ev.horizon, seed=seed * 977 + 5000 + u)
        rows.append(
            {
                "user": u,
                "target": target,
                "curriculum": cur,
                "order": order,
                "G_random_order": float(G[u]),
                "G_se": float(se[u]),
                "G_curripo": float(curripo["per_user"][u]["G"]),
            }
        )
    return {
        "config": {"traversal": asdict(tcfg), "curripo_run": curripo.get("_file")},
        "targets": rows,
        "env_steps": int(steps_all),
    }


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
) -> dict:
    """One results JSON: see the module docstring; returns the same object it writes. ``bank``:
    BankConfig field overrides (e.g. {"stop": "plateau"}) on top of the profile's; ``follow``: FollowConfig
    fields (traversal methods only): the reward models follow the policies (following.py)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if feedback not in FEEDBACK:
        raise ValueError(f"unknown feedback {feedback!r}; choose one of {', '.join(FEEDBACK)}")
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; choose one of {', '.join(PROFILES)}")
    overrides = dict(overrides or {})
    if overrides and method not in TRAVERSAL_METHODS:
        raise ValueError(f"traversal overrides {sorted(overrides)} apply to traversal methods only, not {method}")
    bad = sorted(set(overrides) - set(TraversalConfig.__dataclass_fields__))
    if bad:
        raise ValueError(f"unknown traversal field(s) {bad}; valid: {sorted(TraversalConfig.__dataclass_fields__)}")
    TraversalConfig(**overrides)  # values checked before any work starts
    follow_cfg = None
    if follow is not None:
        if method == "random-order":
            raise ValueError("--follow applies to the traversal methods and RM / RM+RND, not random-order")
        follow_cfg = from_dict(FollowConfig, follow)
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    t_all = time.perf_counter()
    prof = PROFILES[profile]
    t = get_task(task)
    out = Path(out)
    name = run_name(t.name, users, feedback, method, seed, profile, tag)
    work = out / name
    if method == "random-order":
        src = out / f"{run_name(t.name, users, feedback, 'curripo', seed, profile)}.json"
        if not src.exists():
            raise ValueError(
                f"random-order permutes CurriPO's curriculum: run --method curripo first ({src} is missing)"
            )
        curripo = json.loads(src.read_text())
        curripo["_file"] = src.name
    bank_cfg = from_dict(BankConfig, bank or {})  # unknown fields: a ValueError naming the valid ones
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
    setting = {"bank": summary["path"], "pool": pool.info["key"], "overrides": overrides, "profile": asdict(prof)}
    if follow_cfg is not None:  # (absent otherwise, so every earlier run's work directory still resumes)
        setting["follow"] = asdict(follow_cfg)
    _claim_work_dir(work, setting)
    if method == "random-order":
        body = run_random_order(
            t, rbank, stats, pop, seed, prof, work, curripo, ev, log, ppo_cfg, members=bank_cfg.ensemble
        )
        result = {
            "method": "random-order" + tag,
            "task": t.name,
            "users": users,
            "feedback": feedback,
            "seed": seed,
            "profile": profile,
            **body,
            "wall_time_s": round(time.perf_counter() - t_all, 1),
        }
        return _write_result(out, name, result, log)
    follows = None
    if follow_cfg is not None:
        prefs = make_preferences(pop, pool.segments, bank_cfg.pairs_per_user, feedback, seed, TeacherConfig())
        follows = (follow_cfg, pool.segments, prefs, feedback, bank_cfg)
    if method in TRAVERSAL_METHODS:
        body = run_traversal_method(
            t, rbank, stats, pop, method, seed, prof, work, overrides, ev, log, ppo_cfg, L, bank_cfg.ensemble, follows
        )
    else:
        body = run_baseline_method(
            t, rbank, stats, pop, method, seed, prof, work, ev, log, ppo_cfg, L, bank_cfg.ensemble, follows
        )
    G = np.array([r["G"] for r in body["per_user"]])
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
        "wall_time_s": round(time.perf_counter() - t_all, 1),
    }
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
