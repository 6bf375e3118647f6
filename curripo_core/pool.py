"""The behaviour pool D (paper, Datasets): segments of PPO policies trained at varied target speeds.

Per env (HalfCheetah, Hopper; the 1-D and 2-D task of an env share one pool): ``n_policies`` PPO
policies with different seeds, each on a target-speed reward for one of the task's
``pool_targets`` (HalfCheetah: as many again whose reward also asks for a high control effort,
``task.pool_energy_targets``); trajectories from ``n_checkpoints`` snapshots evenly spaced along each policy's
training (whole episodes at the policy's own std and at exploration-noise stds), cut into
non-overlapping ``segment_len``-step segments that lie inside one episode, plus segments of a
uniform random policy; then at most ``bin_cap`` policy segments per coverage bin. Per segment we
keep observations, applied actions, the full feature vector (velocity, energy, height), the MuJoCo
qpos/qvel of each step (to replay it on screen) and its exact start state.

Built once and cached under ``<data_dir>/pools/`` as an uncompressed ``.npz`` keyed by a content
hash of everything that changes a build (``pool_key``); loading takes tens of milliseconds. The
paper pools also ship with the package in compact form (start states and actions, ``SHIPPED_DIR``),
replayed into the cache on first use (``locate_pool``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import atomic_path
from .compute import POLL_S, Compute, beat, current_beat, set_beat
from .config import POOL_PROFILES, PoolConfig, PPOConfig, to_dict
from .data import Segments
from .policy import ActorCritic
from .ppo import PPO, fresh_policy, target_speed_reward
from .tasks import TASKS, Task, get_task
from .vecenv import VecEnv

BUILDER_VERSION = 4
"""bumped whenever the builder's code changes what a pool holds (2: whole episodes, pool PPO, bin cap;
3: float32 random actions and each segment's exact start state; 4: exploration-noise episodes)."""
POOL_REWARD = "alive + 1 - |v - c| / max(c, 1)"
"""the pool policies' reward (ppo.target_speed_reward); part of the cache key."""
POOL_EFFORT_REWARD = "- |e - e_c| / max(e_c, 1)"
"""the term the effort policies add (task.pool_energy_targets); in the key of pools that have them."""
COVERAGE_MIN_SHARE = 0.06
"""coverage rule: every bin of the user velocity range holds at least this share of the policy segments."""
COVERAGE_BINS = 10
"""coverage rule: the user velocity range is cut into this many equal bins (HC 0.5 m/s, Hopper 0.25 m/s)."""
Progress = Callable[[float, str], None]
COMPACT_FORMAT = "curripo-compact-pool-1"
SHIPPED_DIR = Path(__file__).parent / "pools"
"""pools built once and shipped with the package (MANIFEST.json: command, sha256); see docs/pool.md."""


def coverage_edges(task: Task) -> np.ndarray:
    """The coverage bins' edges: the task's user velocity range cut into ``COVERAGE_BINS`` equal bins."""
    lo, hi = task.user_ranges[0]
    return np.linspace(lo, hi, COVERAGE_BINS + 1)


def segment_velocity(features: np.ndarray) -> np.ndarray:
    """Segment-mean forward velocity (M,) of (M, L, F) features, velocity first."""
    return features[:, :, 0].mean(axis=1)


def bin_index(velocity: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Bin of each velocity: 0 below edges[0], i + 1 in [edges[i], edges[i+1]), len(edges) at or above edges[-1]."""
    return np.searchsorted(edges, np.asarray(velocity, np.float64), side="right")


def bin_counts(velocity: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Counts per ``bin_index`` bin: below, the len(edges) - 1 bins, above."""
    return np.bincount(bin_index(velocity, edges), minlength=len(edges) + 1)


def coverage(
    counts: np.ndarray | list[int],
    edges: np.ndarray | list[float],
    min_share: float = COVERAGE_MIN_SHARE,
    min_count: int = 0,
) -> dict:
    """The coverage rule on a histogram of policy segments (``bin_counts`` layout: below, bins, above).

    Every inner bin must hold at least ``min_share`` of all policy segments and at least ``min_count``
    segments. Returns the JSON-ready report: edges, counts, shares, the bins that fail, ``ok``.
    """
    counts = np.asarray(counts, np.int64)
    edges = np.asarray(edges, np.float64)
    if counts.shape != (len(edges) + 1,):
        raise ValueError(f"counts must have {len(edges) + 1} entries (below, {len(edges) - 1} bins, above)")
    total = int(counts.sum())
    inner = counts[1:-1]
    shares = inner / total if total else np.zeros(len(inner))
    failing = [i for i in range(len(inner)) if not (shares[i] >= min_share and inner[i] >= min_count)]
    labels = [f"{edges[i]:g}-{edges[i + 1]:g}" for i in range(len(inner))]
    return {
        "edges": [float(e) for e in edges],
        "bins": labels,
        "below": int(counts[0]),
        "counts": inner.tolist(),
        "above": int(counts[-1]),
        "total": total,
        "shares": [round(float(x), 4) for x in shares],
        "min_share": min_share,
        "min_count": int(min_count),
        "failing": [labels[i] for i in failing],
        "ok": total > 0 and not failing,
    }


def stratify(velocity: np.ndarray, edges: np.ndarray, cap: int, seed: int) -> np.ndarray:
    """Sorted indices keeping at most ``cap`` segments of every ``bin_index`` bin (a seeded uniform draw)."""
    idx = bin_index(velocity, edges)
    rng = np.random.default_rng(seed)
    keep = []
    for b in range(len(edges) + 1):
        members = np.flatnonzero(idx == b)
        if len(members) > cap:
            members = rng.choice(members, cap, replace=False)
        keep.append(members)
    return np.sort(np.concatenate(keep))


def default_data_dir() -> Path:
    """``$CURRIPO_DATA_DIR``, else ``./data``."""
    return Path(os.environ.get("CURRIPO_DATA_DIR", "data"))


def collect_segments(
    task: Task,
    policy: ActorCritic | None,
    n_steps: int,
    seed: int,
    segment_len: int = 25,
    n_envs: int = 8,
    deterministic: bool = False,
    noise_std: float | None = None,
) -> Segments:
    """Roll ``policy`` (None = uniform random actions) for ``n_steps`` env steps and cut segments.

    ``noise_std``: sample actions as the policy's mean plus Gaussian noise of this std instead of the
    policy's own std (the pool's exploration episodes: the action magnitudes PPO from pi_0 produces).

    ``n_envs`` envs each run ``ceil(n_steps / n_envs)`` steps from their reset (so ``n_envs =
    n_steps / 1000`` gives whole HalfCheetah episodes). A segment is ``segment_len`` consecutive
    steps of one episode; the partial tail of an episode (termination or time limit) is dropped.
    Features are the full (velocity, energy, height).
    """
    env = VecEnv(task, n_envs, seed=seed, threads=min(2, n_envs))
    rng = np.random.default_rng(seed + 7)
    obs = env.reset()
    L = segment_len
    bufs: list[list[tuple[np.ndarray, ...]]] = [[] for _ in range(n_envs)]
    out: list[tuple] = []
    per_env = -(-n_steps // n_envs)
    starts: list[np.ndarray] = []
    begun: list[np.ndarray | None] = [None] * n_envs
    for _ in range(per_env):
        qpos, qvel = env.qpos(), env.qvel()
        if any(not b for b in bufs):
            state = np.concatenate([qpos, qvel, env.warmstart()], axis=1)
        if policy is None:
            act = rng.uniform(-1.0, 1.0, size=(n_envs, env.act_dim))
        else:
            if noise_std is not None:
                mu = policy.actor(policy.normalize(obs)).mu
                act = np.clip(mu + noise_std * rng.standard_normal(mu.shape).astype(np.float32), -1.0, 1.0)
            else:
                act = policy.act(obs, rng, deterministic=deterministic)
        act = np.asarray(act, np.float32)  # what is stored is exactly what was applied
        res = env.step(act)
        for i in range(n_envs):
            if not bufs[i]:
                begun[i] = state[i]
            bufs[i].append((obs[i], act[i], res.features[i], qpos[i], qvel[i]))
            if len(bufs[i]) == L:
                out.append(tuple(np.stack(col) for col in zip(*bufs[i])))
                starts.append(_present(begun[i], "segment start state"))
                bufs[i] = []
            if res.terminated[i] or res.truncated[i]:
                bufs[i] = []
        obs = res.obs
    if not out:
        empty = np.zeros((0, L, 1), np.float32)
        return Segments(
            np.zeros((0, L, env.obs_dim), np.float32),
            np.zeros((0, L, env.act_dim), np.float32),
            np.zeros((0, L, 3), np.float32),
            empty,
            empty,
            start=np.zeros((0, env.nq + 2 * env.nv)),
        )
    obs_, act_, feats, qpos_, qvel_ = (np.stack(c).astype(np.float32) for c in zip(*out))
    return Segments(obs_, act_, feats, qpos_, qvel_, start=np.stack(starts))


def pool_policies(task: Task, cfg: PoolConfig) -> list[tuple[float, float | None]]:
    """(target speed, energy target or None) of every pool policy, by index: first ``cfg.n_policies``
    speed-only policies (target speed i mod the task's targets), then ``cfg.n_policies`` more per entry of
    ``task.pool_energy_targets`` with the same speeds and that effort target."""
    speeds = [task.pool_targets[i % len(task.pool_targets)] for i in range(cfg.n_policies)]
    out: list[tuple[float, float | None]] = [(c, None) for c in speeds]
    for e in task.pool_energy_targets:
        out += [(c, e) for c in speeds]
    return out


def _pool_reward(task: Task, cfg: PoolConfig, i: int):
    target, energy = pool_policies(task, cfg)[i]
    return target_speed_reward(target, alive_bonus=1.0 if task.env.terminates else 0.0, energy_target=energy)


def _checkpoint_segments(task: Task, cfg: PoolConfig, policy: ActorCritic, i: int, k: int) -> list[Segments]:
    """Checkpoint k of pool policy i: whole episodes at its own std, then one per exploration-noise std."""
    n_envs = max(1, -(-cfg.steps_per_checkpoint // cfg.episode_steps))
    s = collect_segments(
        task, policy, cfg.steps_per_checkpoint, seed=10_000 * (i + 1) + k, segment_len=cfg.segment_len, n_envs=n_envs
    )
    segs = [s]
    for j, std in enumerate(cfg.noise_stds):  # one whole episode per exploration noise level
        segs.append(
            collect_segments(
                task,
                policy,
                cfg.episode_steps,
                seed=10_000 * (i + 1) + 100 * (j + 1) + k,
                segment_len=cfg.segment_len,
                n_envs=1,
                noise_std=std,
            )
        )
    for s in segs:
        s.source = np.tile(np.array([[i, k]], np.int32), (len(s), 1))
    return segs


def _pool_config(cfg_dict: dict) -> PoolConfig:
    return PoolConfig(**{**cfg_dict, "ppo": PPOConfig(**cfg_dict["ppo"])})


def _pool_start(task: Task, cfg: PoolConfig, i: int) -> ActorCritic:
    """Pool policy i's initial weights: seeded by its PPO run's own seed, as the shipped pools were built
    (PPO's fresh policies now draw from a stream of their own, ppo.fresh_policy_seed; the pools keep theirs, so
    their build commands still rebuild them bit for bit and their keys stay valid)."""
    env = VecEnv(task, 1, seed=0)  # its dimensions (one env, nothing stepped)
    return fresh_policy(env.obs_dim, env.act_dim, cfg.ppo, cfg.seed + i)


def _train_pool_policy(args: tuple) -> tuple[list[Segments], ActorCritic]:
    """Train pool policy i alone (from ``init`` if given: the chained build); its segments and final policy."""
    task_name, cfg_dict, i, init = args
    task, cfg = get_task(task_name), _pool_config(cfg_dict)
    start = init or _pool_start(task, cfg, i)
    ppo = PPO(task, [_pool_reward(task, cfg, i)], cfg.ppo, seeds=[cfg.seed + i], inits=[start])
    policy = ppo.policies[0]
    segs = []
    for k in range(cfg.n_checkpoints):
        ppo.learn(max(1, cfg.steps_per_policy // cfg.n_checkpoints))
        segs += _checkpoint_segments(task, cfg, policy, i, k)
    return segs, policy.copy()


def _train_pool_group(args: tuple) -> dict[int, list[Segments]]:
    """Train pool policies ``indices`` together in one PPO loop (policy i is bit for bit the one
    ``_train_pool_policy`` trains alone: tests/core/test_pool.py) and return each one's segments."""
    task_name, cfg_dict, indices = args
    task, cfg = get_task(task_name), _pool_config(cfg_dict)
    b = PPO(
        task, [_pool_reward(task, cfg, i) for i in indices], cfg.ppo, seeds=[cfg.seed + i for i in indices],
        inits=[_pool_start(task, cfg, i) for i in indices],
    )  # fmt: skip
    out: dict[int, list[Segments]] = {i: [] for i in indices}
    for k in range(cfg.n_checkpoints):
        b.learn(max(1, cfg.steps_per_policy // cfg.n_checkpoints))
        for i, policy in zip(indices, b.policies, strict=True):
            out[i] += _checkpoint_segments(task, cfg, policy, i, k)
    return out


def concat(parts: list[Segments]) -> Segments:
    parts = [p for p in parts if len(p)]

    def cat(name: str) -> np.ndarray:
        return np.concatenate([_present(getattr(p, name), f"Segments.{name}") for p in parts])

    return Segments(cat("obs"), cat("act"), cat("features"), cat("qpos"), cat("qvel"), cat("source"), cat("start"))


def _present(a: np.ndarray | None, what: str) -> np.ndarray:
    """``a``, which a pool always has; a ValueError naming ``what`` if it is missing."""
    if a is None:
        raise ValueError(f"pool segments lack {what}")
    return a


def pool_key(task: Task, cfg: PoolConfig) -> str:
    """Content key of a pool: everything that changes what a build holds (env and its stepping, the
    pool config with its PPO settings, targets, reward, coverage bins, builder version; the effort
    policies' targets and reward only where the task has them, so other pools keep their keys)."""
    extra = {"energy_targets": task.pool_energy_targets, "effort_reward": POOL_EFFORT_REWARD}
    blob = json.dumps(
        {
            "env": dataclasses.asdict(task.env),
            "cfg": to_dict(cfg),
            "targets": task.pool_targets,
            "reward": POOL_REWARD,
            "edges": coverage_edges(task).tolist(),
            "builder": BUILDER_VERSION,
            **(extra if task.pool_energy_targets else {}),
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def pool_path(task: Task, cfg: PoolConfig, data_dir: Path | str | None = None, profile: str = "custom") -> Path:
    env_name = task.env.env_id.split("-")[0].lower()
    return Path(data_dir or default_data_dir()) / "pools" / f"{env_name}-{profile}-{pool_key(task, cfg)}.npz"


def resolve_profile(profile: str | PoolConfig | tuple[str, PoolConfig]) -> tuple[str, PoolConfig]:
    """(name, config) of a profile name, a config ("custom"), or a (name, config) pair."""
    if isinstance(profile, tuple):
        return profile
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
        v = segment_velocity(self.segments.features)
        return {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max())}

    def coverage(self) -> dict:
        """The coverage rule's report over this pool's policy segments (random-policy segments excluded)."""
        policy = _present(self.segments.source, "source")[:, 0] >= 0
        edges = coverage_edges(self.task)
        counts = bin_counts(segment_velocity(self.segments.features[policy]), edges)
        return coverage(counts, edges, min_count=self.info.get("config", {}).get("min_bin_segments", 0))


def shipped_path(task: Task, cfg: PoolConfig, profile: str) -> Path:
    """Where the package ships this pool, if it does (same file name as in the data directory)."""
    return SHIPPED_DIR / pool_path(task, cfg, ".", profile).name


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def shipped_manifest() -> dict:
    """``pools/MANIFEST.json``: per shipped file, its sha256, the command that built it and its coverage."""
    path = SHIPPED_DIR / "MANIFEST.json"
    return json.loads(path.read_text()) if path.exists() else {}


def write_compact(pool: Pool, path: Path | str) -> Path:
    """Write ``pool`` in its compact, shippable form: each segment's exact start state, its actions and
    source, the per-segment mean velocity (a check) and the info, compressed. ``expand_compact``
    replays it into the full pool bit for bit (tests/core/test_pool.py)."""
    seg = pool.segments
    if seg.start is None:
        raise ValueError(f"pool {pool.path} has no start states (built before builder version 3); rebuild it")
    path = Path(path)
    with atomic_path(path) as tmp:
        np.savez_compressed(
            tmp,
            start=seg.start,
            act=seg.act,
            source=_present(seg.source, "source"),
            velocity=segment_velocity(pool.full_features).astype(np.float32),
            info=np.array(json.dumps({**pool.info, "compact": COMPACT_FORMAT})),
        )
    return path


def expand_compact(task: Task, compact: Path | str, out: Path | str, chunk: int = 256) -> Path:
    """Replay a compact pool (``write_compact``) into the full pool file ``out``: each segment's envs
    are put in its start state and stepped with its actions by the same ``VecEnv`` that collected
    them, so observations, qpos, qvel and features come out as the builder stored them. Refuses
    (ValueError) if the replayed velocities differ from the recorded ones."""
    with np.load(compact) as z:
        start, act, source, vel = z["start"], z["act"], z["source"], z["velocity"]
        info = json.loads(str(z["info"]))
    if info.get("compact") != COMPACT_FORMAT or info.get("env") != task.env.env_id:
        raise ValueError(f"{compact} is not a compact {task.env.env_id} pool")
    m, length, _ = act.shape
    cols: dict[str, list[np.ndarray]] = {"obs": [], "features": [], "qpos": [], "qvel": []}
    for lo in range(0, m, chunk):
        hi = min(m, lo + chunk)
        env = VecEnv(task, hi - lo, seed=0, threads=min(2, hi - lo))
        obs = env.set_states(start[lo:hi])
        steps: dict[str, list[np.ndarray]] = {k: [] for k in cols}
        for t in range(length):
            steps["obs"].append(obs)
            steps["qpos"].append(env.qpos())
            steps["qvel"].append(env.qvel())
            res = env.step(act[lo:hi, t])
            steps["features"].append(res.features)
            obs = res.obs
        env.close()
        for k, v in steps.items():
            cols[k].append(np.stack(v, axis=1).astype(np.float32))
    full = {k: np.concatenate(v) if v else np.zeros((0, length, 0), np.float32) for k, v in cols.items()}
    drift = float(np.abs(segment_velocity(full["features"]) - vel).max()) if m else 0.0
    if drift > 1e-4:
        raise ValueError(
            f"{compact} does not replay on this MuJoCo build (segment velocity off by up to "
            f"{drift:.3g} m/s); rebuild the pool with `curripo pool build --force`"
        )
    info = {k: v for k, v in info.items() if k != "compact"}
    info["expanded_from"] = Path(compact).name
    out = Path(out)
    arrays: dict[str, np.ndarray] = {"act": act, "source": source, "start": start, **full}
    with atomic_path(out) as tmp:
        np.savez(tmp, info=np.array(json.dumps(info)), **arrays)  # type: ignore[arg-type]  # numpy stub: **kwds vs allow_pickle
    return out


def replay_transitions(task: Task, seg: Segments, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """(s_{t+1}, terminated_t) for every step of every segment, which the pool does not store (the offline
    methods need them: IPL's Bellman targets, a Hopper fall): each segment's envs are put in its exact start
    state and stepped with its actions, as :func:`expand_compact` does. Returns next_obs (M, L, obs_dim)
    float32 (on a fall, the observation that ended the episode) and terminated (M, L) bool. Refuses
    (ValueError) where a replayed observation differs from the stored one, or a segment goes on after a fall."""
    if seg.start is None:
        raise ValueError("these segments have no start states, so they cannot be replayed; rebuild the pool")
    m, length = seg.obs.shape[:2]
    next_obs = np.empty(seg.obs.shape, np.float32)
    terminated = np.zeros((m, length), bool)
    for lo in range(0, m, chunk):
        hi = min(m, lo + chunk)
        env = VecEnv(task, hi - lo, seed=0, threads=min(2, hi - lo))
        obs = env.set_states(seg.start[lo:hi])
        for t in range(length):
            if t and terminated[lo:hi, t - 1].any():
                env.close()
                raise ValueError(f"a segment of {lo}..{hi} goes on after its robot fell (step {t - 1})")
            worst = float(np.abs(obs.astype(np.float32) - seg.obs[lo:hi, t]).max())
            if worst > 1e-4:
                env.close()
                raise ValueError(
                    f"the segments do not replay on this MuJoCo build (step {t} of {lo}..{hi} off by {worst:.3g})"
                )
            res = env.step(np.clip(seg.act[lo:hi, t], -1.0, 1.0))
            next_obs[lo:hi, t] = res.final_obs
            terminated[lo:hi, t] = res.terminated
            obs = res.obs
        env.close()
    return next_obs, terminated


def locate_pool(
    task: Task | str, profile: str | PoolConfig | tuple[str, PoolConfig] = "paper", data_dir: Path | str | None = None
) -> Path | None:
    """The file of this pool in the data directory's cache; if only the package ships it, its compact
    copy is checked against the manifest's sha256 and replayed into the cache first (seconds, once).
    None if neither exists (the pool must be built)."""
    task = get_task(task) if isinstance(task, str) else task
    name, cfg = resolve_profile(profile)
    path = pool_path(task, cfg, data_dir, name)
    if path.exists():
        return path
    shipped = shipped_path(task, cfg, name)
    if shipped.exists():
        want = shipped_manifest().get(shipped.name, {}).get("sha256")
        got = file_sha256(shipped)
        if want != got:
            raise ValueError(
                f"shipped pool {shipped} has sha256 {got}, its manifest says {want}: "
                "the file is damaged; reinstall the package or rebuild with `curripo pool build --force`"
            )
        return expand_compact(task, shipped, path)
    return None


def build_pool(
    task: Task | str,
    profile: str | PoolConfig | tuple[str, PoolConfig] = "paper",
    data_dir: Path | str | None = None,
    workers: int | None = None,
    progress: Progress | None = None,
    force: bool = False,
    compute: Compute | None = None,
) -> Pool:
    """Build (or load: the cache, then the package's shipped copy) the pool of ``task``'s env under ``profile``.

    With ``cfg.bin_cap`` set, the pool is a seeded selection of at most ``bin_cap`` policy segments
    per coverage bin out of the *raw* build (the same config with no cap, cached on its own as
    ``<env>-<profile>-raw-<key>.npz``, so choosing a cap never retrains); the random policy's
    segments are always kept. ``info["coverage_raw"]`` / ``info["coverage"]`` hold the coverage
    rule's report before and after the selection. ``compute``: a remote one (compute.RayCompute) trains the
    policy batches as Ray tasks instead of ``workers`` local processes; the arrays are the same bits.
    """
    task = get_task(task) if isinstance(task, str) else task
    name, cfg = resolve_profile(profile)
    path = pool_path(task, cfg, data_dir, name)
    if not force:
        found = locate_pool(task, profile, data_dir)
        if found is not None:
            return load_pool(task, found)
    t0 = time.perf_counter()
    edges = coverage_edges(task)
    if cfg.bin_cap is None:
        policy_segs = _train_policies(task, cfg, workers, progress, compute)
        rnd = collect_segments(task, None, cfg.random_steps, seed=cfg.seed + 99_991, segment_len=cfg.segment_len)
        rnd.source = np.full((len(rnd), 2), -1, np.int32)
        raw_cov = None
    else:
        raw_profile = (f"{name}-raw", dataclasses.replace(cfg, bin_cap=None))
        raw = build_pool(task, raw_profile, data_dir, workers, progress, compute=compute)
        is_policy = _present(raw.segments.source, "source")[:, 0] >= 0
        all_segs = Segments(
            raw.segments.obs,
            raw.segments.act,
            raw.full_features,
            raw.segments.qpos,
            raw.segments.qvel,
            raw.segments.source,
            raw.segments.start,
        )
        policy_segs, rnd = all_segs.take(np.flatnonzero(is_policy)), all_segs.take(np.flatnonzero(~is_policy))
        raw_cov = raw.info["coverage"]
        policy_segs = policy_segs.take(
            stratify(segment_velocity(policy_segs.features), edges, cfg.bin_cap, seed=cfg.seed + 31_337)
        )
    kept = coverage(bin_counts(segment_velocity(policy_segs.features), edges), edges, min_count=cfg.min_bin_segments)
    seg = concat([policy_segs, rnd])
    seconds = time.perf_counter() - t0
    info = {
        "env": task.env.env_id,
        "profile": name,
        "config": to_dict(cfg),
        "key": pool_key(task, cfg),
        "targets": list(task.pool_targets),
        "energy_targets": list(task.pool_energy_targets),
        "policies": [{"speed": c, "energy": e} for c, e in pool_policies(task, cfg)],
        "segments": len(seg),
        "policy_segments": len(policy_segs),
        "random_segments": len(rnd),
        "seconds": seconds,
        "builder_version": BUILDER_VERSION,
        "reward": POOL_REWARD,
        "coverage_raw": raw_cov or kept,
        "coverage": kept,
    }
    with atomic_path(path) as tmp:
        np.savez(
            tmp,
            obs=seg.obs,
            act=seg.act,
            features=seg.features,
            qpos=_present(seg.qpos, "qpos"),
            qvel=_present(seg.qvel, "qvel"),
            source=_present(seg.source, "source"),
            start=_present(seg.start, "start"),
            info=np.array(json.dumps(info)),
        )
    if progress:
        progress(1.0, f"pool written: {len(seg)} segments")
    return load_pool(task, path)


def set_beat_to(q: Any) -> None:
    """A pool build's worker process starts here: its PPO rollouts' beats go into ``q`` (one a POLL_S at most)."""
    set_beat(lambda: q.put_nowait(None))


def _train_policies(
    task: Task, cfg: PoolConfig, workers: int | None, progress: Progress | None, compute: Compute | None = None
) -> Segments:
    """Train the pool's policies (in parallel unless chained) and return their checkpoints' segments."""
    parts: list[Segments] = []
    specs = pool_policies(task, cfg)

    def report(done: int) -> None:
        if progress:
            progress(done / (len(specs) + 1), f"policy {done}/{len(specs)} trained")

    if cfg.chain:  # sequential: each policy starts where the previous (slower target, same effort) ended
        prev = None
        for i, (_, energy) in enumerate(specs):
            if i and specs[i - 1][1] != energy:
                prev = None
            segs, prev = _train_pool_policy((task.name, to_dict(cfg), i, prev))
            parts.extend(segs)
            report(i + 1)
        return concat(parts)
    # batches of policies, two per worker (finer progress), each trained in one PPO loop
    workers = workers or min(2, os.cpu_count() or 1)
    size = -(-len(specs) // (2 * workers))
    jobs = [(task.name, to_dict(cfg), list(range(lo, min(len(specs), lo + size)))) for lo in range(0, len(specs), size)]
    by_policy: dict[int, list[Segments]] = {}
    if compute is not None and compute.remote:
        # (progress moves when the batches end; the poll lets a job's cancel check run while they train, and
        # their PPO rollouts' beats reach whoever watches this thread: a job's stall watch)
        calls = [(job,) for job in jobs]
        for got in compute.map(_train_pool_group, calls, poll=lambda: report(len(by_policy)), beat=current_beat()):
            by_policy.update(got)
        report(len(by_policy))
    elif workers > 1:
        import multiprocessing as mp
        import queue

        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        ctx = mp.get_context("spawn")
        beats = ctx.Queue()  # the workers' PPO rollouts beat into it; this thread passes them on (compute.beat)
        with ctx.Pool(workers, initializer=set_beat_to, initargs=(beats,)) as ex:
            it = ex.imap_unordered(_train_pool_group, jobs)
            left = len(jobs)
            while left:
                try:
                    got = it.next(timeout=POLL_S)
                except mp.TimeoutError:
                    got = None
                try:
                    while True:
                        beats.get_nowait()
                        beat()
                except queue.Empty:
                    pass
                if got is not None:
                    by_policy.update(got)
                    left -= 1
                    report(len(by_policy))
    else:
        for job in jobs:
            by_policy.update(_train_pool_group(job))
            report(len(by_policy))
    for i in range(len(specs)):  # policy order, whatever order the batches finished in
        parts.extend(by_policy[i])
    return concat(parts)


def load_pool(task: Task | str, path: Path | str) -> Pool:
    """Load a pool file for ``task`` (any task of the pool's env)."""
    task = get_task(task) if isinstance(task, str) else task
    path = Path(path)
    with np.load(path) as z:
        info = json.loads(str(z["info"]))
        if info.get("env") != task.env.env_id:
            raise ValueError(f"pool {path} is for {info.get('env')}, task {task.name} needs {task.env.env_id}")
        full = z["features"]
        seg = Segments(
            z["obs"],
            z["act"],
            full[:, :, list(task.feature_index)],
            z["qpos"],
            z["qvel"],
            z["source"],
            z["start"] if "start" in z.files else None,
        )
    return Pool(task, seg, full, path, info)


__all__ = [
    "Pool",
    "build_pool",
    "load_pool",
    "locate_pool",
    "collect_segments",
    "pool_path",
    "coverage",
    "bin_counts",
    "coverage_edges",
    "stratify",
    "TASKS",
]
