"""Random Order (the paper's appendix, Analysis on Ordering): CurriPO's curriculum for its hardest users,
run again in a permuted order."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from ..metrics import evaluate_policy
from ..policy import load_checkpoint, make_pi0, save_checkpoint
from ..traversal import TraversalConfig, ppo_stage
from .common import Setting


def curriculum_of(wake: list[dict], checkpoint: int) -> list[int]:
    """The users of the stages on the wake path from pi_0 to ``checkpoint``, in order."""
    users = []
    w = checkpoint
    while wake[w]["parent"] is not None:
        users.append(wake[w]["user"])
        w = wake[w]["parent"]
    return users[::-1]


def run(s: Setting, n_targets: int = 3) -> dict:
    """Random Order (Appendix, Analysis on Ordering): for the hardest users CurriPO served through a
    curriculum of at least two stages, permute the curriculum's intermediate reward models (the final
    stage's stays last), run the same number of KL-anchored stages of the same budget, each from the
    preceding checkpoint, and measure the target user's G at the end against CurriPO's (``s.source``: the
    curripo run's results)."""
    task, bank, stats, pop, seed, work = s.task, s.bank, s.stats, s.pop, s.seed, s.work
    ev, log, ppo_cfg, members = s.ev, s.log, s.ppo_cfg, s.members
    curripo = s.source
    if curripo is None:
        raise ValueError("random-order permutes CurriPO's curriculum: it needs the curripo run's results")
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
