"""Batched MuJoCo stepping: many HalfCheetah-v5 / Hopper-v5 envs in one process, no gym wrapper.

We step ``mujoco.mj_step`` ourselves (the gym wrapper costs about half the physics time) and
reproduce gymnasium v5 exactly: the same XML, frame skip, reset noise (with the same
``np.random.Generator`` seeding as ``env.reset(seed=...)``), observation layout, Hopper's health
test and the 1000-step time limit. ``tests/core/test_vecenv.py`` checks observations, features and
terminations against gymnasium's own env.

``terminated`` and ``truncated`` are carried apart; on either, the env is reset at once and the
observation that ended the episode is returned in ``final_obs`` so the learner can bootstrap
V(final_obs) on truncation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from .tasks import (
    HOPPER_HEALTHY_ANGLE,
    HOPPER_HEALTHY_STATE,
    HOPPER_HEALTHY_Z,
    EnvSpec,
    Task,
    load_model,
    step_features,
)

if TYPE_CHECKING:
    import queue
    from collections.abc import Callable


@dataclass
class StepResult:
    """One vector step. Arrays have a leading n_envs axis."""

    obs: np.ndarray
    """observation after the step; for envs that just ended, the first observation of the new episode."""
    features: np.ndarray
    """(n, 3) full feature vector (velocity, energy, height) of the transition."""
    terminated: np.ndarray
    """(n,) bool: the MDP ended (Hopper fell)."""
    truncated: np.ndarray
    """(n,) bool: the time limit cut the episode (bootstrap the value)."""
    final_obs: np.ndarray
    """(n, obs_dim): the observation that ended the episode, where terminated | truncated; else obs."""


def obs_dim_of(model: mujoco.MjModel) -> int:
    """The observation's length: qpos without the root's x, then qvel (gymnasium's v5 envs)."""
    return int(model.nq - 1 + model.nv)


def observation_dim(spec: EnvSpec | Task) -> int:
    """The observation's length of a task's env (its model loaded, nothing stepped)."""
    return obs_dim_of(load_model(spec.env if isinstance(spec, Task) else spec))


class VecEnv:
    """n_envs copies of one MuJoCo locomotion env, stepped in a tight loop."""

    def __init__(
        self, spec: EnvSpec | Task, n_envs: int, seed: int, max_episode_steps: int | None = None, threads: int = 1
    ):
        if isinstance(spec, Task):
            spec = spec.env
        if n_envs < 1:
            raise ValueError("n_envs must be >= 1")
        self.spec = spec
        self.n_envs = n_envs
        self.model = load_model(spec)
        self.datas = [mujoco.MjData(self.model) for _ in range(n_envs)]
        self.frame_skip = spec.frame_skip
        self.dt = float(self.model.opt.timestep) * spec.frame_skip
        self.max_episode_steps = max_episode_steps or spec.max_episode_steps
        self.nq, self.nv, self.nu = self.model.nq, self.model.nv, self.model.nu
        self.obs_dim = obs_dim_of(self.model)
        self.act_dim = self.nu
        self.init_qpos = self.model.qpos0.copy()
        self.init_qvel = np.zeros(self.nv)
        # One generator per env, seeded as gymnasium's env.reset(seed=seed + i) would be.
        self.rngs = [np.random.default_rng(seed + i) for i in range(n_envs)]
        self.elapsed = np.zeros(n_envs, dtype=np.int64)
        self._obs = np.zeros((n_envs, self.obs_dim))
        # mj_step releases the GIL: with threads=2 a helper thread steps the second half of the envs,
        # fed through C-level SimpleQueues (a ThreadPoolExecutor's futures cost ~20 us per step).
        self._todo: queue.SimpleQueue[Callable[[], None] | None] | None = None
        self._split = n_envs
        if threads > 1 and n_envs > 1:
            import queue
            import threading

            self._split = n_envs // 2
            self._todo = queue.SimpleQueue()
            self._done: queue.SimpleQueue[BaseException | None] = queue.SimpleQueue()
            self._worker = threading.Thread(target=self._serve, args=(self._todo, self._done), daemon=True)
            self._worker.start()

    @staticmethod
    def _serve(todo, done) -> None:
        while True:
            job = todo.get()
            if job is None:
                return
            try:
                job()
                done.put(None)
            except BaseException as e:  # surfaced in the stepping thread
                done.put(e)

    def close(self) -> None:
        """Stop the helper thread (also happens when the env is garbage-collected)."""
        if self._todo is not None:
            self._todo.put(None)
            self._todo = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    # -- state ------------------------------------------------------------------------------
    def _get_obs(self, d: mujoco.MjData) -> np.ndarray:
        qvel = d.qvel
        if self.spec.obs_qvel_clip is not None:
            qvel = np.clip(qvel, -self.spec.obs_qvel_clip, self.spec.obs_qvel_clip)
        return np.concatenate((d.qpos[1:], qvel))

    def _healthy(self, d: mujoco.MjData) -> bool:
        """Hopper-v5's is_healthy: state_vector()[2:] inside (-100, 100), z and angle in range."""
        qpos, qvel = d.qpos, d.qvel
        z, angle = qpos[1], qpos[2]
        lo, hi = HOPPER_HEALTHY_STATE
        state_ok = lo < min(qpos[2:].min(), qvel.min()) and max(qpos[2:].max(), qvel.max()) < hi
        return bool(
            state_ok
            and HOPPER_HEALTHY_Z[0] < z < HOPPER_HEALTHY_Z[1]
            and HOPPER_HEALTHY_ANGLE[0] < angle < HOPPER_HEALTHY_ANGLE[1]
        )

    def _reset_one(self, i: int) -> np.ndarray:
        d, rng, s = self.datas[i], self.rngs[i], self.spec.reset_noise_scale
        mujoco.mj_resetData(self.model, d)
        qpos = self.init_qpos + rng.uniform(low=-s, high=s, size=self.nq)
        if self.spec.qvel_noise == "normal":
            qvel = self.init_qvel + s * rng.standard_normal(self.nv)
        else:
            qvel = self.init_qvel + rng.uniform(low=-s, high=s, size=self.nv)
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        mujoco.mj_forward(self.model, d)
        self.elapsed[i] = 0
        return self._get_obs(d)

    def reset(self) -> np.ndarray:
        """Reset every env; returns (n, obs_dim) float64."""
        for i in range(self.n_envs):
            self._obs[i] = self._reset_one(i)
        return self._obs.copy()

    def qpos(self) -> np.ndarray:
        """(n, nq) current qpos of every env (the state s_t the next action acts on)."""
        return np.stack([d.qpos.copy() for d in self.datas])

    def qvel(self) -> np.ndarray:
        """(n, nv) current qvel of every env."""
        return np.stack([d.qvel.copy() for d in self.datas])

    def set_states(self, states: np.ndarray) -> np.ndarray:
        """Put every env in an exact state (n, nq + 2 nv): qpos, qvel and qacc_warmstart, as ``qpos()``,
        ``qvel()`` and ``warmstart()`` read them; a fresh episode clock. Returns the (n, obs_dim)
        observations. With the same actions, ``step`` then repeats the trajectory bit for bit."""
        states = np.asarray(states, dtype=np.float64)
        if states.shape != (self.n_envs, self.nq + 2 * self.nv):
            raise ValueError(f"states must be ({self.n_envs}, {self.nq + 2 * self.nv}), got {states.shape}")
        nq, nv = self.nq, self.nv
        for i, d in enumerate(self.datas):
            mujoco.mj_resetData(self.model, d)
            d.qpos[:], d.qvel[:], d.qacc_warmstart[:] = states[i, :nq], states[i, nq : nq + nv], states[i, nq + nv :]
            self._obs[i] = self._get_obs(d)
        self.elapsed[:] = 0
        return self._obs.copy()

    def warmstart(self) -> np.ndarray:
        """(n, nv) the constraint solver's warm start (qacc_warmstart): with qpos and qvel, all the
        state mj_step reads for these models, so a trajectory replays exactly from it."""
        return np.stack([d.qacc_warmstart.copy() for d in self.datas])

    # -- stepping -----------------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> StepResult:
        """Apply (n, act_dim) actions (already clipped to the action box) for frame_skip physics steps."""
        m, fs = self.model, self.frame_skip
        n = self.n_envs
        actions = np.asarray(actions, dtype=np.float64)
        x_before = np.empty(n)
        qpos_after = np.empty((n, self.nq))
        obs = np.empty((n, self.obs_dim))
        terminated = np.zeros(n, dtype=bool)
        nq1 = self.nq - 1

        def run(lo: int, hi: int) -> None:
            for i in range(lo, hi):
                d = self.datas[i]
                x_before[i] = d.qpos[0]
                d.ctrl[:] = actions[i]
                mujoco.mj_step(m, d, nstep=fs)
                qpos_after[i] = d.qpos
                obs[i, :nq1] = d.qpos[1:]
                obs[i, nq1:] = d.qvel
                if self.spec.terminates:
                    terminated[i] = not self._healthy(d)

        if self._todo is None:
            run(0, n)
        else:
            self._todo.put(lambda: run(self._split, n))
            run(0, self._split)
            err = self._done.get()
            if err is not None:
                raise err
        if self.spec.obs_qvel_clip is not None:
            c = self.spec.obs_qvel_clip
            np.clip(obs[:, nq1:], -c, c, out=obs[:, nq1:])
        features = step_features(x_before, qpos_after, actions, self.dt)
        self.elapsed += 1
        truncated = (self.elapsed >= self.max_episode_steps) & ~terminated
        final_obs = obs.copy()
        done = terminated | truncated
        for i in np.flatnonzero(done):
            obs[i] = self._reset_one(int(i))
        self._obs = obs
        return StepResult(obs.copy(), features, terminated, truncated, final_obs)


def physics_rate(spec: EnvSpec | Task, seconds: float = 2.0, seed: int = 0) -> float:
    """Raw ``mj_step`` calls per second on one core, divided by frame_skip: the env-step ceiling."""
    import time

    if isinstance(spec, Task):
        spec = spec.env
    m = load_model(spec)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    ctrl = rng.uniform(-1, 1, size=(1000, m.nu))
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for k in range(1000):
            d.ctrl[:] = ctrl[k]
            mujoco.mj_step(m, d)
        n += 1000
        if spec.terminates and d.qpos[1] < 0.3:
            mujoco.mj_resetData(m, d)
    return n / (time.perf_counter() - t0) / spec.frame_skip
