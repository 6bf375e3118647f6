"""Every hyperparameter of curripo_core, as frozen dataclasses with the paper's defaults.

One docstring per field. Where the paper is silent the choice is recorded in docs/decisions.md.
``to_dict`` / ``from_dict`` give the JSON a run writes beside its results.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")


def to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-ready dict of a config dataclass (tuples become lists)."""
    return dataclasses.asdict(cfg)


def from_dict(cls: type[T], data: dict[str, Any]) -> T:
    """Build ``cls`` from ``data``; unknown keys are an error that names them and the valid ones."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s) {unknown}; valid fields: {sorted(names)}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            v = data[f.name]
            kwargs[f.name] = tuple(v) if isinstance(v, list) else v
    return cls(**kwargs)


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


@dataclass(frozen=True)
class PPOConfig:
    """PPO shared by every method (paper, Implementation Details)."""

    n_envs: int = 8
    """parallel environments stepped in one process."""
    n_steps: int = 256
    """rollout length per env; a rollout is n_envs * n_steps transitions."""
    n_epochs: int = 10
    """passes over each rollout."""
    learning_rate: float = 3e-4
    """Adam step size."""
    adam_eps: float = 1e-5
    """Adam epsilon (CleanRL / SB3 PPO)."""
    gamma: float = 0.99
    """discount."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_range: float = 0.2
    """PPO ratio clip."""
    minibatch_size: int = 64
    """transitions per gradient step (paper silent; docs/decisions.md)."""
    vf_coef: float = 0.5
    """value-loss weight."""
    ent_coef: float = 0.0
    """entropy bonus weight (SB3 default 0)."""
    max_grad_norm: float = 0.5
    """global gradient-norm clip."""
    target_kl: float | None = 0.02
    """stop the epoch loop once a minibatch's approx_kl exceeds 1.5 * target_kl (SB3 rule); None disables."""
    hidden: int = 64
    """width of the two tanh hidden layers of actor and critic."""
    init_log_std: float = 0.0
    """initial state-independent log std of the Gaussian policy."""
    norm_obs: bool = True
    """running observation normalisation (kept in the checkpoint)."""
    obs_clip: float = 10.0
    """clip of normalised observations."""
    kl_beta: float = 0.0
    """beta of Eq. (stage): weight of the KL penalty to the frozen reference policy."""
    kl_mode: str = "logratio"
    """'logratio': beta*(log pi - log pi_ref) subtracted from the reward (RLHF form);
    'loss': beta * analytic KL(pi || pi_ref) added to the PPO loss. docs/decisions.md says which and why."""
    env_threads: int = 2
    """threads stepping the physics (mj_step releases the GIL); results do not depend on it."""
    rnd_coef: float = 0.0
    """weight of the RND intrinsic reward (RM+RND uses 1.0)."""
    rnd_hidden: int = 256
    """width of RND target/predictor MLPs."""
    rnd_features: int = 64
    """output size of RND networks."""
    rnd_lr: float = 1e-4
    """Adam step size of the RND predictor."""

    def __post_init__(self) -> None:
        batch = self.n_envs * self.n_steps
        _check(self.n_envs > 0 and self.n_steps > 0, "n_envs and n_steps must be positive")
        _check(0 < self.minibatch_size <= batch, f"minibatch_size must be in 1..{batch} (n_envs*n_steps)")
        _check(0 < self.gamma <= 1 and 0 <= self.gae_lambda <= 1, "gamma in (0,1], gae_lambda in [0,1]")
        _check(self.kl_mode in ("logratio", "loss"), "kl_mode must be 'logratio' or 'loss'")
        _check(self.kl_beta >= 0 and self.rnd_coef >= 0, "kl_beta and rnd_coef must be >= 0")
        _check(self.target_kl is None or self.target_kl > 0, "target_kl must be positive or None")

    @property
    def batch_size(self) -> int:
        return self.n_envs * self.n_steps


POOL_PPO = PPOConfig(init_log_std=-2.0, gamma=0.98, gae_lambda=0.92, clip_range=0.1, learning_rate=1e-4, n_epochs=20)
"""PPO of the pool policies (paper silent): a small initial std (e^-2), shorter horizon, smaller steps
and more epochs, as rl-zoo's tuned HalfCheetah PPO. Measured (docs/decisions.md): with r = v it reaches
4.3 m/s median segment velocity in 600K steps, where the shared PPOConfig() stalls near 1.8 m/s."""


@dataclass(frozen=True)
class PoolConfig:
    """The behaviour pool D (paper, Datasets)."""

    n_policies: int = 10
    """PPO policies with different seeds and target speeds."""
    steps_per_policy: int = 600_000
    """PPO env steps per pool policy (paper 600K)."""
    n_checkpoints: int = 9
    """checkpoints along each policy's training whose trajectories enter the pool."""
    steps_per_checkpoint: int = 2_000
    """env steps collected from each checkpoint (stochastic policy)."""
    random_steps: int = 16_000
    """env steps of the uniform random policy added to the pool."""
    segment_len: int = 25
    """steps per segment L."""
    seed: int = 0
    """base seed; policy i trains with seed + i."""
    chain: bool = False
    """warm-start policy i from policy i-1's final weights (targets in increasing order), so a short
    per-policy budget still reaches fast gaits; False = each policy from scratch (paper)."""
    ppo: PPOConfig = POOL_PPO
    """PPO settings of the pool policies (part of the cache key)."""
    episode_steps: int = 1000
    """steps each collection env runs from its reset: whole 1000-step episodes (gymnasium's limit), so a
    checkpoint's segments show its steady gait, not only the start-up transient after a reset."""
    noise_stds: tuple[float, ...] = ()
    """per checkpoint, one more whole episode for each of these action-noise stds (the policy's mean plus
    N(0, std) noise, clipped): the high-effort actions PPO from pi_0 takes, so reward models see them."""
    bin_cap: int | None = None
    """after the build, keep at most this many policy segments per coverage bin (seeded draw; the bins of
    pool.coverage_edges plus one below and one above); None keeps every segment."""
    min_bin_segments: int = 0
    """the coverage rule's floor on the segments of every bin (pool.coverage); the share floor is fixed."""

    def __post_init__(self) -> None:
        _check(self.n_policies >= 1 and self.n_checkpoints >= 1, "need at least one policy and checkpoint")
        _check(self.segment_len >= 1, "segment_len must be positive")
        _check(self.steps_per_policy >= 2048, "steps_per_policy must be at least one rollout (2048)")
        _check(self.episode_steps >= self.segment_len, "episode_steps must hold at least one segment")
        _check(self.bin_cap is None or self.bin_cap >= 1, "bin_cap must be positive or None")
        _check(all(x > 0 for x in self.noise_stds), "noise_stds must be positive")


POOL_PROFILES: dict[str, PoolConfig] = {
    "paper": PoolConfig(steps_per_checkpoint=4_000, noise_stds=(0.5, 1.0, 1.5, 2.0), bin_cap=550, min_bin_segments=100),
    # seconds: two short policies, for smoke tests of the whole pipeline (not for experiments).
    "tiny": PoolConfig(
        n_policies=2,
        steps_per_policy=4096,
        n_checkpoints=2,
        steps_per_checkpoint=800,
        random_steps=800,
        episode_steps=100,
        noise_stds=(1.0,),
    ),
}


@dataclass(frozen=True)
class TeacherConfig:
    """Scripted teachers over segment pairs (Appendix A, Table 'B-Pref noise')."""

    myopic_gamma: float = 0.9
    """weights gamma^(L-t) of the noisy teacher's segment return."""
    skip: float = 0.1
    """skip a query if both returns < skip * mean pool return."""
    equal: float = 0.1
    """label 0.5 if |dR| < equal * mean pool return."""
    rationality: float = 12.0
    """y ~ Bernoulli(sigmoid(rationality * dR))."""
    flip: float = 0.1
    """probability of flipping a hard label."""


MAX_ENSEMBLE = 16
"""most reward models per user a bank holds (each costs a member of the batched network)."""


@dataclass(frozen=True)
class BankConfig:
    """Bradley-Terry reward-model bank, one MLP per user, trained as one batched network."""

    hidden: int = 32
    """width of each user's MLP (docs/decisions.md)."""
    n_layers: int = 2
    """hidden layers (LeakyReLU)."""
    pairs_per_user: int = 4000
    """labelled segment pairs drawn per user (train + held-out)."""
    held_out: float = 0.2
    """fraction of each user's pairs held out for accuracy."""
    batch_pairs: int = 32
    """pairs per user per gradient step."""
    learning_rate: float = 3e-3
    """Adam step size."""
    weight_decay: float = 0.0
    """Adam weight decay."""
    max_steps: int = 3000
    """cap on gradient steps."""
    eval_every: int = 100
    """steps between held-out evaluations."""
    target_accuracy: float = 0.9
    """held-out accuracy against oracle labels every user should reach (paper assumption)."""
    stop: str = "plateau"
    """'plateau': train each user until its held-out accuracy has not improved for ``patience``
    evaluations and keep its best evaluation's weights (docs/decisions.md: measured better at policy
    level); 'target': freeze a user at the first evaluation that reaches target_accuracy (the paper's rule)."""
    patience: int = 5
    """evaluations without a held-out improvement before a user is frozen under stop='plateau'."""
    ensemble: int = 1
    """reward models per user (K): each fitted on the same labels from its own initialisation, held-out
    split and batches, in the same batched network (member u*K + k is user u's k-th); their spread is
    where a user's labels say nothing (TraversalConfig.lcb_kappa reads it). 1: the paper's single model."""

    def __post_init__(self) -> None:
        _check(0 < self.held_out < 1, "held_out must be in (0, 1)")
        _check(self.stop in ("target", "plateau"), "stop must be 'target' or 'plateau'")
        _check(self.patience >= 1, "patience must be at least 1")
        _check(self.hidden > 0 and self.n_layers > 0, "hidden and n_layers must be positive")
        _check(1 <= self.ensemble <= MAX_ENSEMBLE, f"ensemble must be in [1, {MAX_ENSEMBLE}]")


@dataclass(frozen=True)
class EvalConfig:
    """Ground-truth satisfaction G_u (paper, Evaluation Metrics)."""

    episodes: int = 10
    """fresh stochastic episodes per policy."""
    horizon: int = 1000
    """steps per episode; steps after a termination count 0."""
    deterministic: bool = False
    """evaluate the mean action instead of sampling."""
