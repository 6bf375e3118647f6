"""CurriPO: probe-driven reward traversal (paper, Method, "CurriPO: Probe-Driven Reward Traversal").

The pieces, in the paper's names:

* the wake W_k: a tree of checkpoints (:class:`WakeNode`), pi_0 at its root;
* ``comp[w, u]`` (Eq. comp): pool percentile of checkpoint w's probe segments under user u's model;
* ``coverage(comp)`` (Eq. coverage): C_k(u) = max over the wake;
* :func:`select_next` (Eq. pick + the reuse rule + the Chain ablation);
* a stage (Eq. stage): PPO from pi_{w_k} on r̂_{u_k} (Eq. zscore) with beta * KL to the frozen pi_{w_k};
* :func:`serve` (Eq. serve): each user's argmax over the whole wake.

:class:`Traversal` runs the loop and saves its state after every stage (atomically) so that a killed
run resumes from its last finished stage and ends with the result an unbroken run would have had:
every random draw is seeded from (run seed, stage index) or (run seed, checkpoint index), so the
state needs no RNG object. The stage and probe are injected callables; :func:`ppo_stage` and
:func:`probe_competence` are the real ones.
"""

from __future__ import annotations

import functools
import json
import os
import time
from collections.abc import Callable, Hashable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np

from .atomic import atomic_write_text
from .compute import Compute, LocalCompute
from .config import PPOConfig, _check
from .policy import ActorCritic, load_checkpoint, save_checkpoint

STATE_VERSION = 2
"""2: q counts reuses after the first stage (1: every stage), and the state keeps comp_se. A version-1
state is refused, so no saved traversal silently changes meaning."""
MAX_BETA = 100.0
"""largest KL weight accepted: beyond it the penalty dwarfs any z-scored reward (and infinity makes NaN)."""
ON_EMPTY = ("stop", "closest", "fresh")
"""what TraversalConfig.on_empty may be."""
START_RULES = ("best", "race")
"""what TraversalConfig.start_rule may be."""
KL_MODES = ("logratio", "loss")
"""what TraversalConfig.stage_kl_mode may be (PPOConfig.kl_mode's forms)."""
PICK_RULES = ("paper", "uncovered")
"""what TraversalConfig.pick may be."""
CHOICES: dict[str, tuple[str, ...]] = {
    "on_empty": ON_EMPTY,
    "start_rule": START_RULES,
    "stage_kl_mode": KL_MODES,
    "pick": PICK_RULES,
}
"""the values each string field of TraversalConfig may take: the one source of the core's check and the
service's schema."""
MAX_REUSE_MARGIN = 10.0
MAX_KAPPA = 10.0
"""largest weight of an ensemble's spread (lcb_kappa, reward_kappa)."""
MAX_PARALLEL = 64
"""most stages one round may run at once (TraversalConfig.parallel)."""
TRAVERSAL_BOUNDS: dict[str, tuple[float, float | None]] = {
    "c_lo": (0.0, 1.0),
    "c_stop": (0.0, 1.0),
    "beta": (0.0, MAX_BETA),
    "q": (0, 100),
    "reuse_margin": (0.0, MAX_REUSE_MARGIN),
    "lcb_kappa": (0.0, MAX_KAPPA),
    "reward_kappa": (0.0, MAX_KAPPA),
    "stage_target_kl": (0.0, 1.0),
    "stage_steps": (1, None),
    "budget_steps": (1, None),
    "probe_episodes": (1, None),
    "probe_steps": (1, None),
    "parallel": (1, MAX_PARALLEL),
}
"""[low, high] of each numeric TraversalConfig field (None: no ceiling of the core's own); the one
source of the rules ``TraversalConfig.__post_init__`` checks and the bounds the service's schema states."""

SERVICE_TRAVERSAL_DEFAULTS: dict[str, str | float | int | bool] = {
    "on_empty": "closest",
    "start_rule": "race",
    "lcb_kappa": 1.0,
    "pick": "uncovered",
}
"""Where the service's default traversal departs from the core's (which is the paper's): a person who asks
for a traversal gets one that runs stages even when nobody is admissible at pi_0, that races a warm and a fresh
stage for a user away from pi_0, and that reads each user's ensemble by its lower bound, mean - 1 std (the
setting chosen on issue 17's seeds 3 and 4 and checked on 0-2: docs/results.md, docs/decisions.md), and that picks
only users not yet covered (chosen over HTTP on the same seeds, checked on seed 0, 2026-12-24);
``{"on_empty": "stop", "start_rule": "best", "lcb_kappa": 0, "pick": "paper"}`` asks for the paper's rules. The one
source of the service's defaults and of ``curripo run --method curripo-service`` (the profile still sets the
budgets; its runs before 2026-12-24 picked by the paper's rule: ``--set pick=paper`` runs them again)."""


@dataclass(frozen=True)
class TraversalConfig:
    """CurriPO's hyperparameters (paper, Implementation Details). The service passes these names through."""

    c_lo: float = 0.6
    """admissibility threshold: users with C_k(u) >= c_lo may be selected."""
    c_stop: float = 0.9
    """stop once min_u C_k(u) >= c_stop."""
    beta: float = 0.01
    """weight of the KL penalty to the stage's frozen start (Eq. stage); 0 = the No KL ablation."""
    q: int = 2
    """times one reward model may be reused after its first stage (the paper: "reused up to q times"),
    so at most 1 + q stages per user; 0 = the No reuse ablation."""
    stage_steps: int = 400_000
    """PPO env steps per stage."""
    budget_steps: int = 9_600_000
    """interaction budget B: env steps of all stages together (probes not counted, as the paper)."""
    probe_episodes: int = 6
    """stochastic probe episodes per checkpoint."""
    probe_steps: int = 1000
    """steps per probe episode, cut into pool-length segments."""
    branch: bool = True
    """False = the Chain ablation: always continue from the newest checkpoint, no reuse."""
    reuse_margin: float = 0.0
    """a reuse triggers only if the newer checkpoint beats the old start by more than this many probe
    standard errors (of both comps together); 0 = any improvement, the paper (docs/decisions.md)."""
    on_empty: str = "stop"
    """when no user is admissible while some are below c_stop: "stop" (the paper; stop_reason
    "no_candidate"), "closest": optimise the unserved candidate with the highest coverage, the one
    nearest the frontier, from the checkpoint that serves it best (Chain: the newest; docs/decisions.md),
    or "fresh": the same user, from pi_0, the wake's root (a warm start is a trap for a long hop:
    shared/DESIGN.md; Chain: still the newest)."""
    pick: str = "paper"
    """who may be picked: "paper", every admissible user with a stage left (U_k of Eq. pick: a covered user,
    C_k(u) >= c_stop, stays a candidate while a reuse triggers), or "uncovered": only admissible users below
    c_stop, so that with nobody uncovered admissible the stage goes to on_empty's choice, the unserved user
    nearest the frontier, instead of a covered user's reuse (beyond the paper; issue 17's HTTP run spent three
    of its twelve stages on covered users while everyone above 1.59 m/s stayed below c_lo)."""
    start_rule: str = "best"
    """where a selected user's stage starts: "best" (the paper: the checkpoint serving it best), or
    "race": when that checkpoint is not pi_0, a warm stage from it and a fresh one from pi_0 of
    stage_steps // 2 env steps each (both count toward the budget), the one whose probe rates the user
    higher joins the wake (ties: the warm one); a warm start is a trap for a long hop and a help for a
    short one (shared/DESIGN.md), and the race lets the user's own model tell which this hop is. Chain
    never races."""
    lcb_kappa: float = 0.0
    """with K reward models per user (BankConfig.ensemble), a checkpoint's competence for a user, which
    every rule and Eq. serve read, is the mean over its members' competences minus lcb_kappa times their
    std: a lower confidence bound, low where the members disagree about the checkpoint. With one model per
    user (the paper; the service's banks) it is that model's competence, whatever lcb_kappa."""
    reward_kappa: float = 0.0
    """with K models per user, a stage's reward is their mean z-scored reward minus reward_kappa times
    their std (0: the mean). No effect with one model per user."""
    stage_target_kl: float = 0.02
    """a stage's PPO stops its epoch loop once a minibatch's approx KL to the policy before the update
    exceeds 1.5 x this (SB3's rule; not in the paper; 0 = never). The stages' own knob: the pool's and RM's
    PPO keep PPOConfig.target_kl."""
    stage_kl_mode: str = "logratio"
    """the form of a stage's beta * KL to its start (PPOConfig.kl_mode): "logratio", a reward-side
    per-step log-ratio penalty, or "loss", a KL term in the policy loss."""

    parallel: int = 1
    """stages a round runs at once (beyond the paper, which runs one: 1, the default, is its algorithm): up to
    ``parallel`` (user, checkpoint) picks by Eq. pick, each made as if the earlier picks' users were already
    covered (:func:`select_round`), their stages run together (on Ray, on as many CPUs), and a following
    ruler refits once per round. Chain continues one newest checkpoint, so it takes 1 only."""

    def __post_init__(self) -> None:
        _check(self.branch or self.parallel == 1, "parallel must be 1 for Chain (branch=False): it has one frontier")
        for name, (lo, hi) in TRAVERSAL_BOUNDS.items():
            v = getattr(self, name)
            _check(
                lo <= v and (hi is None or v <= hi),  # NaN fails both
                f"{name} must be in [{lo:g}, {hi:g}]" if hi is not None else f"{name} must be >= {lo:g}",
            )
        for name, allowed in CHOICES.items():
            _check(getattr(self, name) in allowed, f"{name} must be one of {', '.join(allowed)}")


@dataclass
class WakeNode:
    """One checkpoint of the wake."""

    index: int
    """position in creation order (0 = pi_0)."""
    parent: int | None
    """index of the checkpoint the stage started from (None for pi_0)."""
    user: int | None
    """user whose reward model the stage optimised (None for pi_0)."""
    stage: int
    """stage that produced it (0 for pi_0; stage k produces node k)."""
    steps: int
    """env steps of that stage."""
    wall_time_s: float
    """seconds of that stage (training and probe)."""
    kl_ref: float | None = None
    """mean KL(pi || pi_parent) per step over the stage's rollouts."""
    checkpoint: str = ""
    """file name of the checkpoint inside the traversal directory."""
    info: dict = field(default_factory=dict)
    """what the stage reported besides kl_ref (e.g. mean_velocity of its last rollouts)."""


@dataclass
class Selection:
    user: int
    start: int
    reuse: bool
    fallback: bool = False
    """chosen by on_empty (no candidate of Eq. pick: nobody admissible, or, with pick = "uncovered", nobody
    admissible below c_stop), not by Eq. pick."""


@dataclass
class TraversalState:
    """Everything a resumed run needs: the wake, the comp table, reuse book-keeping, budget used."""

    n_users: int
    wake: list[WakeNode] = field(default_factory=list)
    comp: list[list[float]] = field(default_factory=list)
    """comp[w][u], one row per wake node."""
    comp_se: list[list[float]] = field(default_factory=list)
    """standard error of comp[w][u] over the probe's segments (empty where the probe gave none)."""
    uses: list[int] = field(default_factory=list)
    """stages that optimised user u so far."""
    last_start: list[int | None] = field(default_factory=list)
    """checkpoint user u's most recent stage started from."""
    last_stage: list[int | None] = field(default_factory=list)
    """wake index of the checkpoint user u's most recent stage produced."""
    steps_used: int = 0
    stop_reason: str | None = None
    stop_detail: str | None = None
    """why it stopped, in words (``stop_explained``)."""
    bank_version: int | None = None
    """with a following ruler: the stage after which the reward models that wrote ``comp`` were refitted
    (None: the models the traversal began with)."""
    inherited: int = 0
    """a continued traversal (:func:`grow_state`): the wake nodes it took from the finished traversal it grew
    from (indices 0 .. inherited - 1; their stages ran there); 0: it grew from nothing but pi_0."""
    inherited_steps: int = 0
    """the env steps those inherited stages spent (not counted in ``steps_used``: a continuation's budget is
    its own)."""

    def __post_init__(self) -> None:
        if not self.uses:
            self.uses = [0] * self.n_users
            self.last_start = [None] * self.n_users
            self.last_stage = [None] * self.n_users

    @property
    def comp_array(self) -> np.ndarray:
        return np.asarray(self.comp, dtype=np.float64).reshape(len(self.comp), self.n_users)

    def to_dict(self) -> dict:
        return {
            "version": STATE_VERSION,
            "n_users": self.n_users,
            "wake": [asdict(n) for n in self.wake],
            "comp": self.comp,
            "comp_se": self.comp_se,
            "uses": self.uses,
            "last_start": self.last_start,
            "last_stage": self.last_stage,
            "steps_used": self.steps_used,
            "stop_reason": self.stop_reason,
            "stop_detail": self.stop_detail,
            "bank_version": self.bank_version,
            "inherited": self.inherited,
            "inherited_steps": self.inherited_steps,
        }

    @classmethod
    def from_dict(cls, d: dict) -> TraversalState:
        if d.get("version") != STATE_VERSION:
            raise ValueError(
                f"traversal state version {d.get('version')!r}, this code reads {STATE_VERSION} (version 2 "
                "counts q as reuses after the first stage); start the traversal in a fresh directory"
            )
        return cls(
            n_users=d["n_users"],
            wake=[WakeNode(**n) for n in d["wake"]],
            comp=d["comp"],
            comp_se=d.get("comp_se", []) + [[0.0] * d["n_users"]] * (len(d["comp"]) - len(d.get("comp_se", []))),
            uses=d["uses"],
            last_start=d["last_start"],
            last_stage=d["last_stage"],
            steps_used=d["steps_used"],
            bank_version=d.get("bank_version"),
            inherited=d.get("inherited", 0),
            inherited_steps=d.get("inherited_steps", 0),
            stop_reason=d["stop_reason"],
            stop_detail=d.get("stop_detail"),
        )


# ====================================================================== the rules (pure functions)
def coverage(comp: np.ndarray) -> np.ndarray:
    """C_k(u) = max_w comp_w(u) (Eq. coverage): comp (W, N) -> (N,)."""
    return np.asarray(comp, dtype=np.float64).max(axis=0)


def best_checkpoint(comp: np.ndarray, user: int) -> int:
    """argmax_w comp_w(u), ties broken toward the most recently added checkpoint (Eq. pick)."""
    col = np.asarray(comp, dtype=np.float64)[:, user]
    return int(len(col) - 1 - np.argmax(col[::-1]))


def serve(comp: np.ndarray) -> np.ndarray:
    """pi_u = argmax over the whole wake of comp(pi, u) (Eq. serve), ties toward the most recent: (N,) ints."""
    c = np.asarray(comp, dtype=np.float64)
    return np.array([best_checkpoint(c, u) for u in range(c.shape[1])], dtype=np.int64)


def reuse_triggered(state: TraversalState, user: int, margin: float = 0.0) -> bool:
    """The reuse rule (docs/decisions.md): user u, already optimised, may be selected again if a
    checkpoint added after its most recent stage, by a stage of another user, scores higher under u
    than the checkpoint u's most recent stage started from; with ``margin`` > 0 higher by more than
    ``margin`` standard errors of the difference (sqrt(se_new^2 + se_old^2), from the probes)."""
    last, start = state.last_stage[user], state.last_start[user]
    if last is None or start is None:
        return False
    comp = state.comp_array
    se = np.zeros_like(comp)
    for w, row in enumerate(state.comp_se[: len(comp)]):  # a state saved before comp_se existed has none
        se[w] = row
    base = comp[start, user]
    for node in state.wake[last + 1 :]:
        w = node.index
        if node.user != user and comp[w, user] - base > margin * np.hypot(se[w, user], se[start, user]):
            return True
    return False


def select_next(state: TraversalState, cfg: TraversalConfig) -> Selection | None:
    """(u_k, w_k) by Eq. pick, or None when no user can be selected.

    Candidates: admissible (C_k(u) >= c_lo) and either never optimised or reuse-triggered with reuses
    left (at most q after the first stage; Chain: never optimised only). Users already at c_stop stay
    candidates, as in the paper's U_k: a user "covered" by the pool-percentile measure may still be far
    from its target, and optimising it is what moves the frontier (docs/decisions.md); with pick =
    "uncovered" they do not. u_k is the least-covered candidate (ties: lowest user index); w_k the
    checkpoint serving it best (ties: most recent); Chain always starts from the newest checkpoint.
    With no candidate and on_empty = "closest" or "fresh", the unserved selectable user with the
    highest coverage (``Selection.fallback``), from its best checkpoint ("closest") or from pi_0
    ("fresh").
    """
    comp = state.comp_array
    cov = coverage(comp)
    open_ = [u for u in range(state.n_users) if _selectable(state, cfg, u)]
    cands = [u for u in open_ if cov[u] >= cfg.c_lo and (cfg.pick == "paper" or cov[u] < cfg.c_stop)]
    if cands:
        u = min(cands, key=lambda i: (cov[i], i))
        fallback = False
    elif cfg.on_empty != "stop" and (unserved := [u for u in open_ if cov[u] < cfg.c_stop]):
        u = min(unserved, key=lambda i: (-cov[i], i))
        fallback = True
    else:
        return None
    if not cfg.branch:
        w = len(state.wake) - 1
    elif fallback and cfg.on_empty == "fresh":
        w = 0  # the wake's root, pi_0: a far user's stage does not start from a slow gait
    else:
        w = best_checkpoint(comp, u)
    return Selection(user=u, start=w, reuse=state.uses[u] > 0, fallback=fallback)


def select_round(state: TraversalState, cfg: TraversalConfig) -> list[Selection]:
    """Up to ``cfg.parallel`` picks for one round, distinct users: the first is :func:`select_next`'s; each next
    one is select_next's on the state as if every earlier pick's stage had already run and covered its user
    fully (a checkpoint of competence 1 for that user and 0 for the others, its stage_steps spent), and starts
    from the best real checkpoint. Picking stops early when that imagined state would stop (coverage, or the
    budget counted in stage_steps), has no candidate, or has only on_empty's fallback to offer (only a round's
    first pick may be one). ``parallel`` = 1: ``[select_next(state, cfg)]`` (or [])."""
    first = select_next(state, cfg)
    if first is None:
        return []
    picks, n = [first], state.n_users
    if cfg.parallel == 1:
        return picks
    real = state.comp_array
    virt = TraversalState(
        n_users=n,
        wake=list(state.wake),
        comp=[list(r) for r in state.comp],
        comp_se=[list(r) for r in state.comp_se],
        uses=list(state.uses),
        last_start=list(state.last_start),
        last_stage=list(state.last_stage),
        steps_used=state.steps_used,
    )
    while True:
        sel = picks[-1]
        w = len(virt.wake)
        virt.wake.append(
            WakeNode(index=w, parent=sel.start, user=sel.user, stage=w, steps=cfg.stage_steps, wall_time_s=0)
        )
        virt.comp.append([1.0 if u == sel.user else 0.0 for u in range(n)])
        virt.comp_se.append([0.0] * n)
        virt.uses[sel.user] += 1
        virt.last_start[sel.user], virt.last_stage[sel.user] = sel.start, w
        virt.steps_used += cfg.stage_steps
        if len(picks) == cfg.parallel or stop_reason(virt, cfg) is not None:
            return picks
        nxt = select_next(virt, cfg)
        if nxt is None or nxt.fallback:
            # (a fallback is on_empty's guess when nobody is admissible; in the imagined state the others read 0
            # on the imagined checkpoints, so a guess there is not one the real state would make: the round ends)
            return picks
        if nxt.start >= len(state.wake):  # an imagined checkpoint: start from the best real one instead
            nxt.start = 0 if nxt.fallback and cfg.on_empty == "fresh" else best_checkpoint(real, nxt.user)
        picks.append(nxt)


def _selectable(state: TraversalState, cfg: TraversalConfig, u: int) -> bool:
    """Never optimised, or reuse-triggered with reuses left (Chain: never optimised only)."""
    if state.uses[u] == 0:
        return True
    reuses_left = cfg.branch and state.uses[u] - 1 < cfg.q
    return reuses_left and reuse_triggered(state, u, cfg.reuse_margin)


def stop_explained(state: TraversalState, cfg: TraversalConfig, reason: str) -> str:
    """The stop in words: what held, with the numbers behind it."""
    cov = coverage(state.comp_array)
    stages = len(state.wake) - max(1, state.inherited)  # its own: a continued wake's inherited ones ran before
    grown = " grown" if state.inherited else ""
    n_stages = f"{stages}{grown} stage{'' if stages == 1 else 's'}"
    if reason == "coverage":
        return f"every user is covered: min coverage {cov.min():.3f} >= c_stop {cfg.c_stop:g} after {n_stages}"
    if reason == "budget":
        return f"budget used: {state.steps_used:,} of {cfg.budget_steps:,} env steps in {n_stages}"
    open_ = [u for u in range(state.n_users) if _selectable(state, cfg, u)]
    below = [u for u in open_ if cov[u] < cfg.c_lo]  # could be optimised, but are not admissible
    spent = [u for u in range(state.n_users) if u not in open_]
    covered = [u for u in open_ if cov[u] >= cfg.c_stop] if cfg.pick == "uncovered" else []
    head = f"no{grown} stage ran: " if stages == 0 else f"after {n_stages}, "
    parts = []
    if below:
        best = max(below, key=lambda u: cov[u])
        parts.append(
            f"{len(below)} users are below c_lo {cfg.c_lo:g} (the closest, user {best}, at {cov[best]:.3f})"
            + (" and on_empty is 'stop'" if cfg.on_empty == "stop" else "")
        )
    if spent:
        parts.append(f"{len(spent)} users already optimised have no reuse left or no better checkpoint")
    if covered:
        parts.append(f"{len(covered)} covered users are not picked (pick 'uncovered')")
    return head + "no admissible user can be selected: " + "; ".join(parts or ["no user is open"])


def stop_reason(state: TraversalState, cfg: TraversalConfig) -> str | None:
    """'coverage' when min_u C_k(u) >= c_stop, 'budget' once the stages have used B env steps, else None.
    (A stage runs whole rollouts, so it may end a rollout past stage_steps and the last one past B.)"""
    if coverage(state.comp_array).min() >= cfg.c_stop:
        return "coverage"
    if state.steps_used >= cfg.budget_steps:
        return "budget"
    return None


def wake_is_tree(wake: list[WakeNode]) -> bool:
    """Every node's index is its position, pi_0 alone has no parent, every parent was added before."""
    for i, n in enumerate(wake):
        if n.index != i:
            return False
        if (n.parent is None) != (i == 0) or (n.parent is not None and not 0 <= n.parent < i):
            return False
    return True


def grow_state(
    parent: TraversalState, parent_users: Sequence[Hashable], users: Sequence[Hashable], comp, se
) -> TraversalState:
    """The state a traversal continued from a finished one starts in (docs/decisions.md, "a wake that grows"):
    the parent's wake, each node's user mapped from ``parent_users`` (the parent's column keys, e.g. user ids)
    to its column in ``users`` (None where that user is gone); the table ``comp`` / ``se`` (W, len(users)):
    every checkpoint re-read by the current models; reuse book-keeping kept for the users the parent had (their
    q is spent as it was) and fresh for new ones; a budget of its own (``steps_used`` 0, the parent's in
    ``inherited_steps``); no stop reason, so the rules decide again whether any stage runs."""
    if parent.stop_reason is None:
        raise ValueError("only a finished traversal can be continued (this one has no stop reason yet)")
    if len(set(users)) != len(users) or len(set(parent_users)) != len(parent_users):
        raise ValueError("user keys must be distinct")
    if len(parent_users) != parent.n_users:
        raise ValueError(f"{len(parent_users)} user keys for a traversal of {parent.n_users} users")
    comp, se = np.asarray(comp, dtype=np.float64), np.asarray(se, dtype=np.float64)
    want = (len(parent.wake), len(users))
    if comp.shape != want or se.shape != want or not (np.all(np.isfinite(comp)) and np.all(np.isfinite(se))):
        raise ValueError(f"the re-read table must be finite and of shape {want}, got {comp.shape} and {se.shape}")
    col = {key: j for j, key in enumerate(users)}
    old = {i: col.get(key) for i, key in enumerate(parent_users)}  # parent column -> new column (None: gone)
    wake = [replace(n, user=None if n.user is None else old[n.user], info=dict(n.info)) for n in parent.wake]
    for n, p in zip(wake, parent.wake):
        if p.user is not None and n.user is None:
            n.info["user_gone"] = str(parent_users[p.user])  # the stage's user is not among the current ones
    st = TraversalState(n_users=len(users), wake=wake, comp=comp.tolist(), comp_se=se.tolist())
    for i, j in old.items():
        if j is not None:
            st.uses[j], st.last_start[j], st.last_stage[j] = parent.uses[i], parent.last_start[i], parent.last_stage[i]
    st.inherited, st.inherited_steps = len(wake), parent.inherited_steps + parent.steps_used
    return st


# ====================================================================== the loop
StageFn = Callable[[ActorCritic, int, int, int], tuple[ActorCritic, int, dict]]
"""(start policy, user, stage index, env steps) -> (new policy, env steps used, info with optional 'kl_ref')."""
ProbeFn = Callable[[ActorCritic, int], "np.ndarray | tuple[np.ndarray, np.ndarray]"]
"""(policy, wake index) -> comp row (N,) in [0, 1], or (comp row, its standard errors (N,))."""


class Ruler(Protocol):
    """Reward models that follow the policies: after each stage they learn about the new checkpoint and
    the whole comp table is re-read before any rule reads it (curripo_core/following.py)."""

    continues_wake: bool
    """whether it can continue a finished wake (one whose models hold no history of their own)."""

    def refit(
        self, state: TraversalState, stage: int, sources: list[int] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """After the round whose last stage is ``stage`` joined the wake: refit, having asked user u about
        checkpoint ``sources[u]`` (None: ``stage`` for everyone), and return the new comp table (W, N) and its se."""
        ...

    def restore(self, state: TraversalState) -> None:
        """A resumed traversal: take up the models of ``state.bank_version`` (and what the probes stored)."""
        ...


Callback = Callable[[dict], None]


@dataclass
class TraversalResult:
    state: TraversalState
    policies: list[ActorCritic]
    assignment: np.ndarray
    """(N,) wake index served to each user (Eq. serve)."""

    @property
    def wake(self) -> list[WakeNode]:
        return self.state.wake

    @property
    def coverage(self) -> np.ndarray:
        return coverage(self.state.comp_array)


@dataclass
class Probed:
    """A probe's (comp row, standard errors) and how to take it again (a race keeps its warm racer: the probe
    that stores segments must store that racer's last)."""

    row: tuple[np.ndarray, np.ndarray]
    again: Callable[[], tuple[np.ndarray, np.ndarray]]


class Traversal:
    """The CurriPO loop. With ``out_dir`` its state and every checkpoint are saved after each stage,
    and a new Traversal over the same directory resumes where the last finished stage left off."""

    def __init__(
        self,
        cfg: TraversalConfig,
        n_users: int,
        pi0: ActorCritic,
        stage_fn: StageFn,
        probe_fn: ProbeFn,
        out_dir: str | os.PathLike | None = None,
        callback: Callback | None = None,
        ruler: Ruler | None = None,
        start: tuple[TraversalState, list[ActorCritic]] | None = None,
        compute: Compute | None = None,
    ):
        """``start``: a continued traversal's first state and the policies of its inherited wake
        (:func:`continuation`); taken up and saved (checkpoints first, then the state) unless ``out_dir``
        already holds a state, which is resumed as always. ``compute`` runs a round's stage calls (a race's two
        racers, ``cfg.parallel`` picks): in this process by default, or as Ray tasks (compute.RayCompute); the
        probes run here, in order."""
        self.cfg, self.n_users, self.pi0, self.ruler = cfg, n_users, pi0, ruler
        self.compute: Compute = compute if compute is not None else LocalCompute()
        self.stage_fn, self.probe_fn, self.callback = stage_fn, probe_fn, callback
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.state = TraversalState(n_users=n_users)
        self.policies: list[ActorCritic] = []
        self.steps_in_stage = 0
        """env steps of the running stage's finished PPO runs (a race runs two), for progress reports."""
        if self.out_dir is not None and (self.out_dir / "state.json").exists():
            self._load()
        elif start is not None:
            self._take_up(*start)

    def _take_up(self, state: TraversalState, policies: list[ActorCritic]) -> None:
        if self.ruler is not None and not self.ruler.continues_wake:
            raise ValueError("a following ruler cannot continue a wake (its models' history is the parent's)")
        if state.n_users != self.n_users or len(policies) != len(state.wake) or not wake_is_tree(state.wake):
            raise ValueError(
                f"a start of {state.n_users} users and {len(policies)} policies for a wake of {len(state.wake)} "
                f"nodes, in a traversal of {self.n_users} users (want equal counts and a tree)"
            )
        self.state, self.policies = state, list(policies)
        for node, policy in zip(state.wake, policies):
            node.checkpoint = self._save_policy(node.index, policy)
        self._save()  # the state last, atomically: a run killed before this seeds again from the parent

    # -- persistence ---------------------------------------------------------------------------
    def _ckpt_name(self, index: int) -> str:
        return f"ckpt_{index:04d}.safetensors"

    def _save(self) -> None:
        if self.out_dir is None:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        doc = {"config": asdict(self.cfg), "state": self.state.to_dict()}
        atomic_write_text(self.out_dir / "state.json", json.dumps(doc, indent=1))

    def _save_policy(self, index: int, policy: ActorCritic) -> str:
        name = self._ckpt_name(index)
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            save_checkpoint(self.out_dir / name, policy, {"wake_index": index})
        return name

    def _load(self) -> None:
        if self.out_dir is None:
            raise ValueError("a traversal without out_dir has no saved state to resume")
        doc = json.loads((self.out_dir / "state.json").read_text())
        saved = TraversalConfig(**doc["config"])
        if saved != self.cfg:
            raise ValueError(
                f"{self.out_dir} holds a traversal with config {saved}, not {self.cfg}; "
                "use a fresh directory or the same config to resume"
            )
        st = TraversalState.from_dict(doc["state"])
        if st.n_users != self.n_users:
            raise ValueError(f"{self.out_dir} holds a traversal of {st.n_users} users, not {self.n_users}")
        self.state = st
        self.policies = [load_checkpoint(self.out_dir / n.checkpoint)[0] for n in st.wake]
        if self.ruler is not None:
            self.ruler.restore(st)

    # -- steps ---------------------------------------------------------------------------------
    def _emit(self, event: str, **kw) -> None:
        if self.callback is not None:
            cov = coverage(self.state.comp_array) if self.state.comp else np.zeros(self.n_users)
            self.callback(
                {
                    "event": event,
                    "stage": len(self.state.wake) - 1,
                    "steps_used": self.state.steps_used,
                    "budget_steps": self.cfg.budget_steps,
                    "min_coverage": float(cov.min()),
                    "mean_coverage": float(cov.mean()),
                    **kw,
                }
            )

    def _probe_many(self, items: list[tuple[ActorCritic, int]]) -> list[Probed]:
        """Probe (policy, wake index) pairs, in order. On a remote compute, with a probe that can split its
        rollout from its reading (``rollout_args`` and ``take``: ProbeCompetence, the following ruler's), the
        rollouts run as tasks at once and are read here, in order; otherwise each is probed here in turn."""
        args_of, take = getattr(self.probe_fn, "rollout_args", None), getattr(self.probe_fn, "take", None)
        if self.compute.remote and args_of is not None and take is not None and items:
            got = self.compute.map(
                probe_rollout,
                [args_of(p, i) for p, i in items],
                poll=lambda: self._emit("running"),
                beat=lambda: self._emit("alive"),
            )
            out = []
            for (_, i), (seg, alive) in zip(items, got, strict=True):
                again = functools.partial(self._take, take, i, seg, alive)
                out.append(Probed(again(), again))
            return out
        return [Probed(self._probe(p, i), functools.partial(self._probe, p, i)) for p, i in items]

    def _probe(self, policy: ActorCritic, index: int) -> tuple[np.ndarray, np.ndarray]:
        return self._checked(self.probe_fn(policy, index))

    def _take(self, take: Callable, index: int, seg, alive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A rollout done elsewhere, read (and stored) by the probe's ``take``."""
        return self._checked(take(index, seg, alive))

    def _checked(self, out) -> tuple[np.ndarray, np.ndarray]:
        row, se = out if isinstance(out, tuple) else (out, np.zeros(self.n_users))
        row, se = np.asarray(row, dtype=np.float64), np.asarray(se, dtype=np.float64)
        for name, a in (("comp", row), ("standard-error", se)):
            if a.shape != (self.n_users,) or not np.all(np.isfinite(a)):
                raise ValueError(f"probe returned a {name} row of shape {a.shape} (want ({self.n_users},), finite)")
        return row, se

    def _stage_calls(self, sel: Selection, k: int) -> list[tuple[ActorCritic, int, int, int]]:
        """The stage calls of pick ``sel`` as wake index ``k``: one, or a race's warm and fresh racer (start_rule
        "race", a start other than pi_0, not Chain) of stage_steps // 2 each, with the stage's seed (common
        random numbers)."""
        if self.cfg.start_rule == "race" and self.cfg.branch and sel.start != 0:
            half = max(1, self.cfg.stage_steps // 2)
            return [(self.policies[sel.start], sel.user, k, half), (self.policies[0], sel.user, k, half)]
        return [(self.policies[sel.start], sel.user, k, self.cfg.stage_steps)]

    def _race(
        self, sel: Selection, k: int, outs: list[tuple[ActorCritic, int, dict]], probes: list[Probed]
    ) -> tuple[ActorCritic, int, dict, int, tuple[np.ndarray, np.ndarray]]:
        """start_rule "race": of the warm and the fresh racer (``outs``, probed as ``probes``), the one whose probe
        (the stage's probe seed) rates the user higher joins the wake (ties: the warm one)."""
        racers = {}
        for name, start, (policy, steps, info), pr in zip(("warm", "fresh"), (sel.start, 0), outs, probes, strict=True):
            racers[name] = (policy, int(steps), info, start, pr.row)
        cw, cf = (float(racers[n][4][0][sel.user]) for n in ("warm", "fresh"))
        kept = "fresh" if cf > cw else "warm"
        policy, _, info, start, probed = racers[kept]
        race = {
            "kept": kept,
            "warm_start": sel.start,
            **{f"{n}_comp": float(racers[n][4][0][sel.user]) for n in racers},
            **{f"{n}_velocity": racers[n][2].get("mean_velocity") for n in racers},
            **{f"{n}_steps": racers[n][1] for n in racers},
        }
        steps = sum(r[1] for r in racers.values())
        if kept == "warm":
            # a probe that stores what it saw (a ruler's, for its next refit; the service's, for onboarding)
            # must hold the kept racer's segments, and the fresh racer was probed last: the kept one is probed
            # again (the probe's seed is the stage's, so the same rollouts and the same row)
            probed = probes[0].again()
        return policy, steps, {**info, "race": race}, start, probed

    def _add(self, policy: ActorCritic, node: WakeNode, probed: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        row, se = probed if probed is not None else self._probe(policy, node.index)
        node.checkpoint = self._save_policy(node.index, policy)
        self.state.wake.append(node)
        self.state.comp.append([float(x) for x in row])
        self.state.comp_se.append([float(x) for x in se])
        self.policies.append(policy)

    def _stop(self, reason: str) -> None:
        self.state.stop_reason = reason
        self.state.stop_detail = stop_explained(self.state, self.cfg, reason)
        self._save()

    def run(self) -> TraversalResult:
        st, cfg = self.state, self.cfg
        if not st.wake:
            t0 = time.perf_counter()
            self._add(self.pi0, WakeNode(index=0, parent=None, user=None, stage=0, steps=0, wall_time_s=0.0))
            st.wake[0].wall_time_s = time.perf_counter() - t0
            self._save()
            self._emit("probed", user=None)
        rounds = sum(1 for n in st.wake[st.inherited :] if n.info.get("round_start"))  # this traversal's own
        while st.stop_reason is None:
            reason = stop_reason(st, cfg)
            if reason is not None:
                self._stop(reason)
                break
            picks = select_round(st, cfg)
            if not picks:
                self._stop("no_candidate")
                break
            base = len(st.wake)
            for i, sel in enumerate(picks):
                self._emit(
                    "stage_start",
                    stage=base + i,
                    user=sel.user,
                    start=sel.start,
                    reuse=sel.reuse,
                    fallback=sel.fallback,
                )
            t0 = time.perf_counter()
            self.steps_in_stage = 0
            calls = [self._stage_calls(sel, base + i) for i, sel in enumerate(picks)]
            flat = [c for cs in calls for c in cs]
            if self.compute.remote:  # only the round's users' models travel (a service bank may hold thousands)
                only = getattr(self.stage_fn, "only", None)
                fn = only(sorted({c[1] for c in flat})) if only is not None else self.stage_fn
            else:

                def fn(*c, _stage=self.stage_fn):  # the round's finished calls count in progress reports
                    out = _stage(*c)
                    self.steps_in_stage += int(out[1])
                    return out

            outs = self.compute.map(fn, flat, poll=lambda: self._emit("running"), beat=lambda: self._emit("alive"))
            self.steps_in_stage = sum(int(o[1]) for o in outs)
            trained = time.perf_counter() - t0
            ks = [base + i for i, cs in enumerate(calls) for _ in cs]
            probes = self._probe_many([(o[0], k) for o, k in zip(outs, ks, strict=True)])
            probed_s = time.perf_counter() - t0 - trained
            done = []
            for i, (sel, cs) in enumerate(zip(picks, calls, strict=True)):
                k, mine, outs = base + i, outs[: len(cs)], outs[len(cs) :]
                prs, probes = probes[: len(cs)], probes[len(cs) :]
                t1 = time.perf_counter()
                if len(mine) == 2:
                    policy, steps, info, start, probed = self._race(sel, k, mine, prs)
                else:
                    (policy, steps, info), start, probed = mine[0], sel.start, prs[0].row
                kl = info.get("kl_ref")
                node = WakeNode(
                    index=k,
                    parent=start,
                    user=sel.user,
                    stage=k,
                    steps=int(steps),
                    wall_time_s=0.0,
                    kl_ref=None if kl is None else float(kl),
                    info={
                        **{k_: v for k_, v in info.items() if k_ != "kl_ref"},
                        **({"fallback": True} if sel.fallback else {}),
                        **(
                            {"round": rounds, "round_start": i == 0, "round_size": len(picks)}
                            if cfg.parallel > 1
                            else {}
                        ),
                    },
                )
                self._add(policy, node, probed)
                node.wall_time_s = (trained + probed_s if i == 0 else 0.0) + time.perf_counter() - t1
                st.uses[sel.user] += 1
                st.last_start[sel.user] = sel.start  # a race's fresh win: reuse still asks to beat the warm start
                st.last_stage[sel.user] = k
                st.steps_used += int(steps)
                done.append((sel, start, k))
            rounds += 1
            self.steps_in_stage = 0
            if self.ruler is not None:
                k = len(st.wake) - 1
                comp, se = self.ruler.refit(st, k, round_sources([s.user for s, _, _ in done], base, self.n_users))
                if comp.shape != (len(st.wake), self.n_users) or not np.all(np.isfinite(comp)):
                    raise ValueError(f"the ruler's refit returned a comp table of shape {comp.shape}")
                st.comp, st.comp_se = comp.tolist(), np.asarray(se, dtype=np.float64).tolist()
                st.bank_version = k
            self._save()
            for sel, start, k in done:
                self._emit(
                    "stage_done",
                    stage=k,
                    user=sel.user,
                    start=start,
                    comp_gain=float(st.comp[k][sel.user] - st.comp[start][sel.user]),
                )
        self._emit("done", stop_reason=st.stop_reason, stop_detail=st.stop_detail)
        return TraversalResult(st, self.policies, serve(st.comp_array))


def round_sources(users: list[int], base: int, n_users: int) -> list[int]:
    """Which of a round's new checkpoints (wake indices base, base + 1, ...; ``users[i]`` the user of the i-th)
    a following ruler asks each of the ``n_users`` users about: its own stage's if it had one this round, else
    the round's checkpoints in turn (u mod their count). One stage a round: its checkpoint, for everyone."""
    own = {u: base + i for i, u in enumerate(users)}
    return [own.get(u, base + u % len(users)) for u in range(n_users)]


# ====================================================================== the real stage and probe
def stage_ppo_config(ppo_cfg: PPOConfig, cfg: TraversalConfig) -> PPOConfig:
    """The PPO settings of a traversal's stages: the run's, with the traversal's KL weight, KL form and
    early-stopping threshold (the one place they are put together; results record what this returns)."""
    return replace(ppo_cfg, kl_beta=cfg.beta, kl_mode=cfg.stage_kl_mode, target_kl=cfg.stage_target_kl or None)


@dataclass
class PPOStage:
    """Eq. stage (:func:`ppo_stage`) as a callable StageFn. Pickled to run elsewhere (a Ray task), it leaves
    its progress hook behind (it reports into this process) and travels with the models current at that
    moment instead of the hook that reads them (a following ruler's, with its pool and probes)."""

    task: object
    bank: object
    stats: object
    pcfg: PPOConfig
    cfg: TraversalConfig
    seed: int
    progress: Callable[[dict], None] | None = None
    members: int = 1
    models: Callable[[], tuple] | None = None

    users: tuple[int, ...] | None = None
    """set by :meth:`only`: the users whose rows ``bank`` holds, in its order (None: every user's)."""

    def _current(self) -> tuple:
        """(bank, stats) now: the following ruler's current models, or the ones this stage was built with."""
        return self.models() if self.models is not None else (self.bank, self.stats)

    def _row(self, user: int) -> int:
        """``user``'s position among the users whose rows ``bank`` holds."""
        return user if self.users is None else self.users.index(user)

    def __getstate__(self) -> dict:
        bank, stats = self._current()
        # one env thread: a task holds one CPU (the physics thread count does not change the numbers)
        pcfg = replace(self.pcfg, env_threads=1)
        return {**self.__dict__, "bank": bank, "stats": stats, "models": None, "progress": None, "pcfg": pcfg}

    def only(self, users: Sequence[int]) -> PPOStage:
        """This stage with only ``users``' models (and the following models current now), to travel light: the
        same calls give the same results (each call reads its user's own rows either way)."""
        from .reward_bank import member_rows

        bank, stats = self._current()
        rows = [r for u in users for r in member_rows(self._row(u), self.members)]
        return replace(
            self, bank=bank.select(rows), stats=stats.select(rows), models=None, progress=None, users=tuple(users)
        )

    def __call__(self, start: ActorCritic, user: int, k: int, steps: int) -> tuple[ActorCritic, int, dict]:
        from .ppo import train_ppo
        from .reward_bank import user_reward

        cur_bank, cur_stats = self._current()
        res = train_ppo(
            self.task,  # type: ignore[arg-type]
            user_reward(cur_bank, cur_stats, self._row(user), self.members, self.cfg.reward_kappa),  # type: ignore[arg-type]
            steps,
            self.pcfg,
            seed=self.seed * 1000 + k,
            init=start,
            ref=start,
            progress=self.progress or False,
        )
        rms = res.policy.obs_rms
        if not (np.isfinite(res.policy.theta).all() and np.isfinite(rms.mean).all() and np.isfinite(rms.var).all()):
            raise FloatingPointError(
                f"stage {k} (user {user}) produced non-finite policy weights; the checkpoint is not published"
            )
        kls = [x["kl_ref"] for x in res.logs if "kl_ref" in x]
        vel = [x["mean_velocity"] for x in res.logs[-5:]]
        return (
            res.policy,
            res.steps,
            {"kl_ref": float(np.mean(kls)) if kls else None, "mean_velocity": float(np.mean(vel)) if vel else None},
        )


def ppo_stage(
    task,
    bank,
    stats,
    ppo_cfg: PPOConfig,
    cfg: TraversalConfig,
    seed: int,
    progress: Callable[[dict], None] | None = None,
    members: int = 1,
    models: Callable[[], tuple] | None = None,
) -> PPOStage:
    """Eq. stage: PPO from pi_{w_k} on r̂_{u_k}, beta * KL to the frozen pi_{w_k} (ppo_cfg.kl_mode's form),
    the steps it is given, seeded by (seed, stage); ``members`` models per user (cfg.reward_kappa).
    ``models`` (a following ruler's) returns the current (bank, stats) at each stage's start."""
    return PPOStage(task, bank, stats, stage_ppo_config(ppo_cfg, cfg), cfg, seed, progress, members, models)


def probe_rollout(task, policy: ActorCritic, episodes: int, steps: int, seed: int, segment_len: int):
    """Probe rollouts cut into ``segment_len``-step segments: (Segments with obs (K, L, D), act (K, L, A),
    the task's features (K, L, F) and qpos (K, L, nq), to replay one on screen), alive (K,). A segment is
    alive only if every one of its steps is before the episode's termination."""
    from .data import Segments
    from .metrics import rollout_episodes

    rng = np.random.default_rng(seed + 54321)
    feats, alive, obs, act, qpos = rollout_episodes(
        task, lambda o: policy.act(o, rng), episodes, steps, seed, record=True
    )
    n_seg = steps // segment_len
    if n_seg == 0:
        raise ValueError(f"probe_steps {steps} is shorter than one segment ({segment_len} steps)")
    T = n_seg * segment_len
    L = segment_len

    def cut(a: np.ndarray) -> np.ndarray:
        return a[:, :T].reshape(episodes * n_seg, L, *a.shape[2:])

    seg = Segments(cut(obs), cut(act), cut(feats).astype(np.float32), cut(qpos))
    return seg, cut(alive).all(axis=1)


def probe_segments(task, policy: ActorCritic, episodes: int, steps: int, seed: int, segment_len: int):
    """:func:`probe_rollout` as obs (K, L, D), act (K, L, A), alive (K,)."""
    seg, alive = probe_rollout(task, policy, episodes, steps, seed, segment_len)
    return seg.obs, seg.act, alive


@dataclass
class ProbeCompetence:
    """Eq. comp for every user at once on a checkpoint's probe rollouts (:func:`segment_competence`); a ProbeFn.
    With ``store`` (a traversal's directory) every probe's segments are kept there (probes.save_probe): the last
    probe of a wake index is always of the checkpoint the wake keeps (Traversal._race). Its rollout
    (:func:`probe_rollout` of ``rollout_args``) and its reading (``take``) are apart, so that a remote compute
    runs the rollouts and this process reads and stores them (Traversal._probe_many)."""

    task: object
    bank: object
    stats: object
    cfg: TraversalConfig
    seed: int
    segment_len: int
    members: int = 1
    store: str | os.PathLike | None = None

    def rollout_args(self, policy: ActorCritic, index: int) -> tuple:
        c = self.cfg
        return (self.task, policy, c.probe_episodes, c.probe_steps, self.seed * 7919 + index, self.segment_len)

    def take(self, index: int, seg, alive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from .probes import save_probe

        if self.store is not None:
            save_probe(self.store, index, seg, alive)
        return segment_competence(self.bank, self.stats, seg.obs, seg.act, alive, self.members, self.cfg.lcb_kappa)

    def __call__(self, policy: ActorCritic, index: int) -> tuple[np.ndarray, np.ndarray]:
        return self.take(index, *probe_rollout(*self.rollout_args(policy, index)))


def probe_competence(
    task,
    bank,
    stats,
    cfg: TraversalConfig,
    seed: int,
    segment_len: int,
    members: int = 1,
    store: str | os.PathLike | None = None,
) -> ProbeCompetence:
    """The real probe (:class:`ProbeCompetence`)."""
    return ProbeCompetence(task, bank, stats, cfg, seed, segment_len, members, store)


def segment_competence(
    bank, stats, obs: np.ndarray, act: np.ndarray, alive: np.ndarray, members: int = 1, kappa: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Competence (N,) and its standard error (N,) of S segments, obs (S, L, D), act (S, L, A), alive (S,):
    every model scores every segment in one batched call, each score is mapped through that model's pool
    ECDF, a segment after a fall counts percentile 0, and the percentiles are averaged (Eq. comp). With K
    ``members`` per user: each member's competence, then their mean minus ``kappa`` times their std,
    clipped to [0, 1]; the standard error is over the segments of the members' mean percentile."""
    from .reward_bank import ecdf, member_bound

    pct = ecdf(stats, bank.segment_scores(obs, act)) * np.asarray(alive)[None, :]  # (N*K, S)
    comp = np.clip(member_bound(pct.mean(axis=1), members, kappa), 0.0, 1.0)
    pct = member_bound(pct, members, 0.0)  # (N, S): the members' mean percentile of each segment
    s = pct.shape[1]
    se = pct.std(axis=1, ddof=1) / np.sqrt(s) if s > 1 else np.zeros(pct.shape[0])
    return comp, se


@dataclass(frozen=True)
class Grow:
    """Where a continued traversal grows from: a finished traversal's directory (its state, checkpoints and
    stored probes) and the keys (e.g. user ids) of its columns and of the continuation's."""

    parent_dir: Path
    parent_users: tuple
    users: tuple


def continuation(
    grow: Grow, bank, stats, members: int = 1, kappa: float = 0.0
) -> tuple[TraversalState, list[ActorCritic]]:
    """The start of a traversal continued from ``grow.parent_dir`` (:func:`grow_state`) under ``bank``: every
    inherited checkpoint re-read from its stored probe segments (probes.wake_competence, no rollout), and
    the inherited policies. ValueError when the parent is unfinished or a probe is missing."""
    from .probes import stored_indices, wake_competence
    from .reward_bank import n_users_of

    if not (grow.parent_dir / "state.json").is_file():
        raise ValueError(f"{grow.parent_dir} holds no traversal to continue (no state.json)")
    doc = json.loads((grow.parent_dir / "state.json").read_text())
    parent = TraversalState.from_dict(doc["state"])
    indices = [n.index for n in parent.wake]
    missing = sorted(set(indices) - set(stored_indices(grow.parent_dir)))
    if missing:
        raise ValueError(f"{grow.parent_dir} has no stored probe segments of wake indices {missing}")
    if n_users_of(bank, members) != len(grow.users):
        raise ValueError(f"a bank of {n_users_of(bank, members)} users for {len(grow.users)} user keys")
    comp, se = wake_competence(bank, stats, grow.parent_dir, indices, members, kappa)
    policies = [load_checkpoint(grow.parent_dir / n.checkpoint)[0] for n in parent.wake]
    return grow_state(parent, list(grow.parent_users), list(grow.users), comp, se), policies


def build_traversal(
    task,
    bank,
    stats,
    cfg: TraversalConfig,
    ppo_cfg: PPOConfig,
    seed: int,
    segment_len: int,
    out_dir: str | os.PathLike | None = None,
    callback: Callback | None = None,
    stage_progress: Callable[[dict], None] | None = None,
    members: int = 1,
    ruler=None,
    store_probes: bool = False,
    grow: Grow | None = None,
    compute: Compute | None = None,
) -> Traversal:
    """The real traversal of ``bank``'s users: the seed's pi_0 (policy.make_pi0), PPO stages
    (:func:`ppo_stage`) and the batched probe (:func:`probe_competence`), wired the same way for the
    experiment runner and the service; ``members`` reward models per user in ``bank``. With a ``ruler``
    (following.FollowingRuler) the probe is the ruler's and each stage reads the ruler's current models (it
    stores its probes); ``store_probes`` keeps the plain probe's segments in ``out_dir`` (probes.py). With
    ``grow`` it continues that finished traversal's wake (:func:`continuation`; its probes are copied beside
    the new ones) unless ``out_dir`` already holds this continuation's state, which is resumed. ``compute``
    runs the stages (Traversal); on one that is remote a stage reports no progress of its own."""
    if store_probes and out_dir is None:
        raise ValueError("store_probes needs an out_dir to store the probes in")
    from .policy import make_pi0
    from .probes import copy_probes
    from .reward_bank import n_users_of

    start = None
    if grow is not None:
        if out_dir is None or (ruler is not None and not ruler.continues_wake):
            raise ValueError("a continued traversal needs an out_dir and no ruler with a history of its own")
        if not (Path(out_dir) / "state.json").exists():
            start = continuation(grow, bank, stats, members, cfg.lcb_kappa)
            if store_probes:
                copy_probes(grow.parent_dir, out_dir, [n.index for n in start[0].wake])

    return Traversal(
        cfg,
        n_users_of(bank, members),
        make_pi0(bank.obs_dim, bank.act_dim, ppo_cfg, seed),
        ppo_stage(
            task,
            bank,
            stats,
            ppo_cfg,
            cfg,
            seed,
            progress=stage_progress,
            members=members,
            models=None if ruler is None else (lambda: (ruler.bank, ruler.stats)),
        ),  # fmt: skip
        ruler  # its probe (it is called as one, and splits its rollout from its reading as ProbeCompetence does)
        if ruler is not None
        else probe_competence(
            task, bank, stats, cfg, seed, segment_len, members, store=out_dir if store_probes else None
        ),
        out_dir=out_dir,
        callback=callback,
        ruler=ruler,
        start=start,
        compute=compute,
    )
