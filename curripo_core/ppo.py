"""The one PPO of every method: K independent runs trained in one loop (a single run is a batch of one).

The reward is a function of a batch of transitions, ``reward_fn(obs, act, features) -> (B,)`` (a user's
z-scored reward model, or the pool's target-speed reward); it is called once per rollout on all
n_envs * n_steps transitions of a run, so a reward model scores them in one batched call. The traversal's
stages, the transfer grid, the baselines' per-user runs and the pool's policies all train through ``train``.

Optional KL to a frozen reference policy (Eq. stage), in one of two forms (docs/decisions.md):

* ``kl_mode='logratio'`` (default): r_t <- r_t - beta * (log pi(a_t|s_t) - log pi_ref(a_t|s_t)),
  the RLHF form. Its expectation under pi is beta * KL(pi || pi_ref), and because it depends on the
  sampled action the policy gradient carries it toward pi_ref. (Subtracting the *analytic* per-state
  KL from the reward does not: it is constant in a_t, so PPO sees no gradient toward pi_ref; a pilot
  here saw 6-30 nats/step of drift with it.)
* ``kl_mode='loss'``: beta * mean_t KL(pi(.|s_t) || pi_ref(.|s_t)) added to the PPO loss, with its
  exact analytic gradient.

PPO health: approx_kl (the k3 estimator (r - 1) - log r), clipfrac and explained variance are logged
per rollout; with ``target_kl`` a run's epoch loop stops at the first minibatch whose approx_kl exceeds
1.5 * target_kl (SB3's rule, stable-baselines3 PR #356).

``terminated`` and ``truncated`` stay apart: on truncation the reward is bootstrapped with
gamma * V(final_obs) (SB3 issue #633) and GAE stops at every episode end.

Many jobs train many independent policies under one PPOConfig (RM: a policy per user; the pool's
policies; grids of stages). Every numpy call carries all K runs: weights are stacked ``(K, in, out)``,
the matmuls are 3-D ``np.matmul`` (one BLAS call per run inside one numpy call), every elementwise op
and Adam step covers the K runs at once, and one VecEnv steps the K * n_envs envs. The gradients are
written by hand (checked against torch autograd in tests/core/test_ppo.py).

Each run stays its own: its own seed stream, policy, Adam state, observation normaliser, reward
function, minibatch permutations, target-KL early stop, reference policy (KL anchor), RND and init.
Run k with seed s consumes exactly the random numbers a batch of one with seed s does (its Generator
``default_rng(s)`` draws the action noise and permutations in the same order; its envs get
``default_rng(s * 1000 + 1 + i)``), and every per-run slice of a stacked op is the same floating-point
computation whatever K is (the same BLAS call on the same shapes, the same reduction order), so a run's
actions, parameters and logs are **bit-identical** whichever runs share its batch
(tests/core/test_ppo.py). A run whose target-KL stop fires is masked: it leaves the stacked computation
for the rest of that update while the others go on.

Resumable: ``save(directory)`` writes the whole state (policies, Adam states, normalisers, references,
RND, every Generator, the exact MuJoCo state of every env: qpos, qvel, qacc_warmstart, episode clocks
and reset generators) as one ``state.npz`` (``atomic.atomic_path`` with fsync); ``PPO.resume`` rebuilds
it and training goes on bit-identically to an unbroken run. ``train`` is the resumable entry point: it
resumes from ``checkpoint_dir`` when a state is there and checkpoints every few rollouts.

Speed (``curripo bench ppo --users 12``, HalfCheetah, OMP_NUM_THREADS=1): docs/performance.md.
"""

from __future__ import annotations

import io
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .atomic import atomic_path, atomic_write_text, temporaries
from .compute import Compute, beat
from .config import PPOConfig, from_dict
from .policy import ActorCritic, flat_views, gaussian_kl, gaussian_log_prob
from .rnd import RND
from .tasks import Task
from .vecenv import VecEnv

RewardFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""(obs (B, obs_dim) raw, applied action (B, act_dim), features (B, 3)) -> reward (B,)."""


def compute_gae(
    rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, last_value: np.ndarray, gamma: float, lam: float
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over (T, n) arrays.

    ``dones[t]`` marks that the episode ended at step t (terminated or truncated); any truncation
    bootstrap is already inside ``rewards[t]``. Returns (advantages, returns = advantages + values).
    """
    T = rewards.shape[0]
    adv = np.zeros_like(rewards, dtype=np.float64)
    last = np.zeros(rewards.shape[1:], dtype=np.float64)
    for t in range(T - 1, -1, -1):
        next_v = last_value if t == T - 1 else values[t + 1]
        nonterminal = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_v * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        adv[t] = last
    return adv, adv + values


@dataclass
class Rollout:
    """n_steps x n_envs transitions, as collected (time-major)."""

    obs_raw: np.ndarray
    obs: np.ndarray
    actions: np.ndarray
    applied: np.ndarray
    logp: np.ndarray
    values: np.ndarray
    mu: np.ndarray
    features: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    trunc_values: np.ndarray
    next_obs_raw: np.ndarray
    last_value: np.ndarray
    rewards: np.ndarray | None = None
    extrinsic: np.ndarray | None = None
    mu_ref: np.ndarray | None = None
    advantages: np.ndarray | None = None
    returns: np.ndarray | None = None

    def flat(self, name: str) -> np.ndarray:
        a = getattr(self, name)
        return a.reshape(a.shape[0] * a.shape[1], *a.shape[2:])


def shape_rewards(
    cfg: PPOConfig, reward_fn: RewardFn, policy: ActorCritic, ref: ActorCritic | None, rnd: RND | None, ro: Rollout
) -> dict:
    """The rollout's rewards before GAE: task reward, KL log-ratio to ``ref``, RND bonus and the truncation
    bootstrap, into ``ro.extrinsic`` / ``ro.mu_ref`` / ``ro.rewards``. Returns the KL / RND log entries.
    One run's part of ``PPO.compute_rewards``."""
    T, n = ro.logp.shape
    ext = np.asarray(reward_fn(ro.flat("obs_raw"), ro.flat("applied"), ro.flat("features")), np.float64)
    if ext.shape != (T * n,):
        raise ValueError(f"reward_fn returned shape {ext.shape}, expected ({T * n},)")
    ro.extrinsic = ext.reshape(T, n)
    r = ro.extrinsic.copy()
    log: dict = {}
    if ref is not None:
        x_ref = ref.normalize(ro.flat("obs_raw"))
        mu_ref = ref.actor(x_ref).mu
        ro.mu_ref = mu_ref.reshape(T, n, -1)
        kl = gaussian_kl(ro.flat("mu"), policy.log_std, mu_ref, ref.log_std)
        log["kl_ref"] = float(kl.mean())
        if cfg.kl_beta > 0 and cfg.kl_mode == "logratio":
            logp_ref = gaussian_log_prob(mu_ref, ref.log_std, ro.flat("actions")).reshape(T, n)
            r -= cfg.kl_beta * (ro.logp - logp_ref)
    if rnd is not None:
        nxt = ro.flat("next_obs_raw")
        bonus = rnd.bonus(nxt).reshape(T, n)
        log["rnd_bonus"] = float(bonus.mean())
        log["rnd_loss"] = rnd.train(nxt)
        r += cfg.rnd_coef * bonus
    r += cfg.gamma * ro.trunc_values * ro.truncated
    ro.rewards = r
    return log


def rollout_log(ro: Rollout) -> dict:
    """Task reward, velocity and episode ends of a rollout whose rewards are shaped."""
    assert ro.extrinsic is not None
    return {
        "mean_reward": float(ro.flat("extrinsic").mean()),
        "mean_velocity": float(ro.features[..., 0].mean()),
        "episodes_ended": int((ro.terminated | ro.truncated).sum()),
    }


def update_log(
    ro: Rollout,
    policy: ActorCritic,
    kls: list[float],
    clips: list[float],
    pgs: list[float],
    vls: list[float],
    epochs: int,
    stop: bool,
) -> dict:
    """One run's update log: the minibatch statistics' means, explained variance, epochs, steps, std."""
    y, yhat = ro.flat("returns"), ro.flat("values")
    var_y = float(np.var(y))
    ev = float("nan") if var_y == 0 else 1.0 - float(np.var(y - yhat)) / var_y
    return {
        "approx_kl": float(np.mean(kls)),
        "clipfrac": float(np.mean(clips)),
        "pg_loss": float(np.mean(pgs)),
        "v_loss": float(np.mean(vls)),
        "explained_variance": ev,
        "epochs": epochs,
        "grad_steps": len(kls) - int(stop),
        "early_stop": stop,
        "std": float(np.exp(policy.log_std).mean()),
    }


@dataclass
class PPOResult:
    policy: ActorCritic
    steps: int
    seconds: float
    logs: list[dict] = field(default_factory=list)


STATE_FILE = "state.npz"
STATE_VERSION = 1
LOG_2PI = math.log(2 * math.pi)


def fresh_policy_seed(seed: int) -> int:
    """The initial weights' seed of a fresh policy in a run of seed ``seed``: a stream of its own. (Until
    2026-12-19 it was ``seed`` itself, the same stream as the run's action noise and minibatch permutations,
    so a fresh policy's first actions' noise was the very draws its first layer was made of; docs/decisions.md.)"""
    return int(np.random.SeedSequence([int(seed), 2]).generate_state(1)[0])


def fresh_policy(obs_dim: int, act_dim: int, cfg: PPOConfig, seed: int) -> ActorCritic:
    """A new policy of ``cfg``'s width, initial log std and observation normaliser."""
    return ActorCritic(
        obs_dim, act_dim, cfg.hidden, seed=seed, init_log_std=cfg.init_log_std, norm_obs=cfg.norm_obs,
        obs_clip=cfg.obs_clip,
    )  # fmt: skip


def stacked_views(flat: np.ndarray, layout: dict[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
    """Named ``(K, *shape)`` views into a ``(K, n_params)`` stack laid out as ``layout`` (writes go through)."""
    k, views, off = flat.shape[0], {}, 0
    for name, shape in layout.items():
        n = int(np.prod(shape))
        v = flat[:, off : off + n].reshape(k, *shape)
        if v.flags.owndata:  # reshape of this slice never copies; guard the invariant
            raise AssertionError(f"{name}: stacked view is a copy")
        views[name] = v
        off += n
    return views


@dataclass
class _UpdateData:
    """One update's flattened (K * B, ...) rollout arrays and per-run bookkeeping."""

    B: int
    x: np.ndarray
    a: np.ndarray
    logp: np.ndarray
    adv: np.ndarray
    ret: np.ndarray
    mu_ref: np.ndarray | None
    stats: np.ndarray
    count: np.ndarray
    epochs: np.ndarray
    stopped: np.ndarray


@dataclass
class BatchedRollout:
    """One rollout of all K runs: run-major arrays ``(K, T, n, ...)`` and each run's ``Rollout`` (views)."""

    obs: np.ndarray
    actions: np.ndarray
    logp: np.ndarray
    values: np.ndarray
    runs: list[Rollout]
    advantages: np.ndarray | None = None
    returns: np.ndarray | None = None


def _shaped(ro: Rollout) -> np.ndarray:
    assert ro.rewards is not None
    return ro.rewards


def _dtanh(h: np.ndarray) -> np.ndarray:
    """1 - h * h (tanh's derivative from its output), in one temporary."""
    t = h * h
    return np.subtract(1, t, out=t)


class _Work:
    """The runs still updating in this epoch: stacked parameters, Adam moments and gradients of rows
    ``rows``. With all K runs these are the batch's own arrays; a subset is gathered (and written back
    by ``flush``) so a stopped run costs nothing and is never touched."""

    def __init__(self, b: PPO, rows: np.ndarray):
        self.b, self.rows = b, rows
        self.full = rows.size == b.K
        if self.full:
            self.theta, self.m, self.v = b.theta, b.adam_m, b.adam_v
        else:
            self.theta, self.m, self.v = b.theta[rows], b.adam_m[rows], b.adam_v[rows]
        shape = self.theta.shape
        self.grad = np.zeros(shape, np.float32)
        self.tmp = np.empty(shape, np.float32)
        self.tmp2 = np.empty(shape, np.float32)
        self.P = stacked_views(self.theta, b.layout)
        self.G = stacked_views(self.grad, b.layout)
        self.ref_inv_var = None if b.ref_inv_var is None else b.ref_inv_var[rows]

    def flush(self) -> None:
        if not self.full:
            self.b.theta[self.rows] = self.theta
            self.b.adam_m[self.rows] = self.m
            self.b.adam_v[self.rows] = self.v


class PPO:
    """K independent PPO runs of one task and one PPOConfig, trained together (K = 1: a single run).

    ``reward_fns[k]``, ``seeds[k]``, ``inits[k]``, ``refs[k]`` are run k's reward function, seed, warm
    start (None: a fresh policy, ``fresh_policy_seed(seeds[k])``) and KL reference (None with ``cfg.kl_beta > 0``: its
    own start, frozen). Seeds default to 0..K-1. ``learn`` returns one ``PPOResult`` per run.
    """

    def __init__(
        self,
        task: Task,
        reward_fns: Sequence[RewardFn],
        cfg: PPOConfig = PPOConfig(),
        seeds: Sequence[int] | None = None,
        inits: Sequence[ActorCritic | None] | None = None,
        refs: Sequence[ActorCritic | None] | None = None,
    ):
        K = len(reward_fns)
        if K < 1:
            raise ValueError("PPO needs at least one reward function")
        seeds = list(range(K)) if seeds is None else [int(s) for s in seeds]
        inits = [None] * K if inits is None else list(inits)
        refs = [None] * K if refs is None else list(refs)
        if not len(seeds) == len(inits) == len(refs) == K:
            raise ValueError(f"{K} reward functions but {len(seeds)} seeds, {len(inits)} inits, {len(refs)} refs")
        self.task, self.reward_fns, self.cfg, self.seeds, self.K = task, list(reward_fns), cfg, seeds, K
        n = cfg.n_envs
        self.env = VecEnv(task, K * n, seed=0, threads=cfg.env_threads)
        # run k's envs reset from the generators a VecEnv(seed=s * 1000 + 1) of its own would own
        self.env.rngs = [np.random.default_rng(s * 1000 + 1 + i) for s in seeds for i in range(n)]
        D, A = self.env.obs_dim, self.env.act_dim
        pols: list[ActorCritic] = []
        for s, init in zip(seeds, inits, strict=True):
            if init is None:
                pol = fresh_policy(D, A, cfg, fresh_policy_seed(s))
            else:
                if (init.obs_dim, init.act_dim) != (D, A):
                    raise ValueError(
                        f"warm-start policy is for obs/act {init.obs_dim}/{init.act_dim}, task {task.name} has {D}/{A}"
                    )
                pol = init.copy()
            pols.append(pol)
        shape = {(p.hidden, p.norm_obs, p.obs_clip) for p in pols}
        if len(shape) > 1:
            raise ValueError(f"the runs' policies differ in (hidden, norm_obs, obs_clip): {sorted(shape)}")
        p0 = pols[0]
        self.layout, self.norm_obs, self.obs_clip = p0.layout, p0.norm_obs, p0.obs_clip
        # the K parameter vectors in one stack; each run's ActorCritic is a live view of its row
        self.theta = np.stack([p.theta for p in pols])
        for k, pol in enumerate(pols):
            pol.theta = self.theta[k]
            pol.p = flat_views(pol.theta, pol.layout)
        self.policies = pols
        self.P = stacked_views(self.theta, self.layout)
        # the K observation normalisers as stacked arrays; each policy's obs_rms.mean / var view its row
        self.rms_mean = np.stack([p.obs_rms.mean for p in pols]).astype(np.float64)
        self.rms_var = np.stack([p.obs_rms.var for p in pols]).astype(np.float64)
        self.rms_count = np.array([p.obs_rms.count for p in pols], dtype=np.float64)
        self._bind_rms()
        self.refs: list[ActorCritic | None] = []
        for pol, ref in zip(pols, refs, strict=True):
            if cfg.kl_beta > 0 and ref is None:
                ref = pol.copy()  # Eq. stage: the stage's own start, frozen
            self.refs.append(ref.copy() if ref is not None else None)
        self.ref_inv_var: np.ndarray | None = None
        if cfg.kl_beta > 0 and cfg.kl_mode == "loss":
            self.ref_inv_var = np.stack([np.exp(-2 * r.log_std) for r in self.refs if r is not None])
        self.rngs = [np.random.default_rng(s) for s in seeds]
        self.rnds = [
            RND(D, cfg.rnd_hidden, cfg.rnd_features, cfg.rnd_lr, s) if cfg.rnd_coef > 0 else None for s in seeds
        ]
        self.adam_m = np.zeros_like(self.theta)
        self.adam_v = np.zeros_like(self.theta)
        self.adam_t = np.zeros(K, dtype=np.int64)
        self.obs = self.env.reset()
        self.steps = 0
        """env steps per run so far (each run has taken this many)."""
        self.target_steps = 0
        """where the current (or interrupted) ``learn`` stops, per run."""
        self.rollouts = 0
        self.seconds = 0.0
        """training wall time so far, carried across a resume."""
        self.logs: list[list[dict]] = [[] for _ in range(K)]

    def _bind_rms(self) -> None:
        for k, pol in enumerate(self.policies):
            pol.obs_rms.mean, pol.obs_rms.var = self.rms_mean[k], self.rms_var[k]
            pol.obs_rms.count = float(self.rms_count[k])

    # -- collection -----------------------------------------------------------------------------
    def _normalize(self, obs: np.ndarray) -> np.ndarray:
        """(K, m, D) raw -> float32 normalised, each run with its own statistics (ActorCritic.normalize)."""
        if not self.norm_obs:
            return np.asarray(obs, dtype=np.float32)
        z = (obs - self.rms_mean[:, None]) / np.sqrt(self.rms_var + 1e-8)[:, None]
        return np.clip(z, -self.obs_clip, self.obs_clip).astype(np.float32)

    def _rms_update(self, obs: np.ndarray) -> None:
        """RunningMeanStd.update of every run on its (K, n, D) observations, in place, same arithmetic."""
        bmean, bvar, bcount = obs.mean(axis=1), obs.var(axis=1), obs.shape[1]
        count = self.rms_count[:, None]
        delta = bmean - self.rms_mean
        tot = count + bcount
        m2 = self.rms_var * count + bvar * bcount + delta**2 * count * bcount / tot
        self.rms_mean[:] = self.rms_mean + delta * bcount / tot
        self.rms_var[:] = m2 / tot
        self.rms_count += bcount

    @staticmethod
    def _layer(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
        """tanh(x @ w + b) per run (ActorCritic's hidden layer), in place in the matmul's output."""
        h = x @ w
        h += b[:, None]
        return np.tanh(h, out=h)

    def _actor(self, P: dict[str, np.ndarray], x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        h1 = self._layer(x, P["actor.w1"], P["actor.b1"])
        h2 = self._layer(h1, P["actor.w2"], P["actor.b2"])
        mu = h2 @ P["actor.w3"]
        mu += P["actor.b3"][:, None]
        return mu, h1, h2

    def _critic(self, P: dict[str, np.ndarray], x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c1 = self._layer(x, P["critic.w1"], P["critic.b1"])
        c2 = self._layer(c1, P["critic.w2"], P["critic.b2"])
        return (c2 @ P["critic.w3"])[:, :, 0] + P["critic.b3"], c1, c2

    def collect_rollouts(self) -> BatchedRollout:
        """One rollout of every run: n_steps steps of all K * n_envs envs."""
        cfg, env, P, K = self.cfg, self.env, self.P, self.K
        T, n, D, A = cfg.n_steps, cfg.n_envs, env.obs_dim, env.act_dim
        f32 = np.float32
        obs_raw = np.empty((K, T, n, D))
        next_raw = np.empty((K, T, n, D))
        obs_n = np.empty((K, T, n, D), f32)
        acts = np.empty((K, T, n, A), f32)
        applied = np.empty((K, T, n, A), f32)
        mus = np.empty((K, T, n, A), f32)
        logps = np.empty((K, T, n))
        values = np.empty((K, T, n))
        feats = np.empty((K, T, n, 3))
        term = np.empty((K, T, n), bool)
        trunc = np.empty((K, T, n), bool)
        trunc_v = np.zeros((K, T, n))
        log_std = P["log_std"]
        std = np.exp(log_std)[:, None]
        logp_shift = np.sum(log_std, axis=1)[:, None]
        eps = np.empty((K, n, A), f32)
        obs = self.obs.reshape(K, n, D)
        for t in range(T):
            if self.norm_obs:
                self._rms_update(obs)
            x = self._normalize(obs)
            mu = self._actor(P, x)[0]
            for k, rng in enumerate(self.rngs):
                eps[k] = rng.standard_normal((n, A))  # drawn in float64, stored in float32
            a = mu + std * eps
            a_env = np.clip(a, -1.0, 1.0)
            out = env.step(a_env.reshape(K * n, A))
            obs_raw[:, t], obs_n[:, t], acts[:, t], applied[:, t], mus[:, t] = obs, x, a, a_env, mu
            logps[:, t] = -0.5 * np.sum(eps * eps, axis=2) - logp_shift - 0.5 * LOG_2PI * A
            values[:, t] = self._critic(P, x)[0]
            feats[:, t] = out.features.reshape(K, n, 3)
            term[:, t] = out.terminated.reshape(K, n)
            tr = out.truncated.reshape(K, n)
            trunc[:, t] = tr
            final = out.final_obs.reshape(K, n, D)
            next_raw[:, t] = final
            if tr.any():
                for j in np.flatnonzero(tr.any(axis=1)):
                    idx = np.flatnonzero(tr[j])
                    pol = self.policies[j]  # its obs_rms views this run's current statistics
                    trunc_v[j, t, idx] = pol.value(pol.normalize(final[j, idx]))
            obs = out.obs.reshape(K, n, D)
        self.obs = obs.reshape(K * n, D)
        last_value = self._critic(P, self._normalize(obs))[0]  # float32, as values (GAE rounds gamma * V in it)
        self.steps += T * n
        for k, pol in enumerate(self.policies):
            pol.obs_rms.count = float(self.rms_count[k])
        runs = [
            Rollout(
                obs_raw[k],
                obs_n[k],
                acts[k],
                applied[k],
                logps[k],
                values[k],
                mus[k],
                feats[k],
                term[k],
                trunc[k],
                trunc_v[k],
                next_raw[k],
                last_value[k],
            )
            for k in range(K)
        ]
        return BatchedRollout(obs_n, acts, logps, values, runs)

    def compute_rewards(self, bro: BatchedRollout) -> list[dict]:
        """Each run's rewards with its own reward function, reference and RND (ppo.shape_rewards), then
        GAE of all runs in one call. Returns the K log dicts."""
        cfg = self.cfg
        runs = zip(self.reward_fns, self.policies, self.refs, self.rnds, bro.runs, strict=True)
        logs = [shape_rewards(cfg, fn, pol, ref, rnd, ro) for fn, pol, ref, rnd, ro in runs]
        # time-major (T, K, n) views: compute_gae is elementwise over everything but time
        rewards = np.stack([_shaped(ro) for ro in bro.runs], axis=1)
        values = bro.values.transpose(1, 0, 2)
        dones = np.stack([(ro.terminated | ro.truncated) for ro in bro.runs], axis=1).astype(np.float64)
        last = np.stack([ro.last_value for ro in bro.runs])
        adv, ret = compute_gae(rewards, values, dones, last, cfg.gamma, cfg.gae_lambda)
        for k, ro in enumerate(bro.runs):
            ro.advantages, ro.returns = adv[:, k], ret[:, k]
            logs[k].update(rollout_log(ro))
        bro.advantages, bro.returns = adv.transpose(1, 0, 2), ret.transpose(1, 0, 2)
        return logs

    # -- update ------------------------------------------------------------------------------------
    def _grad(
        self,
        w: _Work,
        x: np.ndarray,
        a: np.ndarray,
        old_logp: np.ndarray,
        adv: np.ndarray,
        ret: np.ndarray,
        mu_ref: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The analytic gradient of each run's PPO loss on its minibatch (x (Ka, m, D), ...) for the runs
        of ``w`` at once, into ``w.grad``:

        loss = -mean(min(r A, clip(r) A)) + vf_coef mean((V - R)^2) - ent_coef H
               [+ kl_beta mean KL(pi || pi_ref) if kl_mode == 'loss'].

        Every operation runs over a leading run axis, so a run's numbers do not depend on which runs share
        the call. Returns per-run (approx_kl, clipfrac, pg_loss, v_loss) as float64 arrays."""
        cfg, P, G = self.cfg, w.P, w.G
        m = x.shape[1]
        log_std = P["log_std"]
        inv_std = np.exp(-log_std)[:, None]
        mu, h1, h2 = self._actor(P, x)
        z = (a - mu) * inv_std
        new_logp = -0.5 * np.sum(z * z, axis=2) - np.sum(log_std, axis=1)[:, None] - 0.5 * LOG_2PI * mu.shape[2]
        log_ratio = new_logp - old_logp
        ratio = np.exp(log_ratio)
        s1 = ratio * adv
        s2 = np.clip(ratio, 1 - cfg.clip_range, 1 + cfg.clip_range) * adv
        inv_m = 1.0 / m
        pg_loss = -np.minimum(s1, s2).sum(axis=1).astype(np.float64) * inv_m
        g_logp = np.where(s1 <= s2, -s1 / m, 0.0).astype(np.float32)[:, :, None]
        g_mu = g_logp * z * inv_std
        z *= z
        z -= 1.0
        z *= g_logp
        G["log_std"][:] = np.sum(z, axis=1) - cfg.ent_coef
        if cfg.kl_beta > 0 and cfg.kl_mode == "loss":
            assert w.ref_inv_var is not None and mu_ref is not None
            ref_inv_var = w.ref_inv_var[:, None]
            g_mu += (cfg.kl_beta / m) * (mu - mu_ref) * ref_inv_var
            G["log_std"][:] += cfg.kl_beta * (np.exp(2 * log_std) * w.ref_inv_var - 1.0)
        # actor backward (in place: fewer passes over memory)
        np.matmul(h2.transpose(0, 2, 1), g_mu, out=G["actor.w3"])
        np.sum(g_mu, axis=1, out=G["actor.b3"])
        d2 = g_mu @ P["actor.w3"].transpose(0, 2, 1)
        d2 *= _dtanh(h2)
        np.matmul(h1.transpose(0, 2, 1), d2, out=G["actor.w2"])
        np.sum(d2, axis=1, out=G["actor.b2"])
        d1 = d2 @ P["actor.w2"].transpose(0, 2, 1)
        d1 *= _dtanh(h1)
        np.matmul(x.transpose(0, 2, 1), d1, out=G["actor.w1"])
        np.sum(d1, axis=1, out=G["actor.b1"])
        # critic backward: vf_coef * mean((v - R)^2)
        v, c1, c2 = self._critic(P, x)
        dv = v - ret
        v_loss = np.matmul(dv[:, None, :], dv[:, :, None])[:, 0, 0].astype(np.float64) * inv_m
        g_v = ((2.0 * cfg.vf_coef * inv_m) * dv)[:, :, None]
        np.matmul(c2.transpose(0, 2, 1), g_v, out=G["critic.w3"])
        G["critic.b3"][:] = g_v.sum(axis=(1, 2))[:, None]
        # g_v @ w3.T has an inner dimension of 1: each entry is one rounded product, as numpy's matmul
        # gives it, so the broadcast product is the same number without matmul's slow outer-product path
        e2 = g_v * P["critic.w3"].transpose(0, 2, 1)
        e2 *= _dtanh(c2)
        np.matmul(c1.transpose(0, 2, 1), e2, out=G["critic.w2"])
        np.sum(e2, axis=1, out=G["critic.b2"])
        e1 = e2 @ P["critic.w2"].transpose(0, 2, 1)
        e1 *= _dtanh(c1)
        np.matmul(x.transpose(0, 2, 1), e1, out=G["critic.w1"])
        np.sum(e1, axis=1, out=G["critic.b1"])
        ratio -= 1.0
        approx_kl = (ratio - log_ratio).sum(axis=1).astype(np.float64) * inv_m
        np.abs(ratio, out=ratio)
        clipfrac = np.count_nonzero(ratio > cfg.clip_range, axis=1).astype(np.float64) * inv_m
        return approx_kl, clipfrac, pg_loss, v_loss

    def _adam_step(self, w: _Work) -> None:
        """One Adam step of every run in ``w`` (its own gradient-norm clip and bias corrections)."""
        cfg = self.cfg
        g, tmp, tmp2 = w.grad, w.tmp, w.tmp2
        gnorm = np.sqrt(np.matmul(g[:, None, :], g[:, :, None])[:, 0, 0]).astype(np.float64)
        over = gnorm > cfg.max_grad_norm
        if over.any():
            scale = (cfg.max_grad_norm / (gnorm + 1e-6)).astype(np.float32)
            if over.all():
                g *= scale[:, None]
            else:
                g[over] *= scale[over, None]
        b1, b2 = 0.9, 0.999
        self.adam_t[w.rows] += 1
        ts = [int(t) for t in self.adam_t[w.rows]]
        step = np.array([cfg.learning_rate * math.sqrt(1 - b2**t) / (1 - b1**t) for t in ts], np.float32)[:, None]
        eps = np.array([cfg.adam_eps * math.sqrt(1 - b2**t) for t in ts], np.float32)[:, None]
        w.m *= np.float32(b1)
        np.multiply(g, np.float32(1 - b1), out=tmp)
        w.m += tmp
        w.v *= np.float32(b2)
        np.multiply(g, np.float32(1 - b2), out=tmp)
        tmp *= g
        w.v += tmp
        np.sqrt(w.v, out=tmp)
        tmp += eps
        np.multiply(w.m, step, out=tmp2)
        tmp2 /= tmp
        w.theta -= tmp2

    def update(self, bro: BatchedRollout) -> list[dict]:
        """n_epochs passes of every run over its own rollout, its own permutations; a run whose
        target-KL stop fires is masked out for the rest of the update. Returns the K update logs."""
        cfg, K = self.cfg, self.K
        assert bro.advantages is not None and bro.returns is not None
        B = bro.logp.shape[1] * bro.logp.shape[2]
        need_ref = cfg.kl_beta > 0 and cfg.kl_mode == "loss"
        data = _UpdateData(
            B,
            bro.obs.reshape(K * B, -1),
            bro.actions.reshape(K * B, -1),
            bro.logp.reshape(K * B).astype(np.float32),
            bro.advantages.reshape(K * B).astype(np.float32),
            bro.returns.reshape(K * B).astype(np.float32),
            np.concatenate([ro.flat("mu_ref") for ro in bro.runs]) if need_ref else None,
            # (minibatch, run) tables of the per-minibatch statistics; a run's are rows 0..count-1
            np.zeros((4, cfg.n_epochs * (B // cfg.minibatch_size), K)),
            np.zeros(K, dtype=np.int64),
            np.zeros(K, dtype=np.int64),
            np.zeros(K, dtype=bool),
        )
        self._update_runs(np.arange(K), data)
        logs = []
        for k, (ro, pol) in enumerate(zip(bro.runs, self.policies, strict=True)):
            kl, cf, pg, vl = (data.stats[i, : data.count[k], k].tolist() for i in range(4))
            logs.append(update_log(ro, pol, kl, cf, pg, vl, int(data.epochs[k]), bool(data.stopped[k])))
        return logs

    def _update_runs(self, runs: np.ndarray, d: _UpdateData) -> None:
        """The epoch loop of the runs ``runs`` (ascending), all at once."""
        cfg = self.cfg
        B, mb = d.B, cfg.minibatch_size
        limit = None if cfg.target_kl is None else 1.5 * cfg.target_kl
        step = 0
        for _ in range(cfg.n_epochs):
            rows = runs[~d.stopped[runs]]
            if rows.size == 0:
                break
            # each run's own permutation from its own generator, as flat indices into the stacked rollout
            perms = np.stack([self.rngs[k].permutation(B) for k in rows]) + (rows * B)[:, None]
            w = _Work(self, rows)
            for s in range(0, B - mb + 1, mb):
                idx = perms[:, s : s + mb]
                adv = np.take(d.adv, idx)
                if mb > 1:  # advantage normalisation per minibatch (SB3 / CleanRL), per row
                    adv -= (adv.sum(axis=1) / mb)[:, None]
                    sq = np.matmul(adv[:, None, :], adv[:, :, None])[:, 0, 0].astype(np.float64)
                    adv /= (np.sqrt(sq / mb) + 1e-8).astype(np.float32)[:, None]
                kl, cf, pg, vl = self._grad(
                    w,
                    np.take(d.x, idx, axis=0),
                    np.take(d.a, idx, axis=0),
                    np.take(d.logp, idx),
                    adv,
                    np.take(d.ret, idx),
                    None if d.mu_ref is None else np.take(d.mu_ref, idx, axis=0),
                )
                d.stats[:, step, w.rows] = kl, cf, pg, vl
                d.count[w.rows] += 1
                step += 1
                if limit is not None:
                    stop = kl > limit
                    if stop.any():  # these runs end their update here, without this step
                        d.stopped[w.rows[stop]] = True
                        keep = ~stop
                        w.flush()
                        if not keep.any():
                            break
                        grad = w.grad[keep]
                        w = _Work(self, w.rows[keep])
                        w.grad[:] = grad
                        perms = perms[keep]
                self._adam_step(w)
            w.flush()
            d.epochs[rows] += 1

    # -- loop ---------------------------------------------------------------------------------------
    def learn(
        self,
        total_steps: int,
        progress: bool | Callable[[list[dict]], None] = False,
        checkpoint_dir: str | os.PathLike | None = None,
        checkpoint_every: int = 5,
        desc: str = "batched ppo",
    ) -> list[PPOResult]:
        """Train every run for at least ``total_steps`` more env steps (whole rollouts).
        ``progress``: a tqdm bar if True, or a callback receiving the K logs of each rollout. With
        ``checkpoint_dir`` the state is saved every ``checkpoint_every`` rollouts and at the end."""
        self.target_steps = self.steps + total_steps
        t0 = time.perf_counter() - self.seconds
        bar = None
        if progress is True:
            from tqdm import tqdm

            bar = tqdm(total=total_steps * self.K, desc=desc, unit="step", file=sys.stderr, leave=False)
        while self.steps < self.target_steps:
            bro = self.collect_rollouts()
            logs = self.compute_rewards(bro)
            for log, upd, runlog in zip(logs, self.update(bro), self.logs, strict=True):
                log.update(upd)
                log["steps"] = self.steps
                log["seconds"] = time.perf_counter() - t0
                runlog.append(log)
            self.rollouts += 1
            self.seconds = time.perf_counter() - t0
            done = self.steps >= self.target_steps
            if checkpoint_dir is not None and (done or self.rollouts % max(1, checkpoint_every) == 0):
                self.save(checkpoint_dir)
            if bar is not None:
                bar.update(self.cfg.batch_size * self.K)
                v = [log["mean_velocity"] for log in logs]
                bar.set_postfix({"v_min": f"{min(v):.2f}", "v_max": f"{max(v):.2f}"})
            elif callable(progress):
                progress(logs)
            beat()  # the map running this call (a Ray task's included) sees it alive: compute.beat
        if bar is not None:
            bar.close()
        return self.results()

    def results(self) -> list[PPOResult]:
        """One PPOResult per run: a copy of its policy (normaliser included), steps, seconds, logs."""
        self._bind_rms()
        return [
            PPOResult(pol.copy(), self.steps, self.seconds, list(logs))
            for pol, logs in zip(self.policies, self.logs, strict=True)
        ]

    # -- checkpoints ----------------------------------------------------------------------------------
    def save(self, directory: str | os.PathLike) -> Path:
        """Write the whole state to ``directory/state.npz`` atomically (a temporary file, fsync, os.replace)."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        env = self.env
        arrays: dict[str, np.ndarray] = {
            "theta": self.theta,
            "adam_m": self.adam_m,
            "adam_v": self.adam_v,
            "adam_t": self.adam_t,
            "rms_mean": self.rms_mean,
            "rms_var": self.rms_var,
            "rms_count": self.rms_count,
            "obs": self.obs,
            "env_qpos": env.qpos(),
            "env_qvel": env.qvel(),
            "env_warmstart": env.warmstart(),
            "env_elapsed": env.elapsed,
        }
        refs: list[dict | None] = []
        for k, ref in enumerate(self.refs):
            if ref is None:
                refs.append(None)
                continue
            refs.append(ref.config())
            arrays[f"ref{k}.theta"] = ref.theta
            arrays[f"ref{k}.rms_mean"] = ref.obs_rms.mean
            arrays[f"ref{k}.rms_var"] = ref.obs_rms.var
            arrays[f"ref{k}.rms_count"] = np.array([ref.obs_rms.count])
        if any(r is not None for r in self.rnds):
            arrays["rnd"] = np.frombuffer(self._rnd_state(), dtype=np.uint8)
        meta = {
            "version": STATE_VERSION,
            "task": self.task.name,
            "cfg": asdict(self.cfg),
            "seeds": self.seeds,
            "policy": self.policies[0].config(),
            "refs": refs,
            "steps": self.steps,
            "target_steps": self.target_steps,
            "rollouts": self.rollouts,
            "seconds": self.seconds,
            "rngs": [r.bit_generator.state for r in self.rngs],
            "env_rngs": [r.bit_generator.state for r in env.rngs],
            "logs": self.logs,
        }
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        with atomic_path(d / STATE_FILE, fsync=True) as tmp:
            np.savez(tmp, **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds as allow_pickle
        for stale in temporaries(d / STATE_FILE):  # left by a process killed while writing
            stale.unlink(missing_ok=True)
        return d / STATE_FILE

    def _rnd_state(self) -> bytes:
        import torch

        states = []
        for rnd in self.rnds:
            assert rnd is not None
            states.append(
                {
                    "target": rnd.target.state_dict(),
                    "predictor": rnd.predictor.state_dict(),
                    "opt": rnd.opt.state_dict(),
                    "gen": rnd.gen.get_state(),
                    "obs_mean": torch.from_numpy(rnd.obs_mean),
                    "obs_var": torch.from_numpy(rnd.obs_var),
                    "obs_count": float(rnd.obs_count),
                    "r_var": float(rnd.r_var),
                    "r_count": float(rnd.r_count),
                }
            )
        buf = io.BytesIO()
        torch.save(states, buf)
        return buf.getvalue()

    @staticmethod
    def has_state(directory: str | os.PathLike) -> bool:
        return (Path(directory) / STATE_FILE).is_file()

    @classmethod
    def resume(cls, directory: str | os.PathLike, task: Task, reward_fns: Sequence[RewardFn]) -> PPO:
        """Rebuild a batch saved by ``save``: training goes on exactly as if never stopped. The reward
        functions are code, not state: pass the same ones, in the same order."""
        with np.load(Path(directory) / STATE_FILE, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
        meta = json.loads(arrays["meta"].tobytes().decode())
        if meta["version"] != STATE_VERSION:
            raise ValueError(f"{directory} holds PPO state version {meta['version']}, not {STATE_VERSION}")
        if meta["task"] != task.name:
            raise ValueError(f"{directory} was trained on task {meta['task']}, not {task.name}")
        K = arrays["theta"].shape[0]
        if len(reward_fns) != K:
            raise ValueError(f"{directory} holds {K} runs, {len(reward_fns)} reward functions were given")
        cfg = from_dict(PPOConfig, meta["cfg"])

        def policy(conf: dict, theta: np.ndarray, mean: np.ndarray, var: np.ndarray, count: float) -> ActorCritic:
            pol = ActorCritic(
                conf["obs_dim"],
                conf["act_dim"],
                conf["hidden"],
                norm_obs=conf["norm_obs"],
                obs_clip=conf["obs_clip"],
            )
            pol.theta[:] = theta
            pol.obs_rms.mean, pol.obs_rms.var, pol.obs_rms.count = mean.copy(), var.copy(), float(count)
            return pol

        inits = [
            policy(meta["policy"], arrays["theta"][k], arrays["rms_mean"][k], arrays["rms_var"][k], count)
            for k, count in enumerate(arrays["rms_count"])
        ]
        refs = [
            None
            if conf is None
            else policy(
                conf,
                arrays[f"ref{k}.theta"],
                arrays[f"ref{k}.rms_mean"],
                arrays[f"ref{k}.rms_var"],
                arrays[f"ref{k}.rms_count"][0],
            )
            for k, conf in enumerate(meta["refs"])
        ]
        b = cls(task, reward_fns, cfg, meta["seeds"], inits, refs)
        b.adam_m[:] = arrays["adam_m"]
        b.adam_v[:] = arrays["adam_v"]
        b.adam_t[:] = arrays["adam_t"]
        for rng, st in zip(b.rngs, meta["rngs"], strict=True):
            rng.bit_generator.state = st
        env = b.env
        env.set_states(np.concatenate([arrays["env_qpos"], arrays["env_qvel"], arrays["env_warmstart"]], axis=1))
        env.elapsed[:] = arrays["env_elapsed"]
        for rng, st in zip(env.rngs, meta["env_rngs"], strict=True):
            rng.bit_generator.state = st
        b.obs = arrays["obs"].copy()
        if "rnd" in arrays:
            b._load_rnd(arrays["rnd"].tobytes())
        b.steps, b.target_steps, b.rollouts = meta["steps"], meta["target_steps"], meta["rollouts"]
        b.seconds = meta["seconds"]
        b.logs = meta["logs"]
        return b

    def _load_rnd(self, blob: bytes) -> None:
        import torch

        states = torch.load(io.BytesIO(blob), weights_only=True)
        for rnd, st in zip(self.rnds, states, strict=True):
            assert rnd is not None
            rnd.target.load_state_dict(st["target"])
            rnd.predictor.load_state_dict(st["predictor"])
            rnd.opt.load_state_dict(st["opt"])
            rnd.gen.set_state(st["gen"])
            rnd.obs_mean, rnd.obs_var = st["obs_mean"].numpy().copy(), st["obs_var"].numpy().copy()
            rnd.obs_count, rnd.r_var, rnd.r_count = st["obs_count"], st["r_var"], st["r_count"]


def batch_members(path: Path, members: list) -> list:
    """A batch's members (users, cells), fixed when it began: ``members`` written to ``path`` the first
    time, and what ``path`` holds on every later call, so a batch killed while its members' results were
    being saved resumes with the same runs in the same order (its checkpoint's rows are theirs)."""
    if path.exists():
        return json.loads(path.read_text())
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(members))
    return members


def train(
    task: Task,
    reward_fns: Sequence[RewardFn],
    total_steps: int,
    cfg: PPOConfig = PPOConfig(),
    seeds: Sequence[int] | None = None,
    inits: Sequence[ActorCritic | None] | None = None,
    refs: Sequence[ActorCritic | None] | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    checkpoint_every: int = 5,
    progress: bool | Callable[[list[dict]], None] = False,
    workers: int = 1,
    compute: Compute | None = None,
) -> list[PPOResult]:
    """Train K runs to ``total_steps`` env steps each; with ``checkpoint_dir``, resume from the state
    saved there if there is one (so a killed job is restarted by calling this again) and checkpoint
    every ``checkpoint_every`` rollouts. Returns one PPOResult per run.

    ``workers`` > 1: the runs are split into that many contiguous parts, each trained in its own forked
    process as a batch of its own (both cores of a machine; the physics of a part on one thread). A run's
    numbers do not depend on which runs share its batch, so the results are bit for bit those of
    ``workers=1`` (tests/core/test_ppo_batches.py). Each part checkpoints in ``checkpoint_dir/part-i-of-n``
    and resumes there; the reward functions reach the workers by fork, so they need not pickle. With a remote
    ``compute`` (compute.RayCompute) each part is a Ray task instead (the reward functions then travel pickled,
    and ``checkpoint_dir`` must be a directory every node sees)."""
    K = len(reward_fns)
    n = max(1, min(int(workers), K))
    if n == 1:
        if checkpoint_dir is not None and PPO.has_state(checkpoint_dir):
            b = PPO.resume(checkpoint_dir, task, reward_fns)
        else:
            b = PPO(task, reward_fns, cfg, seeds, inits, refs)
        return b.learn(total_steps - b.steps, progress, checkpoint_dir, checkpoint_every)
    if progress:
        raise ValueError("progress is reported from one process: train with workers=1 to follow it")
    if checkpoint_dir is not None and PPO.has_state(checkpoint_dir):
        raise ValueError(f"{checkpoint_dir} holds a batch trained in one process; resume it with workers=1")
    seeds = list(range(K)) if seeds is None else list(seeds)
    parts = [[int(k) for k in p] for p in np.array_split(np.arange(K), n)]
    job = _Parts(
        task, list(reward_fns), total_steps, replace(cfg, env_threads=1), seeds,
        None if inits is None else list(inits), None if refs is None else list(refs),
        None if checkpoint_dir is None else Path(checkpoint_dir), checkpoint_every, parts,
    )  # fmt: skip
    if compute is not None and compute.remote:
        got = compute.map(_train_part_of, [(job, i) for i in range(n)])
        return [res for part in got for res in part]
    global _FORKED
    _FORKED = job
    try:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(n) as pool:
            got = pool.map(_train_part, range(n))
    finally:
        _FORKED = None
    return [res for part in got for res in part]


@dataclass
class _Parts:
    """What ``train(workers=n)``'s forked processes train: the whole job and its n parts (run indices)."""

    task: Task
    reward_fns: list[RewardFn]
    total_steps: int
    cfg: PPOConfig
    seeds: list[int]
    inits: list[ActorCritic | None] | None
    refs: list[ActorCritic | None] | None
    checkpoint_dir: Path | None
    checkpoint_every: int
    parts: list[list[int]]


_FORKED: _Parts | None = None
"""set by ``train`` just before it forks its workers, which read their part from it."""


def _train_part(i: int) -> list[PPOResult]:
    job = _FORKED
    assert job is not None, "a train() worker runs only in a process forked by train()"
    return _train_part_of(job, i)


def _train_part_of(job: _Parts, i: int) -> list[PPOResult]:
    """Part ``i`` of ``job``, in a process of its own (forked, or a Ray worker)."""
    if "torch" in sys.modules:  # an OpenMP pool the parent started does not survive fork: RND runs on one thread
        sys.modules["torch"].set_num_threads(1)
    rows = job.parts[i]

    def pick(xs: list | None) -> list | None:
        return None if xs is None else [xs[k] for k in rows]

    d = None if job.checkpoint_dir is None else job.checkpoint_dir / f"part-{i}-of-{len(job.parts)}"
    fns = [job.reward_fns[k] for k in rows]
    seeds = [job.seeds[k] for k in rows]
    return train(
        job.task, fns, job.total_steps, job.cfg, seeds, pick(job.inits), pick(job.refs), d, job.checkpoint_every
    )


def train_ppo(
    task: Task,
    reward_fn: RewardFn,
    total_steps: int,
    cfg: PPOConfig = PPOConfig(),
    seed: int = 0,
    init: ActorCritic | None = None,
    ref: ActorCritic | None = None,
    progress: bool | Callable[[dict], None] = False,
    checkpoint_dir: str | os.PathLike | None = None,
) -> PPOResult:
    """One run (a batch of one) from ``init`` (or a fresh policy) on ``reward_fn`` for ``total_steps`` env
    steps; ``progress`` a tqdm bar if True, or a callback receiving each rollout's log."""
    each = (lambda logs: progress(logs[0])) if callable(progress) else progress
    return train(task, [reward_fn], total_steps, cfg, [seed], [init], [ref], checkpoint_dir, progress=each)[0]


def target_speed_reward(target: float, alive_bonus: float = 0.0, energy_target: float | None = None) -> RewardFn:
    """The pool policies' reward: alive_bonus + 1 - |v - c| / max(c, 1), minus |e - e_c| / max(e_c, 1)
    when an ``energy_target`` e_c is given (e = sum(a^2) of the applied action; docs/decisions.md)."""
    scale = max(float(target), 1.0)
    e_scale = max(float(energy_target), 1.0) if energy_target is not None else 1.0

    def reward(obs: np.ndarray, act: np.ndarray, features: np.ndarray) -> np.ndarray:
        r = alive_bonus + 1.0 - np.abs(features[:, 0] - target) / scale
        if energy_target is not None:
            r = r - np.abs(features[:, 1] - energy_target) / e_scale
        return r

    return reward
