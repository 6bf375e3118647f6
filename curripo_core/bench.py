"""`curripo bench ppo`: our PPO against Stable-Baselines3's on the same task, reward and hyperparameters.

Both learn a target-speed reward (the pool's, target 3 m/s on HalfCheetah) for the same number of
env steps with the paper's PPO hyperparameters and the same minibatch size and target_kl; the
learning check evaluates both final policies in the same fresh stochastic episodes (our VecEnv,
their own observation normalisation) and reports mean forward velocity and G of a user at the
target. The physics limit is the raw ``mj_step`` rate / frame_skip on one core.
"""

from __future__ import annotations

import time

import numpy as np

from .config import PPOConfig
from .metrics import rollout_episodes, satisfaction
from .ppo import target_speed_reward, train_ppo
from .tasks import Task
from .users import Population
from .vecenv import physics_rate


def _learning_check(task: Task, act_fn, target: float, episodes: int, seed: int) -> dict:
    feats, alive = rollout_episodes(task, act_fn, episodes, 1000, seed)
    # G of a 1-D velocity user at the target (the task's velocity tolerance)
    pop = Population(np.array([[target]]), np.array([[task.eta[0]]]), np.array([task.bandwidth]), task.name)
    feats = feats[..., :1]
    G, se = satisfaction(pop, feats, alive)
    return {"mean_velocity": float(feats[..., 0][alive].mean()), "G_target": float(G[0]), "G_se": float(se[0])}


def bench_ours(task: Task, steps: int, cfg: PPOConfig, target: float, seed: int, episodes: int) -> dict:
    alive = 1.0 if task.env.terminates else 0.0
    t0 = time.perf_counter()
    res = train_ppo(task, target_speed_reward(target, alive), steps, cfg, seed=seed)
    sec = time.perf_counter() - t0
    rng = np.random.default_rng(seed + 1)
    metric = _learning_check(task, lambda o: res.policy.act(o, rng), target, episodes, seed + 500)
    logs = res.logs
    metric.update(
        approx_kl=float(np.mean([x["approx_kl"] for x in logs])),
        clipfrac=float(np.mean([x["clipfrac"] for x in logs])),
        explained_variance=float(logs[-1]["explained_variance"]),
        grad_steps_per_rollout=float(np.mean([x["grad_steps"] for x in logs])),
    )
    return {"sps": res.steps / sec, "seconds": sec, "steps": res.steps, "metric": metric}


def bench_sb3(task: Task, steps: int, cfg: PPOConfig, target: float, seed: int, episodes: int) -> dict:
    """SB3 PPO, same hyperparameters; raises ImportError if the bench extra is not installed."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO as SB3PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    reward = target_speed_reward(target, 1.0 if task.env.terminates else 0.0)

    class TargetSpeed(gym.Wrapper):
        def step(self, action):
            obs, _, term, trunc, info = self.env.step(action)
            feats = np.array([[info["x_velocity"], 0.0, 0.0]])
            return obs, float(reward(None, None, feats)[0]), term, trunc, info

    def make(i):
        return lambda: TargetSpeed(gym.make(task.env.env_id))

    venv = VecNormalize(DummyVecEnv([make(i) for i in range(cfg.n_envs)]), norm_obs=True, norm_reward=False,
                        clip_obs=cfg.obs_clip, gamma=cfg.gamma)  # fmt: skip
    venv.seed(seed)
    model = SB3PPO(
        "MlpPolicy", venv, learning_rate=cfg.learning_rate, n_steps=cfg.n_steps, batch_size=cfg.minibatch_size,
        n_epochs=cfg.n_epochs, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range,
        ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm, target_kl=cfg.target_kl,
        policy_kwargs=dict(net_arch=dict(pi=[cfg.hidden] * 2, vf=[cfg.hidden] * 2), activation_fn=torch.nn.Tanh,
                           log_std_init=cfg.init_log_std),
        seed=seed, device="cpu", verbose=0,
    )  # fmt: skip
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    sec = time.perf_counter() - t0
    venv.training = False

    def act(obs):
        a, _ = model.predict(venv.normalize_obs(obs), deterministic=False)
        return np.clip(a, -1, 1)

    metric = _learning_check(task, act, target, episodes, seed + 500)
    return {"sps": model.num_timesteps / sec, "seconds": sec, "steps": int(model.num_timesteps), "metric": metric,
            "torch_threads": torch.get_num_threads()}  # fmt: skip


def bench_ppo(task: Task, steps: int = 200_000, minibatch_size: int = 64, target: float = 3.0, seed: int = 0,
              episodes: int = 10, sb3: bool = True) -> dict:  # fmt: skip
    cfg = PPOConfig(minibatch_size=minibatch_size)
    ours = bench_ours(task, steps, cfg, target, seed, episodes)
    out = {
        "task": task.name, "steps": steps, "minibatch_size": minibatch_size, "target_kl": cfg.target_kl,
        "ours_sps": round(ours["sps"], 1), "ours_metric": ours["metric"],
    }  # fmt: skip
    if sb3:
        peer = bench_sb3(task, steps, cfg, target, seed, episodes)
        out.update(sb3_sps=round(peer["sps"], 1), sb3_metric=peer["metric"], ratio=round(ours["sps"] / peer["sps"], 2),
                   sb3_torch_threads=peer["torch_threads"])  # fmt: skip
    else:
        out.update(sb3_sps=None, sb3_metric=None, ratio=None)
    out["physics_limit_sps"] = round(physics_rate(task), 1)
    return out
