"""The four tasks of the paper: HC-1D, HC-2D (HalfCheetah-v5), H-1D, H-2D (Hopper-v5).

A task names its gymnasium env, the MuJoCo model behind it, the behavioural feature vector d_t a
user's utility is defined over, and the ranges users are drawn from. Features per step t (the
transition s_t -> s_{t+1} under a_t):

* ``velocity``: forward x-velocity of the torso, (x_{t+1} - x_t) / dt, exactly the env's ``x_velocity``;
* ``energy``  (HC-2D): control effort sum(a_t^2) of the applied (clipped) action, as MO-Gymnasium;
* ``height``  (H-2D):  torso z, qpos[1] after the step.

The env's own reward is never used to learn a user's policy.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import cache

import numpy as np

FEATURES = ("velocity", "energy", "height")


@dataclass(frozen=True)
class EnvSpec:
    """What a MuJoCo locomotion env is, as far as we step it ourselves."""

    env_id: str
    """gymnasium id (v5), used for the equality test and the SB3 peer."""
    xml_file: str
    """model file in gymnasium's assets directory."""
    frame_skip: int
    """physics steps per env step (HalfCheetah 5, Hopper 4)."""
    reset_noise_scale: float
    """half-width of the uniform qpos noise at reset (and qvel noise scale)."""
    qvel_noise: str
    """'normal' (HalfCheetah: qvel ~ scale * N(0,1)) or 'uniform' (Hopper: U(-scale, scale))."""
    obs_qvel_clip: float | None
    """Hopper clips qvel to +-10 in its observation; HalfCheetah does not."""
    terminates: bool
    """Hopper terminates when unhealthy; HalfCheetah never terminates."""
    max_episode_steps: int = 1000
    """gymnasium's TimeLimit for both envs."""


HALF_CHEETAH = EnvSpec("HalfCheetah-v5", "half_cheetah.xml", 5, 0.1, "normal", None, False)
HOPPER = EnvSpec("Hopper-v5", "hopper.xml", 4, 5e-3, "uniform", 10.0, True)

# Hopper-v5 health limits (gymnasium defaults).
HOPPER_HEALTHY_Z = (0.7, float("inf"))
HOPPER_HEALTHY_ANGLE = (-0.2, 0.2)
HOPPER_HEALTHY_STATE = (-100.0, 100.0)


@dataclass(frozen=True)
class Task:
    """A personalisation task: an env and the features users care about."""

    name: str
    """one of hc-1d, hc-2d, h-1d, h-2d."""
    env: EnvSpec
    """the MuJoCo env stepped for this task."""
    features: tuple[str, ...]
    """names of d_t, velocity first."""
    user_ranges: tuple[tuple[float, float], ...]
    """per feature, the interval user targets c_u are drawn from (2-D: further cut to the pool's feasible region)."""
    eta: tuple[float, ...]
    """per-feature tolerance eta of g_u (Eq. per-step-utility); see docs/decisions.md."""
    bandwidth: float = 1.0
    """bandwidth b of g_u."""
    pool_targets: tuple[float, ...] = field(default=())
    """target speeds of the pool's 10 PPO policies (Datasets paragraph)."""
    pool_energy_targets: tuple[float, ...] = field(default=())
    """per entry e_c, one more pool policy per target speed whose reward also asks for control effort
    sum(a^2) = e_c (pool.pool_policies): the fast, high-effort gaits that PPO on a learned reward finds
    and the pool's speed-only policies never show (docs/decisions.md, Pool). Empty: speed targets only."""

    @property
    def n_features(self) -> int:
        return len(self.features)

    @property
    def feature_index(self) -> tuple[int, ...]:
        """Positions of this task's features in the full (velocity, energy, height) vector."""
        return tuple(FEATURES.index(f) for f in self.features)


_HC_TARGETS = tuple(np.round(np.linspace(0.5, 6.5, 10), 3).tolist())
_H_TARGETS = tuple(np.round(np.linspace(0.25, 3.0, 10), 3).tolist())
_HC_EFFORT = (5.5,)

TASKS: dict[str, Task] = {
    "hc-1d": Task("hc-1d", HALF_CHEETAH, ("velocity",), ((0.0, 5.0),), (0.5,), 1.0, _HC_TARGETS, _HC_EFFORT),
    "hc-2d": Task(
        "hc-2d",
        HALF_CHEETAH,
        ("velocity", "energy"),
        ((0.0, 5.0), (0.0, 6.0)),
        (0.5, 0.5),
        1.0,
        _HC_TARGETS,
        _HC_EFFORT,
    ),
    "h-1d": Task("h-1d", HOPPER, ("velocity",), ((0.0, 2.5),), (0.25,), 1.0, _H_TARGETS),
    "h-2d": Task("h-2d", HOPPER, ("velocity", "height"), ((0.0, 2.5), (0.7, 1.6)), (0.25, 0.05), 1.0, _H_TARGETS),
}


def get_task(name: str) -> Task:
    """The task called ``name`` (case-insensitive); a clear error lists the known ones."""
    key = name.lower().replace("_", "-")
    if key not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose one of {', '.join(TASKS)}")
    return TASKS[key]


def assets_dir() -> str:
    import gymnasium

    return os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets")


@cache
def _model_path(xml_file: str) -> str:
    return os.path.join(assets_dir(), xml_file)


def load_model(spec: EnvSpec):
    """A fresh MjModel of the env (the same XML gymnasium loads)."""
    import mujoco

    return mujoco.MjModel.from_xml_path(_model_path(spec.xml_file))


def step_features(x_before: np.ndarray, qpos_after: np.ndarray, action: np.ndarray, dt: float) -> np.ndarray:
    """Full feature vector (velocity, energy, height) per env for one step; shape (n, 3).

    ``x_before`` (n,), ``qpos_after`` (n, nq), ``action`` (n, nu) the applied (clipped) action.
    """
    vel = (qpos_after[:, 0] - x_before) / dt
    energy = np.sum(np.square(action), axis=1)
    height = qpos_after[:, 1]
    return np.stack([vel, energy, height], axis=1)
