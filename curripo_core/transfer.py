"""The transfer experiment: where a warm-started stage helps, where it traps, and what frees it.

A grid of single CurriPO stages (Eq. stage, ``stage_steps`` PPO steps on one user's z-scored learned
reward) over

* **start points**: pi_0; a *slow* checkpoint (pi_0's stage for a ``slow_target`` = 0 m/s user: the
  converged standing policy that trapped later stages); *running* checkpoints near 1, 2 and 3 m/s (of
  the stages from pi_0, i.e. RM policies, the one whose measured velocity is nearest each speed);
* **target users** at ``targets`` m/s (HalfCheetah 1..5), whose reward models are fitted on oracle
  labels over the shipped pool (the same bank recipe as every run);
* **stage variants** (``VARIANTS``): ``paper`` (beta = 0.01 KL to the stage's frozen start),
  ``beta0`` (no KL anchor), ``plastic`` (beta = 0.01, but the start's critic is re-initialised and its
  observation normaliser forgets its history, so both adapt to the new user at the stage's own rate;
  the actor, and so the start's behaviour, is unchanged).

Every cell's result is G of the stage's policy for its target user (ground truth, the run's
``EvalConfig``), next to G of the same variant's stage from pi_0 ("from scratch"). The cells of a
round train together, one PPO loop per variant (bit for bit the separate stages),
checkpointed every few rollouts; each cell is written when its batch ends
(``cells/<start>-u<user>-<variant>.json`` and its policy), and a batch records its cells when it
begins, so a run killed anywhere resumes where it stopped. ``transfer_figure`` draws one heatmap
per variant.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import atomic_write_text
from .config import BankConfig, EvalConfig, PPOConfig, TeacherConfig, from_dict
from .metrics import evaluate_policy
from .policy import ActorCritic, load_checkpoint, save_checkpoint
from .pool import build_pool
from .reward_bank import compute_stats, fit_bank, load_bank, save_bank, user_reward
from .tasks import get_task
from .users import Population, make_preferences

VARIANTS = ("paper", "beta0", "plastic")
"""stage variants: see the module docstring."""
PI0 = "pi0"
SLOW = "slow"


@dataclass(frozen=True)
class TransferConfig:
    task: str = "hc-1d"
    seed: int = 0
    stage_steps: int = 400_000
    """PPO env steps of every cell's stage (the paper's stage budget)."""
    targets: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0)
    """the target users' speeds (m/s)."""
    slow_target: float = 0.0
    """the user whose stage from pi_0 makes the slow start point."""
    running: tuple[float, ...] = (1.0, 2.0, 3.0)
    """speeds of the running start points: each is the round-1 policy (a stage from pi_0, paper or beta0)
    whose measured velocity is nearest (``starts`` in the result says which and how fast it runs)."""
    variants: tuple[str, ...] = VARIANTS
    beta: float = 0.01
    """KL weight of the anchored variants (TraversalConfig.beta's default)."""
    pool_profile: str = "paper"
    eval_episodes: int = 10
    eval_horizon: int = 1000
    bank_pairs: int | None = None
    """pairs per user (None: BankConfig's default)."""
    bank_max_steps: int | None = None
    """bank fit steps (None: BankConfig's default)."""

    def __post_init__(self) -> None:
        bad = sorted(set(self.variants) - set(VARIANTS))
        if bad:
            raise ValueError(f"unknown variant(s) {bad}; choose from {', '.join(VARIANTS)}")
        if len(set(self.running)) != len(self.running) or any(not 0.0 <= c <= 20.0 for c in self.running):
            raise ValueError(f"running start speeds {self.running} must be distinct, in [0, 20] m/s")
        if not 2048 <= self.stage_steps <= 100_000_000:
            raise ValueError("stage_steps must be in [2048, 1e8] (at least one rollout)")
        if not self.targets or any(not 0.0 <= c <= 20.0 for c in (*self.targets, self.slow_target)):
            raise ValueError(f"targets {self.targets} must be a non-empty list of speeds in [0, 20] m/s")
        if not 1 <= self.eval_episodes <= 1000 or not 25 <= self.eval_horizon <= 1000:
            raise ValueError("eval_episodes must be in [1, 1000] and eval_horizon in [25, 1000]")
        if not 0.0 <= self.beta <= 100.0:
            raise ValueError("beta must be in [0, 100]")

    @property
    def speeds(self) -> tuple[float, ...]:
        """Every user's target: the slow user first, then the targets (user index = position)."""
        return (self.slow_target, *self.targets)

    def start_names(self) -> list[str]:
        return [PI0, SLOW] + [f"run{c:g}" for c in self.running]


def population(task_name: str, speeds: tuple[float, ...]) -> Population:
    """Users at the given target speeds with the task's tolerance and bandwidth (1-D tasks)."""
    task = get_task(task_name)
    if task.n_features != 1:
        raise ValueError(f"the transfer experiment is defined on 1-D tasks, not {task_name}")
    n = len(speeds)
    return Population(
        np.asarray(speeds, np.float64)[:, None],
        np.tile(np.asarray(task.eta, np.float64), (n, 1)),
        np.full(n, float(task.bandwidth)),
        task.name,
    )


def plastic_start(start: ActorCritic, ppo_cfg: PPOConfig, seed: int) -> ActorCritic:
    """``start`` with a freshly initialised critic and an observation normaliser whose running count is
    cut to one rollout, so its statistics follow the new stage's data; actor and normaliser mean/var,
    hence the start's actions, are unchanged."""
    p = start.copy()
    fresh = ActorCritic(p.obs_dim, p.act_dim, p.hidden, seed=seed, norm_obs=p.norm_obs, obs_clip=p.obs_clip)
    for name, view in p.p.items():
        if name.startswith("critic."):
            view[:] = fresh.p[name]
    p.obs_rms.count = min(p.obs_rms.count, float(ppo_cfg.n_envs * ppo_cfg.n_steps))
    return p


def _atomic_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1))


def run_transfer(
    cfg: TransferConfig,
    out: Path | str,
    data_dir: Path | str | None = None,
    log: Callable[[str], None] | None = None,
) -> dict:
    """Run (or resume) the grid into ``out`` and return (and write ``out/transfer.json``) the result."""
    from .policy import make_pi0
    from .ppo import batch_members, train
    from .traversal import TraversalConfig, stage_ppo_config

    log = log or (lambda m: print(m, flush=True))
    out = Path(out)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    setting = asdict(cfg)
    marker = out / "setting.json"
    if marker.exists() and json.loads(marker.read_text()) != json.loads(json.dumps(setting)):
        raise ValueError(f"{out} holds a transfer run of another setting ({marker}); use another --out")
    _atomic_json(marker, setting)
    task = get_task(cfg.task)
    pool = build_pool(task, cfg.pool_profile, data_dir)
    pop = population(cfg.task, cfg.speeds)
    bank_path = out / "bank.safetensors"
    if not bank_path.exists():
        bcfg = BankConfig()
        if cfg.bank_pairs:
            bcfg = replace(bcfg, pairs_per_user=cfg.bank_pairs)
        if cfg.bank_max_steps:
            bcfg = replace(bcfg, max_steps=cfg.bank_max_steps, eval_every=min(bcfg.eval_every, cfg.bank_max_steps))
        prefs = make_preferences(pop, pool.segments, bcfg.pairs_per_user, "oracle", cfg.seed, TeacherConfig())
        fit = fit_bank(pool.segments, prefs, bcfg, cfg.seed)
        save_bank(bank_path, fit.bank, compute_stats(fit.bank, pool.segments), {"population": pop.to_dict()})
        log(f"bank: held-out accuracy {[round(float(a), 3) for a in fit.accuracy]}")
    bank, stats, _ = load_bank(bank_path)
    if stats is None:
        raise ValueError(f"{bank_path} has no pool statistics; delete it to refit")
    ppo_cfg = PPOConfig()
    ev = EvalConfig(episodes=cfg.eval_episodes, horizon=cfg.eval_horizon)
    pi0 = make_pi0(bank.obs_dim, bank.act_dim, ppo_cfg, cfg.seed)  # the runs' pi_0 of this seed
    starts: dict[str, ActorCritic] = {PI0: pi0}
    cells: dict[str, dict] = {}
    t_all = time.perf_counter()

    def load_cell(key: str) -> dict | None:
        path = out / "cells" / f"{key}.json"
        if not (path.exists() and path.with_suffix(".safetensors").exists()):
            return None
        res = json.loads(path.read_text())
        res["_policy"], _ = load_checkpoint(path.with_suffix(".safetensors"))
        return res

    def run_cells(specs: list[tuple[str, int, str, int]], tag: str) -> None:
        """Train the pending cells, one PPO loop per variant (one PPO config each; run k is bit
        for bit the separate PPO run of its seed), then measure and write each; done cells are loaded."""
        for start_name, user, variant, _ in specs:
            got = load_cell(f"{start_name}-u{user}-{variant}")
            if got is not None:
                cells[f"{start_name}-u{user}-{variant}"] = got
        for variant in dict.fromkeys(v for _, _, v, _ in specs):
            todo = [sp for sp in specs if sp[2] == variant and f"{sp[0]}-u{sp[1]}-{sp[2]}" not in cells]
            if not todo:
                continue
            state_dir = out / f"batch-{tag}-{variant}"
            keys = batch_members(state_dir / "cells.json", [f"{s_}-u{u_}-{v_}" for s_, u_, v_, _ in todo])
            by_key = {f"{sp[0]}-u{sp[1]}-{sp[2]}": sp for sp in specs}
            todo = [by_key[k] for k in keys]
            beta = 0.0 if variant == "beta0" else cfg.beta
            inits = [
                plastic_start(starts[s_], ppo_cfg, seed=cfg.seed * 1000 + i_) if variant == "plastic" else starts[s_]
                for s_, _, _, i_ in todo
            ]
            refs: list[ActorCritic | None] = [None if variant == "beta0" else starts[s_] for s_, _, _, _ in todo]
            t0 = time.perf_counter()
            results = train(
                task,
                [user_reward(bank, stats, u_) for _, u_, _, _ in todo],
                cfg.stage_steps,
                stage_ppo_config(ppo_cfg, TraversalConfig(beta=beta)),  # the traversal's own stage
                seeds=[cfg.seed * 100_000 + i_ for _, _, _, i_ in todo],
                inits=inits,
                refs=refs,
                checkpoint_dir=state_dir,
            )
            seconds = round((time.perf_counter() - t0) / len(todo), 1)
            for (start_name, user, _, index), r in zip(todo, results, strict=True):
                key = f"{start_name}-u{user}-{variant}"
                if key in cells:  # written before a kill
                    continue
                G, se, info = evaluate_policy(
                    task,
                    r.policy,
                    pop,
                    ev.episodes,
                    ev.horizon,
                    seed=cfg.seed * 977 + index,
                    deterministic=ev.deterministic,
                )
                kls = [x["kl_ref"] for x in r.logs if "kl_ref" in x]
                res = {
                    "start": start_name,
                    "user": user,
                    "target": cfg.speeds[user],
                    "variant": variant,
                    "G": float(G[user]),
                    "G_se": float(se[user]),
                    "G_all": [float(g) for g in G],
                    "velocity": float(info["mean_velocity"]),
                    "std": float(np.exp(r.policy.log_std).mean()),
                    "kl_ref": float(np.mean(kls)) if kls else None,
                    "steps": int(r.steps),
                    "seconds": seconds,
                }
                pol_path = out / "cells" / f"{key}.safetensors"
                save_checkpoint(pol_path, r.policy, {"cell": key})
                _atomic_json(pol_path.with_suffix(".json"), res)
                log(
                    f"{key}: target {res['target']:g} m/s, G {res['G']:.3f}, velocity {res['velocity']:.2f}, "
                    f"std {res['std']:.2f}"
                )
                res["_policy"] = r.policy
                cells[key] = res
            shutil.rmtree(state_dir, ignore_errors=True)

    # round 1: from pi_0 (the "from scratch" row; the plastic variant from pi_0 is the paper stage,
    # pi_0's critic being fresh and its normaliser empty), which also makes the slow and running starts
    index = 0
    scratch_variants = [v for v in cfg.variants if v != "plastic"] or ["paper"]
    if "paper" not in scratch_variants:
        scratch_variants.insert(0, "paper")
    specs = []
    for variant in scratch_variants:
        for user in range(len(cfg.speeds)):
            index += 1
            specs.append((PI0, user, variant, index))
    run_cells(specs, "scratch")
    if "plastic" in cfg.variants:
        for user in range(len(cfg.speeds)):
            cells[f"{PI0}-u{user}-plastic"] = {**cells[f"{PI0}-u{user}-paper"], "variant": "plastic"}
    starts[SLOW] = cells[f"{PI0}-u0-paper"]["_policy"]
    source = {SLOW: f"{PI0}-u0-paper"}
    # a running start at c m/s: the round-1 policy whose measured velocity is nearest c (a user's RM
    # policy need not run at that user's speed: it is the gait, not the label, that makes a start)
    pool_of_starts = [k for k in cells if k != source[SLOW] and not k.endswith("-plastic")]
    for c in cfg.running:
        key = min(pool_of_starts, key=lambda k: (abs(cells[k]["velocity"] - c), k))
        starts[f"run{c:g}"], source[f"run{c:g}"] = cells[key]["_policy"], key
    # round 2: every warm start x target x variant
    specs = []
    for start_name in cfg.start_names()[1:]:
        for user in range(1, len(cfg.speeds)):
            for variant in cfg.variants:
                index += 1
                specs.append((start_name, user, variant, index))
    run_cells(specs, "warm")
    start_info = {}
    for name in cfg.start_names()[1:]:
        src = cells[source[name]]
        start_info[name] = {"cell": source[name], "velocity": src["velocity"], "std": src["std"], "G_all": src["G_all"]}
    result = {
        "config": setting,
        "users": list(cfg.speeds),
        "starts": start_info,
        "cells": [{k: v for k, v in c.items() if k != "_policy"} for c in cells.values()],
        "wall_time_s": round(time.perf_counter() - t_all, 1),
    }
    result["grid"] = transfer_grid(result)
    _atomic_json(out / "transfer.json", result)
    return result


def config_from(d: dict) -> TransferConfig:
    """The TransferConfig of a result's ``config`` (JSON lists back to tuples)."""
    return from_dict(TransferConfig, d)


def transfer_grid(result: dict) -> dict:
    """Per variant: rows = start points, columns = target users (not the slow one), G and G - G(pi_0)."""
    cfg = config_from(result["config"])
    by = {(c["start"], c["user"], c["variant"]): c for c in result["cells"]}
    grid = {}
    users = list(range(1, len(cfg.speeds)))
    for v in cfg.variants:
        G = [[by[(s, u, v)]["G"] for u in users] for s in cfg.start_names()]
        scratch = G[0]
        grid[v] = {
            "starts": cfg.start_names(),
            "targets": [cfg.speeds[u] for u in users],
            "G": G,
            "gain": [[g - g0 for g, g0 in zip(row, scratch)] for row in G],
        }
    return grid


def transfer_figure(result: dict, path: Path | str) -> Path:
    """One heatmap per variant: G after the stage, each cell annotated with its gain over pi_0's stage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = result["grid"]
    fig, axes = plt.subplots(1, len(grid), figsize=(4.2 * len(grid), 3.6), squeeze=False)
    for n, (ax, (variant, g)) in enumerate(zip(axes[0], grid.items())):
        G = np.array(g["G"])
        im = ax.imshow(G, vmin=0.0, vmax=1.0, cmap="viridis")
        for i in range(G.shape[0]):
            for j in range(G.shape[1]):
                gain = g["gain"][i][j]
                txt = f"{G[i, j]:.2f}" if i == 0 else f"{G[i, j]:.2f}\n{gain:+.2f}"
                ax.text(j, i, txt, ha="center", va="center", fontsize=7, color="white" if G[i, j] < 0.6 else "black")
        ax.set_xticks(range(len(g["targets"])), [f"{t:g}" for t in g["targets"]])
        speed = {name: f" ({info['velocity']:.2f} m/s)" for name, info in result.get("starts", {}).items()}
        ax.set_yticks(range(len(g["starts"])), [f"{s}{speed.get(s, '')}" for s in g["starts"]] if n == 0 else [])
        ax.set_xlabel("target user (m/s)")
        ax.set_title(f"{variant}: G after one stage\n(+/- vs the stage from pi0)", fontsize=9)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="G of the target user")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path
