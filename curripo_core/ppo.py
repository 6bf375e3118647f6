"""One PPO for every method of the paper: collect_rollouts() + update(), numpy hot loop.

The reward is a function of a batch of transitions, ``reward_fn(obs, act, features) -> (B,)``
(a user's z-scored reward model, or the pool's target-speed reward); it is called once per rollout
on all n_envs * n_steps transitions, so a reward model scores them in one batched call.

Optional KL to a frozen reference policy (Eq. stage), in one of two forms (docs/decisions.md):

* ``kl_mode='logratio'`` (default): r_t <- r_t - beta * (log pi(a_t|s_t) - log pi_ref(a_t|s_t)),
  the RLHF form. Its expectation under pi is beta * KL(pi || pi_ref), and because it depends on the
  sampled action the policy gradient carries it toward pi_ref. (Subtracting the *analytic* per-state
  KL from the reward does not: it is constant in a_t, so PPO sees no gradient toward pi_ref; a pilot
  here saw 6-30 nats/step of drift with it.)
* ``kl_mode='loss'``: beta * mean_t KL(pi(.|s_t) || pi_ref(.|s_t)) added to the PPO loss, with its
  exact analytic gradient.

PPO health: approx_kl (the k3 estimator (r - 1) - log r), clipfrac and explained variance are logged
per rollout; with ``target_kl`` the epoch loop stops at the first minibatch whose approx_kl exceeds
1.5 * target_kl (SB3's rule, stable-baselines3 PR #356).

``terminated`` and ``truncated`` stay apart: on truncation the reward is bootstrapped with
gamma * V(final_obs) (SB3 issue #633) and GAE stops at every episode end.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .config import PPOConfig
from .policy import ActorCritic, flat_views, gaussian_kl, gaussian_log_prob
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


class RND:
    """Random network distillation bonus (Burda et al. 2018), predictor trained online (torch)."""

    def __init__(self, obs_dim: int, hidden: int, features: int, lr: float, seed: int):
        import torch

        self.torch = torch
        g = torch.Generator().manual_seed(seed)

        def mlp():
            net = torch.nn.Sequential(
                torch.nn.Linear(obs_dim, hidden),
                torch.nn.LeakyReLU(),
                torch.nn.Linear(hidden, hidden),
                torch.nn.LeakyReLU(),
                torch.nn.Linear(hidden, features),
            )
            with torch.no_grad():
                for prm in net.parameters():
                    prm.copy_((torch.rand(prm.shape, generator=g) * 2 - 1) / math.sqrt(max(1, prm.shape[-1])))
            return net

        self.target, self.predictor = mlp(), mlp()
        for prm in self.target.parameters():
            prm.requires_grad_(False)
        self.opt = torch.optim.Adam(self.predictor.parameters(), lr=lr)
        self.gen = g
        self.obs_mean = np.zeros(obs_dim)
        self.obs_var = np.ones(obs_dim)
        self.obs_count = 1e-4
        self.r_var, self.r_count = 1.0, 1e-4

    def _norm(self, obs: np.ndarray):
        z = np.clip((obs - self.obs_mean) / np.sqrt(self.obs_var + 1e-8), -5, 5)
        return self.torch.as_tensor(z, dtype=self.torch.float32)

    def prediction_error(self, obs: np.ndarray) -> np.ndarray:
        """Squared predictor error per observation under the current statistics (no updates)."""
        with self.torch.no_grad():
            x = self._norm(obs)
            return ((self.predictor(x) - self.target(x)) ** 2).mean(-1).numpy().astype(np.float64)

    def bonus(self, next_obs: np.ndarray) -> np.ndarray:
        """Intrinsic reward per transition, divided by its running std; updates the statistics."""
        bm, bv, bc = next_obs.mean(0), next_obs.var(0), next_obs.shape[0]
        tot = self.obs_count + bc
        delta = bm - self.obs_mean
        self.obs_mean = self.obs_mean + delta * bc / tot
        self.obs_var = (self.obs_var * self.obs_count + bv * bc + delta**2 * self.obs_count * bc / tot) / tot
        self.obs_count = tot
        err = self.prediction_error(next_obs)
        n = err.shape[0]
        tot = self.r_count + n
        self.r_var = (self.r_var * self.r_count + err.var() * n + err.mean() ** 2 * self.r_count * n / tot) / tot
        self.r_count = tot
        return err / math.sqrt(self.r_var + 1e-8)

    def train(self, next_obs: np.ndarray, minibatch: int = 256) -> float:
        """One pass of the predictor over the rollout's next observations."""
        x = self._norm(next_obs)
        perm = self.torch.randperm(x.shape[0], generator=self.gen)
        losses = []
        for s in range(0, x.shape[0], minibatch):
            xb = x[perm[s : s + minibatch]]
            loss = ((self.predictor(xb) - self.target(xb)) ** 2).mean()
            self.opt.zero_grad()
            loss.backward()
            self.opt.step()
            losses.append(float(loss.detach()))
        return float(np.mean(losses))


def shape_rewards(
    cfg: PPOConfig, reward_fn: RewardFn, policy: ActorCritic, ref: ActorCritic | None, rnd: RND | None, ro: Rollout
) -> dict:
    """The rollout's rewards before GAE: task reward, KL log-ratio to ``ref``, RND bonus and the truncation
    bootstrap, into ``ro.extrinsic`` / ``ro.mu_ref`` / ``ro.rewards``. Returns the KL / RND log entries.
    One run's part of ``PPO.compute_rewards`` (also used per run by ``batched_ppo.BatchedPPO``)."""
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


class PPO:
    """PPO on a batched VecEnv. ``learn(total_steps)`` alternates collect_rollouts() and update()."""

    def __init__(
        self,
        task: Task,
        reward_fn: RewardFn,
        cfg: PPOConfig = PPOConfig(),
        seed: int = 0,
        init: ActorCritic | None = None,
        ref: ActorCritic | None = None,
    ):
        self.task, self.reward_fn, self.cfg, self.seed = task, reward_fn, cfg, seed
        self.env = VecEnv(task, cfg.n_envs, seed=seed * 1000 + 1, threads=cfg.env_threads)
        if init is None:
            self.policy = ActorCritic(
                self.env.obs_dim,
                self.env.act_dim,
                cfg.hidden,
                seed=seed,
                init_log_std=cfg.init_log_std,
                norm_obs=cfg.norm_obs,
                obs_clip=cfg.obs_clip,
            )
        else:
            if (init.obs_dim, init.act_dim) != (self.env.obs_dim, self.env.act_dim):
                raise ValueError(
                    f"warm-start policy is for obs/act {init.obs_dim}/{init.act_dim}, "
                    f"task {task.name} has {self.env.obs_dim}/{self.env.act_dim}"
                )
            self.policy = init.copy()
        if cfg.kl_beta > 0 and ref is None:
            ref = self.policy.copy()  # Eq. stage: the stage's own start, frozen
        self.ref = ref.copy() if ref is not None else None
        self.rng = np.random.default_rng(seed)
        self.rnd = (
            RND(self.env.obs_dim, cfg.rnd_hidden, cfg.rnd_features, cfg.rnd_lr, seed) if cfg.rnd_coef > 0 else None
        )
        n = self.policy.n_params
        self.grad = np.zeros(n, dtype=np.float32)
        self.g = flat_views(self.grad, self.policy.layout)
        self.adam_m = np.zeros(n, dtype=np.float32)
        self.adam_v = np.zeros(n, dtype=np.float32)
        self.adam_t = 0
        self.obs = self.env.reset()
        self.steps = 0
        self.logs: list[dict] = []

    # -- collection -----------------------------------------------------------------------------
    def collect_rollouts(self) -> Rollout:
        cfg, pol, env = self.cfg, self.policy, self.env
        T, n, D, A = cfg.n_steps, cfg.n_envs, env.obs_dim, env.act_dim
        f32 = np.float32
        obs_raw = np.empty((T, n, D))
        next_raw = np.empty((T, n, D))
        obs_n = np.empty((T, n, D), f32)
        acts = np.empty((T, n, A), f32)
        applied = np.empty((T, n, A), f32)
        mus = np.empty((T, n, A), f32)
        logps = np.empty((T, n))
        values = np.empty((T, n))
        feats = np.empty((T, n, 3))
        term = np.empty((T, n), bool)
        trunc = np.empty((T, n), bool)
        trunc_v = np.zeros((T, n))
        std = np.exp(pol.log_std)
        obs = self.obs
        for t in range(T):
            if pol.norm_obs:
                pol.obs_rms.update(obs)
            x = pol.normalize(obs)
            mu = pol.actor(x).mu
            eps = self.rng.standard_normal(mu.shape).astype(f32)
            a = mu + std * eps
            a_env = np.clip(a, -1.0, 1.0)
            out = env.step(a_env)
            obs_raw[t], obs_n[t], acts[t], applied[t], mus[t] = obs, x, a, a_env, mu
            logps[t] = -0.5 * np.sum(eps * eps, axis=1) - np.sum(pol.log_std) - 0.5 * math.log(2 * math.pi) * A
            values[t] = pol.value(x)
            feats[t], term[t], trunc[t] = out.features, out.terminated, out.truncated
            next_raw[t] = out.final_obs
            if out.truncated.any():
                idx = np.flatnonzero(out.truncated)
                trunc_v[t, idx] = pol.value(pol.normalize(out.final_obs[idx]))
            obs = out.obs
        self.obs = obs
        last_value = pol.value(pol.normalize(obs))
        self.steps += T * n
        return Rollout(
            obs_raw, obs_n, acts, applied, logps, values, mus, feats, term, trunc, trunc_v, next_raw, last_value
        )

    def compute_rewards(self, ro: Rollout) -> dict:
        """Rewards (task reward, KL log-ratio, RND), truncation bootstrap, GAE. Returns log entries."""
        cfg = self.cfg
        log = shape_rewards(cfg, self.reward_fn, self.policy, self.ref, self.rnd, ro)
        assert ro.rewards is not None
        dones = (ro.terminated | ro.truncated).astype(np.float64)
        ro.advantages, ro.returns = compute_gae(ro.rewards, ro.values, dones, ro.last_value, cfg.gamma, cfg.gae_lambda)
        log.update(rollout_log(ro))
        return log

    # -- update ------------------------------------------------------------------------------------
    def _grad(self, x, a, old_logp, adv, ret, mu_ref) -> tuple[float, float, float, float]:
        """Analytic gradient of the PPO loss on one minibatch into self.grad.

        loss = -mean(min(r A, clip(r) A)) + vf_coef mean((V - R)^2) - ent_coef H
               [+ kl_beta mean KL(pi || pi_ref) if kl_mode == 'loss'].
        Returns (approx_kl, clipfrac, pg_loss, v_loss) for logging.
        """
        cfg, p, g = self.cfg, self.policy.p, self.g
        m = x.shape[0]
        log_std = p["log_std"]
        inv_std = np.exp(-log_std)
        ao = self.policy.actor(x)
        mu, h1, h2 = ao.mu, ao.h1, ao.h2
        z = (a - mu) * inv_std
        new_logp = -0.5 * np.sum(z * z, axis=1) - np.sum(log_std) - 0.5 * math.log(2 * math.pi) * mu.shape[1]
        log_ratio = new_logp - old_logp
        ratio = np.exp(log_ratio)
        s1 = ratio * adv
        s2 = np.clip(ratio, 1 - cfg.clip_range, 1 + cfg.clip_range) * adv
        inv_m = 1.0 / m
        pg_loss = -float(np.minimum(s1, s2).sum()) * inv_m
        # d loss / d new_logp: only where the unclipped term is the minimum
        g_logp = np.where(s1 <= s2, -s1 / m, 0.0).astype(np.float32)
        g_mu = g_logp[:, None] * z * inv_std
        g["log_std"][:] = np.sum(g_logp[:, None] * (z * z - 1.0), axis=0) - cfg.ent_coef
        if cfg.kl_beta > 0 and cfg.kl_mode == "loss":
            assert self.ref is not None  # kl_beta > 0 requires a reference (checked in __init__)
            ref_inv_var = np.exp(-2 * self.ref.log_std)
            g_mu += (cfg.kl_beta / m) * (mu - mu_ref) * ref_inv_var
            g["log_std"][:] += cfg.kl_beta * (np.exp(2 * log_std) * ref_inv_var - 1.0)
        # actor backward
        np.matmul(h2.T, g_mu, out=g["actor.w3"])
        g["actor.b3"][:] = g_mu.sum(0)
        d2 = (g_mu @ p["actor.w3"].T) * (1 - h2 * h2)
        np.matmul(h1.T, d2, out=g["actor.w2"])
        g["actor.b2"][:] = d2.sum(0)
        d1 = (d2 @ p["actor.w2"].T) * (1 - h1 * h1)
        np.matmul(x.T, d1, out=g["actor.w1"])
        g["actor.b1"][:] = d1.sum(0)
        # critic backward: vf_coef * mean((v - R)^2)
        v, c1, c2 = self.policy.critic_hidden(x)
        dv = v - ret
        v_loss = float(np.dot(dv, dv)) * inv_m
        g_v = ((2.0 * cfg.vf_coef * inv_m) * dv)[:, None]
        np.matmul(c2.T, g_v, out=g["critic.w3"])
        g["critic.b3"][:] = g_v.sum()
        e2 = (g_v @ p["critic.w3"].T) * (1 - c2 * c2)
        np.matmul(c1.T, e2, out=g["critic.w2"])
        g["critic.b2"][:] = e2.sum(0)
        e1 = (e2 @ p["critic.w2"].T) * (1 - c1 * c1)
        np.matmul(x.T, e1, out=g["critic.w1"])
        g["critic.b1"][:] = e1.sum(0)
        approx_kl = float(((ratio - 1.0) - log_ratio).sum()) * inv_m
        clipfrac = float(np.count_nonzero(np.abs(ratio - 1.0) > cfg.clip_range)) * inv_m
        return approx_kl, clipfrac, pg_loss, v_loss

    def _adam_step(self) -> None:
        cfg = self.cfg
        gnorm = float(np.sqrt(np.dot(self.grad, self.grad)))
        if gnorm > cfg.max_grad_norm:
            self.grad *= cfg.max_grad_norm / (gnorm + 1e-6)
        b1, b2 = 0.9, 0.999
        self.adam_t += 1
        self.adam_m *= b1
        self.adam_m += (1 - b1) * self.grad
        self.adam_v *= b2
        self.adam_v += (1 - b2) * self.grad * self.grad
        step = cfg.learning_rate * math.sqrt(1 - b2**self.adam_t) / (1 - b1**self.adam_t)
        self.policy.theta -= step * self.adam_m / (np.sqrt(self.adam_v) + cfg.adam_eps * math.sqrt(1 - b2**self.adam_t))

    def update(self, ro: Rollout) -> dict:
        cfg = self.cfg
        x_all = ro.flat("obs")
        a_all = ro.flat("actions")
        logp_all = ro.flat("logp").astype(np.float32)
        adv_all = ro.flat("advantages").astype(np.float32)
        ret_all = ro.flat("returns").astype(np.float32)
        mu_ref_all = ro.flat("mu_ref") if ro.mu_ref is not None else None
        B, mb = x_all.shape[0], cfg.minibatch_size
        kls, clips, pgs, vls = [], [], [], []
        stop = False
        epochs = 0
        for _ in range(cfg.n_epochs):
            perm = self.rng.permutation(B)
            for s in range(0, B - mb + 1, mb):
                idx = perm[s : s + mb]
                adv = adv_all[idx]
                if mb > 1:  # advantage normalisation per minibatch (SB3 / CleanRL)
                    adv = adv - adv.sum() / mb
                    adv = adv / (math.sqrt(float(np.dot(adv, adv)) / mb) + 1e-8)
                kl, cf, pg, vl = self._grad(
                    x_all[idx],
                    a_all[idx],
                    logp_all[idx],
                    adv,
                    ret_all[idx],
                    None if mu_ref_all is None else mu_ref_all[idx],
                )
                kls.append(kl)
                clips.append(cf)
                pgs.append(pg)
                vls.append(vl)
                if cfg.target_kl is not None and kl > 1.5 * cfg.target_kl:
                    stop = True
                    break
                self._adam_step()
            epochs += 1
            if stop:
                break
        return update_log(ro, self.policy, kls, clips, pgs, vls, epochs, stop)

    # -- loop ---------------------------------------------------------------------------------------
    def learn(self, total_steps: int, progress: bool | Callable[[dict], None] = False, desc: str = "ppo") -> PPOResult:
        """Train for at least ``total_steps`` env steps (whole rollouts). ``progress``: a tqdm bar
        on stderr if True, or a callback receiving each rollout's log."""
        t0 = time.perf_counter()
        bar = None
        if progress is True:
            from tqdm import tqdm

            bar = tqdm(total=total_steps, desc=desc, unit="step", file=sys.stderr, leave=False)
        target = self.steps + total_steps
        while self.steps < target:
            ro = self.collect_rollouts()
            log = self.compute_rewards(ro)
            log.update(self.update(ro))
            log["steps"] = self.steps
            log["seconds"] = time.perf_counter() - t0
            self.logs.append(log)
            if bar is not None:
                bar.update(self.cfg.batch_size)
                post = {
                    "v": f"{log['mean_velocity']:.2f}",
                    "r": f"{log['mean_reward']:.2f}",
                    "akl": f"{log['approx_kl']:.3f}",
                    "clip": f"{log['clipfrac']:.2f}",
                    "ev": f"{log['explained_variance']:.2f}",
                }
                if "kl_ref" in log:
                    post["kl_ref"] = f"{log['kl_ref']:.3f}"
                bar.set_postfix(post)
            elif callable(progress):
                progress(log)
        if bar is not None:
            bar.close()
        return PPOResult(self.policy, self.steps, time.perf_counter() - t0, self.logs)


def train_ppo(
    task: Task,
    reward_fn: RewardFn,
    total_steps: int,
    cfg: PPOConfig = PPOConfig(),
    seed: int = 0,
    init: ActorCritic | None = None,
    ref: ActorCritic | None = None,
    progress: bool | Callable[[dict], None] = False,
) -> PPOResult:
    """Run PPO from ``init`` (or a fresh policy) on ``reward_fn`` for ``total_steps`` env steps."""
    return PPO(task, reward_fn, cfg, seed, init, ref).learn(total_steps, progress)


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
