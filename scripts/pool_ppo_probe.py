"""How fast (and with how much effort) one PPO setting drives HalfCheetah: the probe behind the pool's PPO
choice (docs/decisions.md, Pool) and the std measurement in docs/results.md.

    python scripts/pool_ppo_probe.py VARIANT STEPS [TASK]

VARIANT: v (r = v, shared PPO), v_zoo (r = v, pool PPO), band5 (pool reward, target 6.5, shared PPO),
bzC (pool reward at target C, pool PPO), beC_E (pool reward at speed C plus the effort term at energy E,
pool PPO), zsS (pool reward at 6.5, pool PPO with init log-std -S).
Every 200K steps it prints the rollout velocity and, over 8,000 fresh stochastic steps, the median and
max segment velocity, the policy's std and the median segment energy. Seed 1, one env thread.
"""

import sys
import time

import numpy as np

from curripo_core.config import PPOConfig
from curripo_core.pool import collect_segments
from curripo_core.ppo import PPO, target_speed_reward
from curripo_core.tasks import get_task

variant, steps = sys.argv[1], int(sys.argv[2])
task = get_task(sys.argv[3] if len(sys.argv) > 3 else "hc-2d")
kw = dict(env_threads=1)
if variant == "band5":
    rf = target_speed_reward(6.5)
elif variant.startswith("zs"):
    ls = -float(variant[2:])
    rf = target_speed_reward(6.5)
    kw.update(init_log_std=ls, gamma=0.98, gae_lambda=0.92, clip_range=0.1, learning_rate=1e-4, n_epochs=20)
elif variant.startswith("bz"):
    c = float(variant[2:])
    rf = target_speed_reward(c, alive_bonus=1.0 if task.env.terminates else 0.0)
    kw.update(init_log_std=-2.0, gamma=0.98, gae_lambda=0.92, clip_range=0.1, learning_rate=1e-4, n_epochs=20)
elif variant.startswith("be"):
    c, e = (float(x) for x in variant[2:].split("_"))
    rf = target_speed_reward(c, energy_target=e)
    kw.update(init_log_std=-2.0, gamma=0.98, gae_lambda=0.92, clip_range=0.1, learning_rate=1e-4, n_epochs=20)
elif variant.startswith("v"):
    rf = lambda o, a, f: f[:, 0]
    if variant == "v_std":
        kw["init_log_std"] = -1.0
    if variant == "v_mb256":
        kw["minibatch_size"] = 256
    if variant == "v_ent":
        kw["ent_coef"] = 0.01
    if variant == "v_lr":
        kw["learning_rate"] = 1e-3
    if variant == "v_zoo":
        kw.update(init_log_std=-2.0, gamma=0.98, gae_lambda=0.92, clip_range=0.1, learning_rate=1e-4, n_epochs=20)
    if variant == "v_zoo2":
        kw.update(init_log_std=-2.0, gamma=0.98, gae_lambda=0.92)
ppo = PPO(task, [rf], PPOConfig(**kw), seeds=[1])
policy = ppo.policies[0]
t0 = time.time()
for _ in range(steps // 200_000):
    ppo.learn(200_000)
    s = collect_segments(task, policy, 8000, seed=5, n_envs=8)
    v = s.features[:, :, 0].mean(1)
    e = s.features[:, :, 1].mean(1) if s.features.shape[-1] > 1 else None
    print(
        variant,
        ppo.steps,
        f"t={time.time() - t0:.0f}s roll_v={ppo.logs[0][-1]['mean_velocity']:.2f} seg_v med={np.median(v):.2f} "
        f"max={v.max():.2f} std={np.exp(policy.log_std).mean():.2f} "
        f"energy med={np.median(e) if e is not None else float('nan'):.2f}",
        flush=True,
    )
