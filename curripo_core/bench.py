"""`curripo bench ppo`: our PPO against Stable-Baselines3's on the same task, reward and hyperparameters.

Both learn a target-speed reward (the pool's, target 3 m/s on HalfCheetah) for the same number of
env steps with the paper's PPO hyperparameters and the same minibatch size and target_kl; the
learning check evaluates both final policies in the same fresh stochastic episodes (our VecEnv,
their own observation normalisation) and reports mean forward velocity and G of a user at the
target. The physics limit is the raw ``mj_step`` rate / frame_skip on one core.
"""

from __future__ import annotations

import time
from typing import Any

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

    venv = VecNormalize(
        DummyVecEnv([make(i) for i in range(cfg.n_envs)]),
        norm_obs=True,
        norm_reward=False,
        clip_obs=cfg.obs_clip,
        gamma=cfg.gamma,
    )
    venv.seed(seed)
    model = SB3PPO(
        "MlpPolicy",
        venv,
        learning_rate=cfg.learning_rate,
        n_steps=cfg.n_steps,
        batch_size=cfg.minibatch_size,
        n_epochs=cfg.n_epochs,
        gamma=cfg.gamma,
        gae_lambda=cfg.gae_lambda,
        clip_range=cfg.clip_range,
        ent_coef=cfg.ent_coef,
        vf_coef=cfg.vf_coef,
        max_grad_norm=cfg.max_grad_norm,
        target_kl=cfg.target_kl,
        policy_kwargs=dict(
            net_arch=dict(pi=[cfg.hidden] * 2, vf=[cfg.hidden] * 2),
            activation_fn=torch.nn.Tanh,
            log_std_init=cfg.init_log_std,
        ),
        seed=seed,
        device="cpu",
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    sec = time.perf_counter() - t0
    venv.training = False

    def act(obs):
        a, _ = model.predict(venv.normalize_obs(obs), deterministic=False)
        return np.clip(a, -1, 1)

    metric = _learning_check(task, act, target, episodes, seed + 500)
    return {
        "sps": model.num_timesteps / sec,
        "seconds": sec,
        "steps": int(model.num_timesteps),
        "metric": metric,
        "torch_threads": torch.get_num_threads(),
    }


def _mean_metric(runs: list[dict]) -> dict:
    """Mean over seeds of each metric, plus the across-seed std of mean velocity and G."""
    keys = runs[0]["metric"].keys()
    out: dict[str, Any] = {k: float(np.mean([r["metric"][k] for r in runs])) for k in keys}
    for k in ("mean_velocity", "G_target"):
        out[k + "_seed_std"] = float(np.std([r["metric"][k] for r in runs]))
    out["per_seed_velocity"] = [round(r["metric"]["mean_velocity"], 3) for r in runs]
    return out


def bench_ppo(
    task: Task,
    steps: int = 200_000,
    minibatch_size: int = 64,
    target: float = 3.0,
    seed: int = 0,
    episodes: int = 10,
    sb3: bool = True,
    seeds: int = 3,
) -> dict:
    """Both peers, ``seeds`` training seeds each, interleaved so machine load hits both alike."""
    cfg = PPOConfig(minibatch_size=minibatch_size)
    ours, peer = [], []
    for s in range(seed, seed + seeds):
        ours.append(bench_ours(task, steps, cfg, target, s, episodes))
        if sb3:
            peer.append(bench_sb3(task, steps, cfg, target, s, episodes))
    ours_sps = sum(r["steps"] for r in ours) / sum(r["seconds"] for r in ours)
    out = {
        "task": task.name,
        "steps": steps,
        "seeds": seeds,
        "minibatch_size": minibatch_size,
        "target_kl": cfg.target_kl,
        "target_speed": target,
        "ours_sps": round(ours_sps, 1),
        "ours_metric": _mean_metric(ours),
    }
    if sb3:
        sb3_sps = sum(r["steps"] for r in peer) / sum(r["seconds"] for r in peer)
        out.update(
            sb3_sps=round(sb3_sps, 1),
            sb3_metric=_mean_metric(peer),
            ratio=round(ours_sps / sb3_sps, 2),
            sb3_torch_threads=peer[0]["torch_threads"],
        )
    else:
        out.update(sb3_sps=None, sb3_metric=None, ratio=None)
    out["physics_limit_sps"] = round(physics_rate(task), 1)
    return out


def bench_kl(
    task: Task,
    data_dir=None,
    profile: str = "paper",
    n_users: int = 12,
    seed: int = 0,
    steps: int = 400_000,
    betas: tuple[float, ...] = (0.0, 0.01, 0.1, 1.0),
    episodes: int = 10,
    progress=None,
) -> dict:
    """Does the KL penalty of Eq. (stage) restrain a stage? Both forms, several beta, one warm start.

    A policy is trained from scratch on the z-scored reward model of the user nearest 2 m/s (a
    stage budget); then a stage toward the user nearest 3 m/s starts from it with each
    (kl_mode, beta). Reported per run: mean KL(pi || pi_ref) over the stage's last 5 rollouts and at
    its peak, G of both users after the stage, and mean velocity.
    """
    from .metrics import evaluate_policy
    from .pipeline import fit_population_bank
    from .reward_bank import load_bank, user_reward

    summary = fit_population_bank(task.name, n_users, "oracle", seed, profile, data_dir, progress=progress)
    bank, stats, meta = load_bank(summary["path"])
    if stats is None:
        raise ValueError(f"{summary['path']} holds no bank stats: the z-scored rewards need them")
    pop = Population.from_dict(meta["population"])
    v = pop.targets[:, 0]
    ua, ub = int(np.argmin(np.abs(v - 2.0))), int(np.argmin(np.abs(v - 3.0)))
    pair = pop.select([ua, ub])
    base = train_ppo(task, user_reward(bank, stats, ua), steps, PPOConfig(), seed=seed).policy
    G0, se0, info0 = evaluate_policy(task, base, pair, episodes, seed=seed + 7)
    runs = []
    for mode in ("logratio", "loss"):
        for beta in betas:
            if beta == 0.0 and mode == "loss":
                continue  # beta = 0 is the same run in both forms
            cfg = PPOConfig(kl_beta=beta, kl_mode=mode)
            res = train_ppo(task, user_reward(bank, stats, ub), steps, cfg, seed=seed + 1, init=base, ref=base)
            G, se, info = evaluate_policy(task, res.policy, pair, episodes, seed=seed + 7)
            kls = [log["kl_ref"] for log in res.logs]
            runs.append(
                {
                    "kl_mode": mode if beta > 0 else "none",
                    "beta": beta,
                    "kl_last": float(np.mean(kls[-5:])),
                    "kl_max": float(np.max(kls)),
                    "G_start_user": float(G[0]),
                    "G_stage_user": float(G[1]),
                    "G_se": [float(se[0]), float(se[1])],
                    "mean_velocity": info["mean_velocity"],
                    "approx_kl": float(np.mean([log["approx_kl"] for log in res.logs])),
                }
            )
            if progress:
                progress(len(runs) / (2 * len(betas) - 1), f"{mode} beta={beta}: KL {runs[-1]['kl_last']:.3f}")
    return {
        "task": task.name,
        "steps": steps,
        "start_user_target": float(v[ua]),
        "stage_user_target": float(v[ub]),
        "start": {"G_start_user": float(G0[0]), "G_stage_user": float(G0[1]), "mean_velocity": info0["mean_velocity"]},
        "runs": runs,
    }


def bench_batched_ppo(
    task: Task,
    runs: int = 12,
    steps: int = 40_000,
    target: float = 3.0,
    seed: int = 0,
    cfg: PPOConfig | None = None,
    physics_seconds: float = 3.0,
    workers: int = 2,
) -> dict:
    """`curripo bench ppo --users K`: K PPO runs trained one after another (batches of one) against the same
    K runs in one ``PPO`` of K runs, in this process, same config, seeds and reward functions (target speeds spread over
    0.5..1.5 x ``target``), ``steps`` env steps per run. Reports env-steps/s of both (wall clock, and per
    CPU-second, which a busy machine disturbs less), their ratio, whether the K policies came out
    bit-identical (they should), and the one-core physics limit on the same cores: a VecEnv of n_envs
    envs stepped with random actions on one thread, measured before and after the two. A third peer trains
    the same K runs split over ``workers`` forked processes (``ppo.train(workers=...)``, bit-identical too),
    measured against the two-thread physics limit: the batch's own K * n_envs envs stepped with random
    actions on ``workers`` threads (mj_step releases the GIL), before and after. JSON-ready."""
    import os

    from .ppo import PPO, train
    from .vecenv import VecEnv

    cfg = cfg or PPOConfig()
    alive = 1.0 if task.env.terminates else 0.0
    targets = [float(t) for t in np.linspace(0.5 * target, 1.5 * target, runs)]
    seeds = [seed + k for k in range(runs)]

    def physics_limit(n_envs: int = 0, threads: int = 1) -> float:
        n_envs = n_envs or cfg.n_envs
        env = VecEnv(task, n_envs, seed=seed, threads=threads)
        env.reset()
        acts = np.random.default_rng(seed).uniform(-1, 1, size=(64, n_envs, env.act_dim))
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < physics_seconds:
            for a in acts:
                env.step(a)
            n += len(acts) * n_envs
        return n / (time.perf_counter() - t0)

    def cpu() -> float:  # this process and its reaped children (train(workers=...)'s processes)
        import resource

        ch = resource.getrusage(resource.RUSAGE_CHILDREN)
        return time.process_time() + ch.ru_utime + ch.ru_stime

    def timed(fn) -> tuple[Any, float, float]:
        t0, c0 = time.perf_counter(), cpu()
        out = fn()
        return out, time.perf_counter() - t0, cpu() - c0

    def sequential() -> list:
        return [PPO(task, [target_speed_reward(t, alive)], cfg, [s]).learn(steps)[0] for t, s in zip(targets, seeds)]

    def batched() -> list:
        return PPO(task, [target_speed_reward(t, alive) for t in targets], cfg, seeds).learn(steps)

    def processes() -> list:
        fns = [target_speed_reward(t, alive) for t in targets]
        return train(task, fns, steps, cfg, seeds, workers=workers)

    wide = runs * cfg.n_envs
    phys_before = physics_limit()
    phys2_before = physics_limit(wide, workers)
    seq, seq_wall, seq_cpu = timed(sequential)
    bat, bat_wall, bat_cpu = timed(batched)
    par, par_wall, par_cpu = timed(processes)
    phys_after = physics_limit()
    phys2_after = physics_limit(wide, workers)
    total = sum(r.steps for r in seq)
    assert total == sum(r.steps for r in bat) == sum(r.steps for r in par)
    phys2 = (phys2_before + phys2_after) / 2
    return {
        "task": task.name,
        "runs": runs,
        "steps_per_run": seq[0].steps,
        "total_steps": total,
        "n_envs": cfg.n_envs,
        "n_steps": cfg.n_steps,
        "minibatch_size": cfg.minibatch_size,
        "env_threads": cfg.env_threads,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "sequential_sps": round(total / seq_wall, 1),
        "batched_sps": round(total / bat_wall, 1),
        "ratio": round(seq_wall / bat_wall, 2),
        "sequential_seconds": round(seq_wall, 2),
        "batched_seconds": round(bat_wall, 2),
        "sequential_cpu_sps": round(total / seq_cpu, 1),
        "batched_cpu_sps": round(total / bat_cpu, 1),
        "cpu_ratio": round(seq_cpu / bat_cpu, 2),
        "identical_policies": all(
            np.array_equal(a.policy.theta, b.policy.theta) for a, b in zip(seq, bat, strict=True)
        ),
        "workers": workers,
        "processes_sps": round(total / par_wall, 1),
        "processes_seconds": round(par_wall, 2),
        "processes_cpu_sps": round(total / par_cpu, 1),
        "processes_over_batched": round(bat_wall / par_wall, 2),
        "identical_policies_processes": all(
            np.array_equal(a.policy.theta, b.policy.theta) for a, b in zip(seq, par, strict=True)
        ),
        "physics_limit_threads_sps": round(phys2, 1),
        "physics_limit_threads_sps_before_after": [round(phys2_before, 1), round(phys2_after, 1)],
        "batched_of_threads_limit": round(total / bat_wall / phys2, 3),
        "processes_of_threads_limit": round(total / par_wall / phys2, 3),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "physics_limit_sps": round((phys_before + phys_after) / 2, 1),
        "physics_limit_sps_before_after": [round(phys_before, 1), round(phys_after, 1)],
        "mj_step_limit_sps": round(physics_rate(task), 1),
    }
