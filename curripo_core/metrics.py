"""Ground-truth evaluation: per-user satisfaction G_u and the population welfare criteria.

* G_u(pi) (paper, Evaluation Metrics): the temporal average of g_u(d_t) (Eq. per-step-utility)
  over fresh rollouts; here over the full horizon T, with steps after a termination counting 0.
* W_util, W_nash, W_egal (Appendix, Metrics, Eq. welfare).
* Policy-level agreement of the bank with G over a run's checkpoints (``policy_agreement``).
"""

from __future__ import annotations

import math

import numpy as np

from curripo_core.traversal import serve
from curripo_core.users import Population


def satisfaction(pop: Population, features: np.ndarray, alive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """G_u and its standard error over episodes, both (N,) float64.

    ``features`` (E, T, F) are rollouts shared by every user (one policy evaluated for all), or
    (N, E, T, F) one set of rollouts per user (user u's own policy pi_u). ``alive`` (E, T) or
    (N, E, T) bool: steps where it is False count g = 0 (falling is never rewarded) whatever
    their features hold. Per episode G = (1/T) sum_t alive_t g_u(d_t); G_u is the mean over
    episodes and se = std(ddof=1) / sqrt(E), 0 when E == 1.
    """
    x = np.asarray(features, dtype=np.float64)
    a = np.asarray(alive)
    nf = pop.n_features
    if a.dtype != np.bool_:
        raise ValueError(f"alive must be a bool array, got dtype {a.dtype}")
    if x.ndim == 3:
        if x.shape[2] != nf or a.shape != x.shape[:2]:
            raise ValueError(
                f"shared rollouts need features (E, T, {nf}) and alive (E, T); got {x.shape} and {a.shape}"
            )
        g = pop.utility(np.where(a[..., None], x, 0.0))  # (N, E, T)
        g = np.where(a[None], g, 0.0)
    elif x.ndim == 4:
        if x.shape[0] != pop.n_users or x.shape[3] != nf or a.shape != x.shape[:3]:
            raise ValueError(
                f"per-user rollouts need features ({pop.n_users}, E, T, {nf}) and alive "
                f"({pop.n_users}, E, T); got {x.shape} and {a.shape}"
            )
        xs = np.where(a[..., None], x, 0.0)
        g = np.stack([pop.select(u).utility(xs[u])[0] for u in range(pop.n_users)])
        g = np.where(a, g, 0.0)
    else:
        raise ValueError(f"features must be (E, T, F) or (N, E, T, F), got shape {x.shape}")
    n_ep, horizon = g.shape[1], g.shape[2]
    if n_ep < 1 or horizon < 1:
        raise ValueError(f"need at least one episode and one step, got E={n_ep}, T={horizon}")
    per_episode = g.mean(axis=2)  # (N, E): average over the full horizon T
    G = per_episode.mean(axis=1)
    if n_ep == 1:
        se = np.zeros_like(G)
    else:
        se = per_episode.std(axis=1, ddof=1) / np.sqrt(n_ep)
    return G, se


def welfare(G: np.ndarray) -> dict[str, float]:
    """Eq. welfare: W_util = mean G_u, W_nash = (prod G_u)^(1/N) (log space; exactly 0 if any
    G_u = 0), W_egal = min G_u. G: (N,) non-negative finite satisfactions."""
    g = np.asarray(G, dtype=np.float64)
    if g.ndim != 1 or g.size == 0:
        raise ValueError(f"G must be a non-empty 1-D array of per-user satisfactions, got shape {g.shape}")
    if not np.all(np.isfinite(g)) or np.any(g < 0):
        raise ValueError("G must be finite and >= 0 (satisfactions are averages of g_u in [0, 1])")
    if np.any(g == 0):
        nash = 0.0
    else:
        nash = float(np.exp(np.mean(np.log(g))))
    return {"W_util": float(g.mean()), "W_nash": nash, "W_egal": float(g.min())}


def rollout_episodes(
    task, act_fn, episodes: int, horizon: int, seed: int, record: bool = False
) -> tuple[np.ndarray, ...]:
    """Run ``episodes`` fresh episodes of ``horizon`` steps at once; ``act_fn(obs (E, D)) -> (E, A)``.

    Returns the task's features (E, T, F) and ``alive`` (E, T): False from the step after a
    termination on (the env is not restarted for evaluation purposes; those steps count 0).
    With ``record`` also the observations (E, T, D), applied actions (E, T, A) and the MuJoCo qpos of each
    step's state s_t (E, T, nq, to replay a step on screen), float32.
    """
    from curripo_core.vecenv import VecEnv

    env = VecEnv(task, episodes, seed=seed, max_episode_steps=max(horizon, 1), threads=2)
    obs = env.reset()
    idx = list(task.feature_index)
    feats = np.zeros((episodes, horizon, task.n_features))
    alive = np.zeros((episodes, horizon), dtype=bool)
    if record:
        obs_buf = np.zeros((episodes, horizon, env.obs_dim), np.float32)
        act_buf = np.zeros((episodes, horizon, env.act_dim), np.float32)
        qpos_buf = np.zeros((episodes, horizon, env.nq), np.float32)
    living = np.ones(episodes, dtype=bool)
    for t in range(horizon):
        act = np.clip(act_fn(obs), -1.0, 1.0)
        if record:
            obs_buf[:, t], act_buf[:, t], qpos_buf[:, t] = obs, act, env.qpos()
        res = env.step(act)
        alive[:, t] = living
        feats[:, t] = res.features[:, idx]
        living &= ~res.terminated
        obs = res.obs
    env.close()
    if record:
        return feats, alive, obs_buf, act_buf, qpos_buf
    return feats, alive


def evaluate_policy(
    task, policy, pop: Population, episodes: int = 10, horizon: int = 1000, seed: int = 0, deterministic: bool = False
) -> tuple[np.ndarray, np.ndarray, dict]:
    """G_u(pi) for every user of ``pop`` from the same fresh stochastic rollouts of ``policy``.

    Returns (G (N,), se (N,), info) where info holds the rollouts' mean velocity and alive fraction.
    """
    rng = np.random.default_rng(seed + 12345)
    feats, alive = rollout_episodes(
        task, lambda o: policy.act(o, rng, deterministic=deterministic), episodes, horizon, seed
    )
    G, se = satisfaction(pop, feats, alive)
    v = feats[..., 0][alive]
    info = {"mean_velocity": float(v.mean()) if v.size else 0.0, "alive_fraction": float(alive.mean())}
    return G, se, info


def rank(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n of a 1-D array, ties sharing their average rank (as scipy.stats.rankdata)."""
    x = np.asarray(x, np.float64)
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inv, weights=ranks)
    return sums[inv] / counts[inv]


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation of two 1-D arrays; NaN when either is constant or shorter than 2."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) != len(b):
        raise ValueError(f"spearman needs arrays of one length, got {len(a)} and {len(b)}")
    if len(a) < 2:
        return float("nan")
    ra, rb = rank(a) - (len(a) + 1) / 2, rank(b) - (len(b) + 1) / 2
    den = math.sqrt(float(ra @ ra) * float(rb @ rb))
    return float(ra @ rb) / den if den > 0 else float("nan")


def policy_agreement(comp: np.ndarray, G: np.ndarray) -> dict:
    """Policy-level agreement of the bank with the truth over a run's checkpoints (P, N tables).

    Per user u: Spearman's rho across the P checkpoints between comp[:, u] (what u's reward model
    believes) and G[:, u] (u's ground-truth satisfaction), NaN where either column is constant (e.g.
    G = 0 on every checkpoint). Also the serving regret max_w G[w, u] - G[argmax_w comp[w, u], u]:
    what serving by the bank (Eq. serve, ties to the most recent) loses against serving by the truth.
    ``mean`` / ``worst`` are over the users with a defined rho (``defined`` counts them).
    """
    comp, G = np.asarray(comp, np.float64), np.asarray(G, np.float64)
    if comp.shape != G.shape or comp.ndim != 2:
        raise ValueError(f"comp and G must be (checkpoints, users) tables of one shape, got {comp.shape}, {G.shape}")
    p, n = comp.shape
    rho = np.array([spearman(comp[:, u], G[:, u]) for u in range(n)])
    served = serve(comp)
    regret = G.max(axis=0) - G[served, np.arange(n)]
    ok = np.isfinite(rho)
    worst = int(np.flatnonzero(ok)[np.argmin(rho[ok])]) if ok.any() else None
    return {
        "per_user": [None if not np.isfinite(r) else round(float(r), 4) for r in rho],
        "mean": round(float(rho[ok].mean()), 4) if ok.any() else None,
        "worst": None if worst is None else round(float(rho[worst]), 4),
        "worst_user": worst,
        "defined": int(ok.sum()),
        "checkpoints": int(p),
        "serve_regret": [round(float(r), 4) for r in regret],
        "mean_serve_regret": round(float(regret.mean()), 4),
    }
