"""CurriPO and its ablations (the paper's algorithm with some of its TraversalConfig fields set), and
``curripo-service``: the traversal a user of the service gets (the service's rule fields and bank reading),
at the profile's budgets."""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import Any

import numpy as np

from ..following import FollowingRuler
from ..traversal import TraversalConfig, build_traversal, stage_ppo_config, wake_is_tree
from .common import Setting, evaluate_nodes, per_user


def run(s: Setting) -> dict:
    """A traversal method's run: CurriPO with the method's TraversalConfig fields (``s.params``) and the run's
    overrides at the profile's budgets; with ``s.follows`` its reward models follow the policies
    (following.FollowingRuler)."""
    task, bank, stats, pop, seed, prof, work = s.task, s.bank, s.stats, s.pop, s.seed, s.prof, s.work
    ev, log, ppo_cfg, segment_len, members, follows = s.ev, s.log, s.ppo_cfg, s.segment_len, s.members, s.follows
    fields: dict[str, Any] = {
        "stage_steps": prof.stage_steps,
        "budget_steps": prof.budget_steps,
        "probe_episodes": prof.probe_episodes,
        "probe_steps": prof.probe_steps,
    }
    fields.update(s.params)
    fields.update(s.overrides or {})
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
        compute=s.compute,
    )
    res = trav.run()
    train_s = time.perf_counter() - t0
    assert wake_is_tree(res.wake)
    comp = res.state.comp_array
    # G of every user at every wake node (for the wake figure and diagnosis), then the served G
    G_nodes, se_nodes = evaluate_nodes(task, res.policies, pop, ev, seed, s.compute)
    idx = np.arange(pop.n_users)
    G, se = G_nodes[res.assignment, idx], se_nodes[res.assignment, idx]
    out = {
        "config": {"traversal": asdict(tcfg), "ppo": asdict(stage_ppo_config(ppo_cfg, tcfg))},
        "per_user": per_user(pop, G, se, res.assignment, comp),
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
                **({"round": n.info["round"], "round_size": n.info["round_size"]} if "round" in n.info else {}),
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
