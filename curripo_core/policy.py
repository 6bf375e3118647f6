"""Actor-critic MLPs in plain numpy, the observation normaliser, and checkpoints.

Why numpy and not torch modules: PPO's cost on these 2-core machines is the per-call overhead of
hundreds of tiny (64-row) gradient steps per rollout, not arithmetic. All parameters of actor and
critic live in ONE flat float32 vector ``theta`` with named views, so inference in the rollout is
six small matmuls and an Adam step is four vector ops; ``ppo.py`` writes the analytic gradient into a
flat buffer of the same layout (checked against torch autograd in tests/core/test_ppo.py).

Policy: Gaussian with mean ``actor(norm(s))`` and a state-independent log std; two tanh hidden
layers of width ``hidden`` for actor and critic (paper: width 64). Initialisation as CleanRL /
SB3: orthogonal, gain sqrt(2) on hidden layers, 0.01 on the policy head, 1 on the value head.

A checkpoint is one safetensors file: the weights, the normaliser, the config JSON and a schema
version; tensors only, nothing executable. ``load_checkpoint`` -> identical actions.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .config import PPOConfig

SCHEMA_VERSION = 1
LOG_2PI = math.log(2.0 * math.pi)


class RunningMeanStd:
    """Running mean / variance of observations (parallel Welford, as SB3's RunningMeanStd)."""

    def __init__(self, dim: int, epsilon: float = 1e-4):
        self.mean = np.zeros(dim, dtype=np.float64)
        self.var = np.ones(dim, dtype=np.float64)
        self.count = float(epsilon)

    def update(self, x: np.ndarray) -> None:
        bmean, bvar, bcount = x.mean(axis=0), x.var(axis=0), x.shape[0]
        delta = bmean - self.mean
        tot = self.count + bcount
        self.mean = self.mean + delta * bcount / tot
        m2 = self.var * self.count + bvar * bcount + delta**2 * self.count * bcount / tot
        self.var = m2 / tot
        self.count = tot

    def copy(self) -> RunningMeanStd:
        r = RunningMeanStd(self.mean.shape[0])
        r.mean, r.var, r.count = self.mean.copy(), self.var.copy(), self.count
        return r


def _layout(obs_dim: int, act_dim: int, hidden: int) -> dict[str, tuple[int, ...]]:
    h = hidden
    return {
        "actor.w1": (obs_dim, h),
        "actor.b1": (h,),
        "actor.w2": (h, h),
        "actor.b2": (h,),
        "actor.w3": (h, act_dim),
        "actor.b3": (act_dim,),
        "log_std": (act_dim,),
        "critic.w1": (obs_dim, h),
        "critic.b1": (h,),
        "critic.w2": (h, h),
        "critic.b2": (h,),
        "critic.w3": (h, 1),
        "critic.b3": (1,),
    }


def flat_views(flat: np.ndarray, layout: dict[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
    """Named reshaped views into a flat vector laid out as ``layout`` (writes go through)."""
    views, off = {}, 0
    for name, shape in layout.items():
        n = int(np.prod(shape))
        views[name] = flat[off : off + n].reshape(shape)
        off += n
    return views


def _orthogonal(rng: np.random.Generator, shape: tuple[int, int], gain: float) -> np.ndarray:
    rows, cols = shape
    a = rng.standard_normal((max(rows, cols), min(rows, cols)))
    q, r = np.linalg.qr(a)
    q = q * np.sign(np.diag(r))
    if rows < cols:
        q = q.T
    return gain * q[:rows, :cols]


@dataclass
class ActorOut:
    mu: np.ndarray
    h1: np.ndarray
    h2: np.ndarray


class ActorCritic:
    """Gaussian actor + value critic over normalised observations; parameters in one flat vector."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: int = 64,
        seed: int = 0,
        init_log_std: float = 0.0,
        norm_obs: bool = True,
        obs_clip: float = 10.0,
    ):
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, hidden
        self.norm_obs, self.obs_clip = norm_obs, obs_clip
        self.layout = _layout(obs_dim, act_dim, hidden)
        self.n_params = sum(int(np.prod(s)) for s in self.layout.values())
        self.theta = np.zeros(self.n_params, dtype=np.float32)
        self.p = flat_views(self.theta, self.layout)
        rng = np.random.default_rng(seed)
        g = math.sqrt(2.0)
        for net, head_gain in (("actor", 0.01), ("critic", 1.0)):
            self.p[f"{net}.w1"][:] = _orthogonal(rng, self.p[f"{net}.w1"].shape, g)
            self.p[f"{net}.w2"][:] = _orthogonal(rng, self.p[f"{net}.w2"].shape, g)
            self.p[f"{net}.w3"][:] = _orthogonal(rng, self.p[f"{net}.w3"].shape, head_gain)
        self.p["log_std"][:] = init_log_std
        self.obs_rms = RunningMeanStd(obs_dim)

    # -- observation normalisation ----------------------------------------------------------
    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """float32 normalised (and clipped) observations, with the current statistics."""
        if not self.norm_obs:
            return np.asarray(obs, dtype=np.float32)
        z = (obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + 1e-8)
        return np.clip(z, -self.obs_clip, self.obs_clip).astype(np.float32)

    # -- networks ---------------------------------------------------------------------------------
    def actor(self, x: np.ndarray) -> ActorOut:
        p = self.p
        h1 = np.tanh(x @ p["actor.w1"] + p["actor.b1"])
        h2 = np.tanh(h1 @ p["actor.w2"] + p["actor.b2"])
        return ActorOut(h2 @ p["actor.w3"] + p["actor.b3"], h1, h2)

    def critic_hidden(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = self.p
        c1 = np.tanh(x @ p["critic.w1"] + p["critic.b1"])
        c2 = np.tanh(c1 @ p["critic.w2"] + p["critic.b2"])
        return (c2 @ p["critic.w3"])[:, 0] + p["critic.b3"][0], c1, c2

    def value(self, x: np.ndarray) -> np.ndarray:
        return self.critic_hidden(x)[0]

    @property
    def log_std(self) -> np.ndarray:
        return self.p["log_std"]

    def log_prob(self, x: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """log pi(a | s) of the unsquashed Gaussian, for normalised obs ``x``."""
        return gaussian_log_prob(self.actor(x).mu, self.log_std, actions)

    # -- acting ---------------------------------------------------------------------------------
    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None, deterministic: bool = False) -> np.ndarray:
        """Actions for raw observations (n, obs_dim), clipped to the [-1, 1] action box."""
        obs = np.atleast_2d(np.asarray(obs, dtype=np.float64))
        if obs.shape[1] != self.obs_dim:
            raise ValueError(f"observation has {obs.shape[1]} entries, this policy takes {self.obs_dim}")
        return box_action(self.actor(self.normalize(obs)).mu, np.exp(self.log_std), rng, deterministic)

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "p"}  # the views are rebuilt from theta

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if not self.theta.flags.writeable:  # a zero-copy array from Ray's object store is read-only
            self.theta = self.theta.copy()
        self.p = flat_views(self.theta, self.layout)

    def copy(self) -> ActorCritic:
        c = ActorCritic.__new__(ActorCritic)
        c.__dict__.update(self.__dict__)
        c.theta = self.theta.copy()
        c.p = flat_views(c.theta, c.layout)
        c.obs_rms = self.obs_rms.copy()
        return c

    def config(self) -> dict:
        return {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "hidden": self.hidden,
            "norm_obs": self.norm_obs,
            "obs_clip": self.obs_clip,
        }


class ServedPolicy:
    """A frozen, read-only copy of a policy for serving: the normaliser folded into a scale and
    shift, the actor's weights as contiguous float32 arrays, nothing else. Gives exactly
    ``ActorCritic.act``'s actions (tested) at about half its per-call cost for one observation."""

    def __init__(self, policy: ActorCritic):
        self.obs_dim, self.act_dim = policy.obs_dim, policy.act_dim
        if policy.norm_obs:
            self.shift = policy.obs_rms.mean.copy()
            self.scale = 1.0 / np.sqrt(policy.obs_rms.var + 1e-8)
        else:
            self.shift, self.scale = np.zeros(policy.obs_dim), np.ones(policy.obs_dim)
        self.clip = float(policy.obs_clip) if policy.norm_obs else np.inf
        p = policy.p
        self.w = [
            np.array(p[f"actor.{k}"], dtype=np.float32, order="C", copy=True)
            for k in ("w1", "b1", "w2", "b2", "w3", "b3")
        ]
        self.std = np.exp(np.asarray(policy.log_std, dtype=np.float32))
        for a in (self.shift, self.scale, self.std, *self.w):
            a.setflags(write=False)

    def mean(self, obs: np.ndarray) -> np.ndarray:
        """The Gaussian's mean (float32, before the action box) for raw float64 observations (n, obs_dim)."""
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"observations must be (n, {self.obs_dim}), got {obs.shape}")
        z = (obs - self.shift) * self.scale
        np.minimum(np.maximum(z, -self.clip, out=z), self.clip, out=z)
        w1, b1, w2, b2, w3, b3 = self.w
        x = z.astype(np.float32)
        h = np.tanh(x @ w1 + b1)
        h = np.tanh(h @ w2 + b2)
        return h @ w3 + b3

    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None, deterministic: bool = True) -> np.ndarray:
        """Actions for raw float64 observations (n, obs_dim), clipped to [-1, 1] (as ActorCritic.act)."""
        return box_action(self.mean(obs), self.std, rng, deterministic)


def box_action(
    mu: np.ndarray, std: np.ndarray, rng: np.random.Generator | None, deterministic: bool
) -> np.ndarray:  # fmt: skip
    """The action of a Gaussian policy from its float32 mean: the mean itself, or (``deterministic=False``) a
    sample mu + std * eps with eps drawn from ``rng`` in float64 and rounded to float32; then the [-1, 1] box."""
    if not deterministic:
        if rng is None:
            raise ValueError("a stochastic action needs an rng (or deterministic=True)")
        mu = mu + std * rng.standard_normal(mu.shape).astype(np.float32)
    return np.minimum(np.maximum(mu, -1.0, out=mu), 1.0, out=mu)


def gaussian_log_prob(mu: np.ndarray, log_std: np.ndarray, actions: np.ndarray) -> np.ndarray:
    z = (actions - mu) * np.exp(-log_std)
    return -0.5 * np.sum(z * z, axis=1) - np.sum(log_std) - 0.5 * LOG_2PI * mu.shape[1]


def gaussian_kl(mu: np.ndarray, log_std: np.ndarray, mu_ref: np.ndarray, log_std_ref: np.ndarray) -> np.ndarray:
    """Analytic KL(N(mu, s^2) || N(mu_ref, s_ref^2)) per row, summed over action dims."""
    var, var_ref = np.exp(2 * log_std), np.exp(2 * log_std_ref)
    kl = log_std_ref - log_std + (var + (mu - mu_ref) ** 2) / (2.0 * var_ref) - 0.5
    return np.sum(kl, axis=1)


# -- checkpoints ---------------------------------------------------------------------------------
def save_checkpoint(path, policy: ActorCritic, meta: dict | None = None) -> None:
    """Write the policy (weights, value, normaliser, config, schema version) as one safetensors file,
    atomically and byte-stable (atomic.atomic_save_safetensors): a reader never sees half a checkpoint."""
    from .atomic import atomic_save_safetensors

    tensors = {name: np.ascontiguousarray(v) for name, v in policy.p.items()}
    tensors["obs_rms.mean"] = policy.obs_rms.mean.copy()
    tensors["obs_rms.var"] = policy.obs_rms.var.copy()
    tensors["obs_rms.count"] = np.array([policy.obs_rms.count], dtype=np.float64)
    metadata = {
        "schema_version": str(SCHEMA_VERSION),
        "format": "curripo.policy",
        "config": json.dumps(policy.config()),
        "meta": json.dumps(meta or {}),
    }
    atomic_save_safetensors(path, tensors, metadata)


def load_checkpoint(path) -> tuple[ActorCritic, dict]:
    """Read a checkpoint written by ``save_checkpoint``; returns (policy, meta)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="numpy") as f:
        md = f.metadata() or {}
        if md.get("format") != "curripo.policy":
            raise ValueError(f"{path} is not a curripo policy checkpoint")
        version = int(md.get("schema_version", -1))
        if version != SCHEMA_VERSION:
            raise ValueError(f"{path} has checkpoint schema {version}; this curripo reads schema {SCHEMA_VERSION}")
        cfg = json.loads(md["config"])
        pol = ActorCritic(
            cfg["obs_dim"], cfg["act_dim"], cfg["hidden"], norm_obs=cfg["norm_obs"], obs_clip=cfg["obs_clip"]
        )
        for name in pol.layout:
            pol.p[name][:] = f.get_tensor(name)
        pol.obs_rms.mean = f.get_tensor("obs_rms.mean").astype(np.float64)
        pol.obs_rms.var = f.get_tensor("obs_rms.var").astype(np.float64)
        pol.obs_rms.count = float(f.get_tensor("obs_rms.count")[0])
        return pol, json.loads(md["meta"])


def make_pi0(obs_dim: int, act_dim: int, ppo_cfg: PPOConfig, seed: int) -> ActorCritic:
    """pi_0: a randomly initialised policy, fixed per run (the same for every method of a seed)."""
    return ActorCritic(
        obs_dim,
        act_dim,
        ppo_cfg.hidden,
        seed=10_007 * (seed + 1),
        init_log_std=ppo_cfg.init_log_std,
        norm_obs=ppo_cfg.norm_obs,
        obs_clip=ppo_cfg.obs_clip,
    )
