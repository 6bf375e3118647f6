"""RM and RM+RND (the paper's appendix, Baselines): one PPO run per user from pi_0 on its own z-scored reward
model, RM+RND with a random-network-distillation bonus; each also "served from its own pool" (Tables 3/4)."""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..config import PPOConfig
from ..following import FollowingRuler
from ..policy import ActorCritic, load_checkpoint, make_pi0, save_checkpoint
from ..reward_bank import user_reward
from ..traversal import TraversalConfig
from .common import Log, RewardFn, Setting, measure_policies

if TYPE_CHECKING:
    from ..experiments import RunProfile


def run(s: Setting) -> dict:
    """RM / RM+RND (Appendix, Baselines): one PPO run per user from pi_0 on its z-scored model
    (:func:`per_user_ppo`). With ``s.follows``: :func:`_train_following` first, and the policies are served
    and probed by the models as they ended."""
    cfg = replace(s.ppo_cfg, rnd_coef=float(s.params["rnd_coef"]), kl_beta=0.0)
    pi0 = make_pi0(s.bank.obs_dim, s.bank.act_dim, s.ppo_cfg, s.seed)
    s.work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    bank, stats, ruler = s.bank, s.stats, None
    if s.follows is not None:
        ruler = _train_following(
            s.task, bank, stats, s.pop, s.seed, s.prof, s.work, s.log, cfg, pi0, s.segment_len, s.members, s.follows
        )
        bank, stats = ruler.bank, ruler.stats
    out = per_user_ppo(
        replace(s, bank=bank, stats=stats), lambda u: user_reward(bank, stats, u, s.members), cfg, pi0, t0,
        real_steps=ruler is not None,
    )  # fmt: skip
    if ruler is not None:
        out["follow"] = ruler.summary()
    return out


def per_user_ppo(
    s: Setting, reward_of: Callable[[int], RewardFn], cfg: PPOConfig, pi0: ActorCritic, t0: float,
    real_steps: bool = False,
) -> dict:  # fmt: skip
    """One PPO run per user from ``pi0`` on ``reward_of(u)`` (RM's, or another method's reward model),
    ``prof.rm_steps`` each, trained ``prof.rm_batch`` users at a time in one batched loop (ppo.train: run k
    is bit for bit the separate PPO run of its seed, so batching changes the speed, never the result). A
    batch checkpoints every few rollouts and each user's policy is saved when its batch ends, so a killed run
    resumes mid-batch. Then each user's own policy is measured, and the "served from own pool" variant
    (Tables 3/4): Eq. serve over the method's own policies under the bank ``s.bank`` (the same ruler for
    every method). ``real_steps``: count env steps as the checkpoints record them (runs in rounds)."""
    from ..ppo import PPO, batch_members, train

    task, pop, seed, prof, work = s.task, s.pop, s.seed, s.prof, s.work
    paths = [work / f"user_{u:03d}.safetensors" for u in range(pop.n_users)]
    for lo in range(0, pop.n_users, prof.rm_batch):
        batch = [u for u in range(lo, min(pop.n_users, lo + prof.rm_batch)) if not paths[u].exists()]
        if not batch:
            continue
        t1 = time.perf_counter()
        state_dir = work / f"batch_{lo:03d}"
        batch = batch_members(state_dir / "users.json", batch)
        # on Ray: the batch split into one task per CPU of the cluster, each a batched loop over its share (the
        # same bits: ppo.train); a batch begun resumes split as it began (one process, or its n parts), wherever
        parts = sorted(state_dir.glob("part-*-of-*"))
        if PPO.has_state(state_dir):
            workers = 1
        elif parts:
            workers = int(parts[0].name.rsplit("-", 1)[1])
        else:
            workers = s.compute.slots()
        results = train(
            task,
            [reward_of(u) for u in batch],
            prof.rm_steps,
            cfg,
            seeds=[seed * 1000 + 500 + u for u in batch],
            inits=[pi0] * len(batch),
            checkpoint_dir=state_dir,
            workers=workers,
            compute=s.compute,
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
            s.log(f"user {u} (target {pop.targets[u, 0]:.2f}): rollout velocity {meta['mean_velocity']:.2f}")
        shutil.rmtree(state_dir, ignore_errors=True)
        took = time.perf_counter() - t1
        s.log(f"users {batch[0]}-{batch[-1]}: {len(batch)} x {prof.rm_steps:,} steps in {took:.0f}s")
    policies: list[ActorCritic] = []
    velocities = []
    steps = 0
    for path in paths:
        pol, meta = load_checkpoint(path)
        policies.append(pol)
        velocities.append(meta.get("mean_velocity"))
        steps += int(meta.get("steps", prof.rm_steps))
    out = measure_policies(s, policies, time.perf_counter() - t0)
    out["config"] = {"ppo": asdict(cfg), "rm_steps": prof.rm_steps}
    out["env_steps"] = steps if real_steps else int(prof.rm_steps * pop.n_users)
    out["rollout_velocity"] = velocities
    return out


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
    from ..ppo import train
    from ..traversal import probe_rollout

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
        results = train(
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
