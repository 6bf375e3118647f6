"""The behaviour pool D (paper, Datasets): segments of PPO policies trained at varied target speeds.

Per env (HalfCheetah, Hopper; the 1-D and 2-D task of an env share one pool): ``n_policies`` PPO
policies with different seeds, each on a target-speed reward for one of the task's
``pool_targets``; trajectories from ``n_checkpoints`` snapshots evenly spaced along each policy's
training (the stochastic policy), cut into non-overlapping ``segment_len``-step segments that lie
inside one episode, plus segments of a uniform random policy. Per segment we keep observations,
applied actions, the full feature vector (velocity, energy, height) and the MuJoCo qpos/qvel of
each step, to replay it on screen.

Built once and cached under ``<data_dir>/pools/`` as an uncompressed ``.npz`` keyed by a content
hash of (env, config, builder version); loading takes tens of milliseconds.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .config import POOL_PROFILES, PoolConfig, PPOConfig, to_dict
from .data import Segments
from .policy import ActorCritic
from .ppo import PPO, target_speed_reward
from .tasks import TASKS, Task, get_task
from .vecenv import VecEnv

BUILDER_VERSION = 1
Progress = Callable[[float, str], None]


def default_data_dir() -> Path:
    """``$CURRIPO_DATA_DIR``, else ``./data``."""
    return Path(os.environ.get("CURRIPO_DATA_DIR", "data"))


def collect_segments(task: Task, policy: ActorCritic | None, n_steps: int, seed: int, segment_len: int = 25,
                     n_envs: int = 8, deterministic: bool = False) -> Segments:  # fmt: skip
    """Roll ``policy`` (None = uniform random actions) for ``n_steps`` env steps and cut segments.

    A segment is ``segment_len`` consecutive steps of one episode; the partial tail of an episode
    (termination or time limit) is dropped. Features are the full (velocity, energy, height).
    """
    env = VecEnv(task, n_envs, seed=seed, threads=2)
    rng = np.random.default_rng(seed + 7)
    obs = env.reset()
    L = segment_len
    bufs = [[] for _ in range(n_envs)]
    out: list[tuple] = []
    per_env = -(-n_steps // n_envs)
    for _ in range(per_env):
        qpos, qvel = env.qpos(), env.qvel()
        if policy is None:
            act = rng.uniform(-1.0, 1.0, size=(n_envs, env.act_dim))
        else:
            act = policy.act(obs, rng, deterministic=deterministic)
        res = env.step(act)
        for i in range(n_envs):
            bufs[i].append((obs[i], act[i], res.features[i], qpos[i], qvel[i]))
            if len(bufs[i]) == L:
                out.append(tuple(np.stack(col) for col in zip(*bufs[i])))
                bufs[i] = []
            if res.terminated[i] or res.truncated[i]:
                bufs[i] = []
        obs = res.obs
    if not out:
        empty = np.zeros((0, L, 1), np.float32)
        return Segments(np.zeros((0, L, env.obs_dim), np.float32), np.zeros((0, L, env.act_dim), np.float32),
                        np.zeros((0, L, 3), np.float32), empty, empty)  # fmt: skip
    cols = [np.stack(c).astype(np.float32) for c in zip(*out)]
    return Segments(*cols)


def _train_pool_policy(args: tuple) -> tuple[list[Segments], ActorCritic]:
    """Train pool policy i (from ``init`` if given) and return its checkpoints' segments and the final policy."""
    task_name, cfg_dict, i, init = args
    task = get_task(task_name)
    cfg = PoolConfig(**cfg_dict)
    target = task.pool_targets[i % len(task.pool_targets)]
    alive = 1.0 if task.env.terminates else 0.0
    seed = cfg.seed + i
    ppo = PPO(task, target_speed_reward(target, alive_bonus=alive), PPOConfig(), seed=seed, init=init)
    per_ckpt = max(1, cfg.steps_per_policy // cfg.n_checkpoints)
    segs = []
    for k in range(cfg.n_checkpoints):
        ppo.learn(per_ckpt)
        s = collect_segments(task, ppo.policy, cfg.steps_per_checkpoint, seed=10_000 * (i + 1) + k,
                             segment_len=cfg.segment_len)  # fmt: skip
        s.source = np.tile(np.array([[i, k]], np.int32), (len(s), 1))
        segs.append(s)
    return segs, ppo.policy


def concat(parts: list[Segments]) -> Segments:
    parts = [p for p in parts if len(p)]
    return Segments(
        *(np.concatenate([getattr(p, f) for p in parts]) for f in ("obs", "act", "features", "qpos", "qvel")),
        source=np.concatenate([p.source for p in parts]),
    )


def pool_key(task: Task, cfg: PoolConfig) -> str:
    blob = json.dumps({"env": task.env.env_id, "cfg": to_dict(cfg), "targets": task.pool_targets,
                       "builder": BUILDER_VERSION}, sort_keys=True)  # fmt: skip
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def pool_path(task: Task, cfg: PoolConfig, data_dir: Path | str | None = None, profile: str = "custom") -> Path:
    env_name = task.env.env_id.split("-")[0].lower()
    return Path(data_dir or default_data_dir()) / "pools" / f"{env_name}-{profile}-{pool_key(task, cfg)}.npz"


def resolve_profile(profile: str | PoolConfig) -> tuple[str, PoolConfig]:
    if isinstance(profile, PoolConfig):
        return "custom", profile
    if profile not in POOL_PROFILES:
        raise ValueError(f"unknown pool profile {profile!r}; choose one of {', '.join(POOL_PROFILES)}")
    return profile, POOL_PROFILES[profile]


@dataclass
class Pool:
    """A loaded pool: segments with the task's features (velocity first) and where it came from."""

    task: Task
    segments: Segments
    """features restricted to the task's feature vector."""
    full_features: np.ndarray
    """(M, L, 3) velocity, energy, height."""
    path: Path
    info: dict

    def velocity_summary(self) -> dict:
        v = self.segments.features[:, :, 0].mean(axis=1)
        return {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max())}


def build_pool(task: Task | str, profile: str | PoolConfig = "quick", data_dir: Path | str | None = None,
               workers: int | None = None, progress: Progress | None = None, force: bool = False) -> Pool:  # fmt: skip
    """Build (or load from cache) the pool of ``task``'s env under ``profile``."""
    task = get_task(task) if isinstance(task, str) else task
    name, cfg = resolve_profile(profile)
    path = pool_path(task, cfg, data_dir, name)
    if path.exists() and not force:
        return load_pool(task, path)
    t0 = time.perf_counter()
    parts: list[Segments] = []

    def report(done: int) -> None:
        if progress:
            progress(done / (cfg.n_policies + 1), f"policy {done}/{cfg.n_policies} trained")

    if cfg.chain:  # sequential: each policy starts where the previous (slower target) ended
        prev = None
        for i in range(cfg.n_policies):
            segs, prev = _train_pool_policy((task.name, to_dict(cfg), i, prev))
            parts.extend(segs)
            report(i + 1)
    else:
        jobs = [(task.name, to_dict(cfg), i, None) for i in range(cfg.n_policies)]
        workers = workers or min(2, os.cpu_count() or 1)
        if workers > 1:
            import multiprocessing as mp

            os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
            os.environ.setdefault("OMP_NUM_THREADS", "1")
            with mp.get_context("spawn").Pool(workers) as ex:
                for done, (segs, _) in enumerate(ex.imap(_train_pool_policy, jobs), 1):
                    parts.extend(segs)
                    report(done)
        else:
            for done, job in enumerate(jobs, 1):
                parts.extend(_train_pool_policy(job)[0])
                report(done)
    rnd = collect_segments(task, None, cfg.random_steps, seed=cfg.seed + 99_991, segment_len=cfg.segment_len)
    rnd.source = np.full((len(rnd), 2), -1, np.int32)
    parts.append(rnd)
    seg = concat(parts)
    seconds = time.perf_counter() - t0
    info = {"env": task.env.env_id, "profile": name, "config": to_dict(cfg), "key": pool_key(task, cfg),
            "targets": list(task.pool_targets), "segments": len(seg), "seconds": seconds,
            "builder_version": BUILDER_VERSION}  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, obs=seg.obs, act=seg.act, features=seg.features, qpos=seg.qpos, qvel=seg.qvel,
             source=seg.source, info=np.array(json.dumps(info)))  # fmt: skip
    os.replace(tmp, path)
    if progress:
        progress(1.0, f"pool written: {len(seg)} segments")
    return load_pool(task, path)


def load_pool(task: Task | str, path: Path | str) -> Pool:
    """Load a pool file for ``task`` (any task of the pool's env)."""
    task = get_task(task) if isinstance(task, str) else task
    path = Path(path)
    with np.load(path) as z:
        info = json.loads(str(z["info"]))
        if info.get("env") != task.env.env_id:
            raise ValueError(f"pool {path} is for {info.get('env')}, task {task.name} needs {task.env.env_id}")
        full = z["features"]
        seg = Segments(z["obs"], z["act"], full[:, :, list(task.feature_index)], z["qpos"], z["qvel"], z["source"])
    return Pool(task, seg, full, path, info)


__all__ = ["Pool", "build_pool", "load_pool", "collect_segments", "pool_path", "TASKS"]
