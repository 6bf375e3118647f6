"""Reward models that follow the policies (issue 17, part 1).

The paper freezes each user's model on pool pairs; a model so fitted rates the policies PPO produces
wrongly, and CurriPO reads it for every decision. A :class:`FollowingRuler` keeps the models learning where
the policies go, within a label budget per user:

* every checkpoint's probe segments (obs, act, features, alive) are stored (``probes/probe_WWWW.npz``), so a
  refitted model re-scores them exactly instead of rolling out again;
* after stage k each user's teacher labels ``pairs_per_stage`` pairs, each one of checkpoint k's live probe
  segments against one pool segment (uniform, or those the user's ensemble disagrees on most);
* the bank is refitted warm on the pool and every stored probe segment together (the initial pool pairs
  and every on-policy pair), its pool statistics recomputed over the pool alone (so a percentile still
  means "of the pool", and c_lo and c_stop keep their meaning), and the whole comp table re-read;
* bank and labels are saved per stage (``bank_KKKK.safetensors``, ``labels_KKKK.npz``) and the traversal's
  state records which one wrote its comp table (``bank_version``), so a killed run resumes with the bank it
  had. Every draw is seeded by (seed, stage): a resumed run refits exactly as an unbroken one.

The teacher is the experiments' scripted one (oracle or B-Pref noisy, from the segments' features); the
service's people will answer the same pairs through the people's-time issue.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from .atomic import atomic_save_npz, atomic_write_text
from .config import BankConfig, TeacherConfig, _check
from .data import Preferences, Segments
from .probes import load_probe, save_probe
from .queries import disagreement
from .reward_bank import (
    RewardBank,
    compute_stats,
    ensemble_preferences,
    fit_bank,
    held_out_mask,
    load_bank,
    member_bound,
    member_rows,
    save_bank,
)
from .users import Population, bpref_labels, myopic_weights, oracle_labels, segment_returns

FOLLOW_SELECT = ("uniform", "disagreement")


@dataclass(frozen=True)
class FollowConfig:
    """How the reward models follow the policies (``curripo run --follow field=value``)."""

    pairs_per_stage: int = 80
    """labels each user gives after each stage: one of the new checkpoint's live probe segments against one
    pool segment per pair (12 stages x 80 = 960: with 3,040 initial pool pairs, 4,000 labels per user)."""
    select: str = "uniform"
    """'uniform': pairs drawn at random; 'disagreement' (needs BankConfig.ensemble > 1): of ``candidates``
    times as many random pairs, those on which the user's members' preference probabilities disagree most
    (B-Pref / PEBBLE's disagreement sampling)."""
    candidates: int = 10
    """random candidate pairs per kept pair under 'disagreement'."""
    refit_max_steps: int = 600
    """gradient steps of each warm refit at most (the bank's own stop rule otherwise)."""
    rm_rounds: int = 4
    """RM / RM+RND with --follow: rounds of each user's PPO, a refit after each, asking in all as many labels
    as a traversal of the profile's budget_steps // stage_steps stages (experiments._train_following)."""

    def __post_init__(self) -> None:
        _check(1 <= self.pairs_per_stage <= 100_000, "pairs_per_stage must be in [1, 100000]")
        _check(self.select in FOLLOW_SELECT, f"select must be one of {', '.join(FOLLOW_SELECT)}")
        _check(1 <= self.candidates <= 1000, "candidates must be in [1, 1000]")
        _check(1 <= self.refit_max_steps <= 100_000, "refit_max_steps must be in [1, 100000]")
        _check(1 <= self.rm_rounds <= 100, "rm_rounds must be in [1, 100]")


class FollowingRuler:
    """The probe and the refit of a traversal whose reward models follow its policies (traversal.Ruler).

    ``bank``/``stats`` are the models the traversal begins with (fitted on ``prefs``, pool indices);
    ``members`` models per user; ``lcb_kappa`` as TraversalConfig's. ``bank`` and ``stats`` are replaced
    after every refit: the stage reward and the probe always read the current ones."""

    continues_wake = False  # its labels and refits are its own traversal's history

    def __init__(
        self,
        task,
        pool: Segments,
        bank: RewardBank,
        stats,
        prefs: Preferences,
        pop: Population,
        feedback: str,
        cfg: FollowConfig,
        bank_cfg: BankConfig,
        seed: int,
        out_dir: str | os.PathLike,
        probe_episodes: int,
        probe_steps: int,
        members: int = 1,
        lcb_kappa: float = 0.0,
        teacher: TeacherConfig = TeacherConfig(),
    ):
        if cfg.select == "disagreement" and members < 2:
            raise ValueError("select='disagreement' needs an ensemble (BankConfig.ensemble > 1)")
        if prefs.n_users != pop.n_users:
            raise ValueError(f"prefs hold {prefs.n_users} users, the population {pop.n_users}")
        self.task, self.pool, self.pop, self.feedback = task, pool, pop, feedback
        self.cfg, self.bank_cfg, self.seed, self.teacher = cfg, bank_cfg, int(seed), teacher
        self.members, self.lcb_kappa = int(members), float(lcb_kappa)
        self.probe_episodes, self.probe_steps = int(probe_episodes), int(probe_steps)
        self.out_dir = Path(out_dir)
        self.bank, self.stats = bank, stats
        self.prefs = prefs
        self.hold = held_out_mask(prefs.n_users * self.members, prefs.idx0.shape[1], bank_cfg.held_out, self.seed)
        """(N*K, P) each model's held-out pairs: the initial fit's own split (fit_bank's for the run seed), then
        every refit keeps each pair in its fold and holds out the same share of the new ones."""
        self.initial = (bank, stats, prefs, self.hold)
        self.probes: dict[int, tuple[Segments, np.ndarray]] = {}
        self.history: list[dict] = []
        """one entry per refit: stage, labels per user, mean held-out accuracy, agreement of the new
        labels with the model before the refit, seconds (``history.json``, kept across a resume)."""
        x = pool.features
        self._rbar = (
            segment_returns(pop, x, myopic_weights(x.shape[1], teacher.myopic_gamma)).mean(axis=1)
            if feedback == "noisy"
            else None
        )

    # ---------------------------------------------------------------- the probe (traversal.ProbeFn)
    def __call__(self, policy, index: int) -> tuple[np.ndarray, np.ndarray]:
        """traversal.ProbeFn: :meth:`probe`."""
        return self.probe(policy, index)

    def probe(self, policy, index: int) -> tuple[np.ndarray, np.ndarray]:
        from .traversal import probe_rollout

        return self.take(index, *probe_rollout(*self.rollout_args(policy, index)))

    def rollout_args(self, policy, index: int) -> tuple:
        """traversal.probe_rollout's arguments for checkpoint ``index`` (a remote compute runs the rollout)."""
        return (self.task, policy, self.probe_episodes, self.probe_steps, self.seed * 7919 + index, self.pool.length)

    def take(self, index: int, seg, alive) -> tuple[np.ndarray, np.ndarray]:
        """Store checkpoint ``index``'s probe segments and read its competence under the current models."""
        self.store(index, seg, alive)
        return self._competence(index)

    def _competence(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        from .traversal import segment_competence

        seg, alive = self.probes[index]
        return segment_competence(self.bank, self.stats, seg.obs, seg.act, alive, self.members, self.lcb_kappa)

    # ---------------------------------------------------------------- the refit (traversal.Ruler)
    def _combined(self) -> Segments:
        """The pool, then every stored probe's segments in key order (what the labels index)."""
        parts = [self.pool] + [self.probes[w][0] for w in sorted(self.probes)]
        return Segments(
            np.concatenate([p.obs for p in parts]),
            np.concatenate([p.act for p in parts]),
            np.concatenate([p.features for p in parts]),
        )

    def _offset(self, key: int) -> int:
        """Where probe ``key``'s segments begin in the combined set (keys are added in increasing order,
        so an offset never moves once labels point at it)."""
        return len(self.pool) + sum(len(self.probes[w][0]) for w in sorted(self.probes) if w < key)

    def _choose(
        self, rng: np.random.Generator, sources: list[int], comb: Segments
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For each user u: m pairs of one live segment of probe ``sources[u]`` and one pool segment.
        Returns (active users (n,), (n, m) indices into the combined set, (n, m) pool indices); a user
        whose source fell in every segment is asked nothing this time."""
        m = self.cfg.pairs_per_stage
        c = m * (self.cfg.candidates if self.cfg.select == "disagreement" else 1)
        users = np.array([u for u, k in enumerate(sources) if self.probes[k][1].any()], dtype=np.int64)
        a = np.zeros((len(users), c), dtype=np.int64)
        for i, u in enumerate(users):
            live = np.flatnonzero(self.probes[sources[u]][1])
            a[i] = self._offset(sources[u]) + live[rng.integers(0, len(live), size=c)]
        b = rng.integers(0, len(self.pool), size=(len(users), c))
        if self.cfg.select == "uniform" or not len(users):
            return users, a, b
        p = self._members_prefer_pool(users, a, b, comb)
        spread = disagreement(p, self.members)  # (n, c): members' std
        keep = np.argsort(-spread, axis=1, kind="stable")[:, :m]
        return users, np.take_along_axis(a, keep, 1), np.take_along_axis(b, keep, 1)

    def _members_prefer_pool(self, users: np.ndarray, a: np.ndarray, b: np.ndarray, comb: Segments) -> np.ndarray:
        """(n*K, c): each member of each of ``users``' probability that the pool segment b beats segment a."""
        rows = np.array([r for u in users for r in member_rows(int(u), self.members)], dtype=np.int64)
        sa = _pair_scores(self.bank, comb, a, rows, self.members)
        sb = _pair_scores(self.bank, comb, b, rows, self.members)
        return 1.0 / (1.0 + np.exp(-np.clip(sb - sa, -50, 50)))

    def _label(self, rng: np.random.Generator, users: np.ndarray, fa: np.ndarray, fb: np.ndarray):
        """Labels (y, y_oracle) of the given users' pairs (xi^0 = probe segment, xi^1 = pool segment):
        features (n, m, L, F) each; y = 1 where the pool segment is preferred."""
        n, m = fa.shape[:2]
        r = np.empty((2, n, m))
        rm = np.empty((2, n, m)) if self.feedback == "noisy" else None
        w_my = myopic_weights(fa.shape[2], self.teacher.myopic_gamma)
        for i, u in enumerate(users):
            sub = self.pop.select(int(u))
            for j, f in enumerate((fa[i], fb[i])):
                r[j, i] = segment_returns(sub, f)[0]
                if rm is not None:
                    rm[j, i] = segment_returns(sub, f, w_my)[0]
        y_or = oracle_labels(r[0], r[1])
        if rm is None:
            return y_or.copy(), y_or
        assert self._rbar is not None
        return bpref_labels(rm[0], rm[1], self._rbar[users], self.teacher, rng), y_or

    def store(self, key: int, seg: Segments, alive: np.ndarray) -> None:
        """Keep probe ``key``'s segments (in memory and in ``probes/``): a later refit may ask about them."""
        if self.probes and key <= max(self.probes) and key not in self.probes:
            raise ValueError(f"probe {key} comes after probe {max(self.probes)}: keys are added in increasing order")
        save_probe(self.out_dir, key, seg, alive)
        self.probes[key] = (seg, alive)

    def ask(self, stage: int, sources: list[int]) -> None:
        """Each user u labels ``pairs_per_stage`` pairs of probe ``sources[u]``'s live segments against pool
        segments; the bank is refitted warm on everything labelled so far and its pool statistics
        recomputed; bank and labels are saved as stage ``stage``'s. Seeded by (seed, stage)."""
        t0 = time.perf_counter()
        n = self.pop.n_users
        if len(sources) != n:
            raise ValueError(f"ask needs one source per user ({n}), got {len(sources)}")
        rng = np.random.default_rng([self.seed, stage, 0xF011])
        before = self.prefs.idx0.shape[1]
        comb = self._combined()
        users, a, b = self._choose(rng, sources, comb)
        agree, accuracy = None, None
        if len(users):
            y, y_or = self._label(rng, users, comb.features[a], self.pool.features[b])
            # what the model before the refit says of the new pairs (1: the pool segment wins)
            prior = member_bound(self._members_prefer_pool(users, a, b, comb), self.members, 0.0)
            said = (prior > 0.5).astype(np.float32)
            decided = np.isfinite(y) & (y != 0.5)
            agree = float((said == y)[decided].mean()) if decided.any() else None
            # a user whose source fell in every segment has nothing to answer: its row gets skipped queries
            m = self.cfg.pairs_per_stage
            full = {"a": np.zeros((n, m), dtype=np.int64), "b": np.ones((n, m), dtype=np.int64)}
            fy = np.full((n, m), np.nan, dtype=np.float32)
            fyo = np.full((n, m), np.nan, dtype=np.float32)
            full["a"][users], full["b"][users], fy[users], fyo[users] = a, b, y, y_or
            self.prefs = Preferences(
                np.concatenate([self.prefs.idx0, full["a"]], axis=1),
                np.concatenate([self.prefs.idx1, full["b"]], axis=1),
                np.concatenate([self.prefs.y, fy], axis=1),
                np.concatenate([self.prefs.y_oracle, fyo], axis=1),
            )
            k_new = int(round(self.bank_cfg.held_out * m))
            new_hold = np.zeros((self.hold.shape[0], m), dtype=bool)
            np.put_along_axis(new_hold, np.argsort(rng.random(new_hold.shape), axis=1)[:, :k_new], True, axis=1)
            self.hold = np.concatenate([self.hold, new_hold], axis=1)
            fit = fit_bank(
                comb,
                ensemble_preferences(self.prefs, self.members),
                replace(self.bank_cfg, max_steps=self.cfg.refit_max_steps),
                seed=self.seed * 1000 + stage,
                init=self.bank,
                held_out=self.hold,
            )
            self.bank = fit.bank
            self.stats = compute_stats(self.bank, self.pool)  # over the pool alone: c_lo, c_stop keep their meaning
            accuracy = float(np.nanmean(fit.accuracy))
        save_bank(self.bank_path(stage), self.bank, self.stats, {"stage": stage, "labels": self.prefs.idx0.shape[1]})
        atomic_save_npz(
            self._labels_path(stage),
            idx0=self.prefs.idx0,
            idx1=self.prefs.idx1,
            y=self.prefs.y,
            y_oracle=self.prefs.y_oracle,
            hold=self.hold,
        )
        self.history = [h for h in self.history if h["stage"] < stage] + [
            {
                "stage": stage,
                "labels_per_user": int(self.prefs.idx0.shape[1]),
                "new_labels": int(self.prefs.idx0.shape[1] - before),
                "prior_agreement": agree,
                "held_out_accuracy": accuracy,
                "seconds": round(time.perf_counter() - t0, 1),
            }
        ]
        atomic_write_text(self.out_dir / "history.json", json.dumps(self.history, indent=1))

    def refit(self, state, stage: int, sources: list[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """traversal.Ruler: every user asked about checkpoint ``stage`` (or user u about ``sources[u]``, a round
        of several stages: traversal.round_sources), then the whole wake re-read."""
        self.ask(stage, list(sources) if sources is not None else [stage] * self.pop.n_users)
        table = [self._competence(w) for w in range(len(state.wake))]
        return np.stack([r[0] for r in table]), np.stack([r[1] for r in table])

    # ---------------------------------------------------------------- resume
    def bank_path(self, stage: int) -> Path:
        """Where the bank of stage (or round) ``stage`` is saved: its presence means that refit finished."""
        return self.out_dir / f"bank_{stage:04d}.safetensors"

    def _labels_path(self, stage: int) -> Path:
        return self.out_dir / f"labels_{stage:04d}.npz"

    def restore(self, state) -> None:
        """traversal.Ruler: the stored probes of every wake node, the bank and labels of ``state.bank_version``."""
        self.take_up([n.index for n in state.wake], state.bank_version)

    def take_up(self, keys: list[int], v: int | None) -> None:
        """A resumed run: the stored probes ``keys`` and the bank and labels saved as stage ``v`` (None: the
        models the run began with)."""
        self.probes = {}
        for key in sorted(keys):
            self.probes[key] = load_probe(self.out_dir, key)
        path = self.out_dir / "history.json"
        saved = json.loads(path.read_text()) if path.exists() else []
        self.history = [h for h in saved if v is not None and h["stage"] <= v]
        if v is None:
            self.bank, self.stats, self.prefs, self.hold = self.initial
            return
        self.bank, self.stats, _ = load_bank(self.bank_path(v))
        with np.load(self._labels_path(v)) as z:
            self.prefs = Preferences(z["idx0"], z["idx1"], z["y"], z["y_oracle"])
            self.hold = z["hold"]

    @property
    def labels_per_user(self) -> int:
        """Labels asked of each user (the initial pool pairs and every refit's; some may be skipped queries)."""
        return int(self.prefs.idx0.shape[1])

    @property
    def labels_given(self) -> dict:
        """Labels each user actually gave (not skipped, not asked of a checkpoint that fell everywhere)."""
        got = np.isfinite(self.prefs.y).sum(axis=1)
        return {"mean": float(got.mean()), "min": int(got.min())}

    def summary(self) -> dict:
        """What a results JSON records of the following: its settings, the labels, every refit."""
        return {
            "config": asdict(self.cfg),
            "labels_per_user": self.labels_per_user,
            "labels_given": self.labels_given,
            "history": self.history,
        }


class LatestModels:
    """traversal.Ruler whose models are replaced from outside instead of refitted: the service's, whose people
    are asked about the wake's gaits (its probe segments are query candidates) and are trained while a traversal
    runs. At the end of every round ``latest()`` names the models current now by a JSON-able key (the service's
    bank rows; None: keep the current ones) and ``load(key)`` gives their (bank, stats). When the key changed,
    every stored probe of the wake is read again by the new models (exact, no rollout), as a following ruler's
    refit re-reads it; the stage reward, the probe and Eq. serve read them from then on. Each round's key
    is saved (``models_KKKK.json``) before the state that names it (``bank_version``), so a killed traversal
    resumes with the models it had. Unlike a :class:`FollowingRuler` it holds no history of its own, so it
    can continue a wake (``continues_wake``)."""

    continues_wake = True

    def __init__(
        self,
        task,
        bank: RewardBank,
        stats,
        cfg,
        seed: int,
        segment_len: int,
        members: int,
        out_dir: str | os.PathLike,
        key,
        latest,
        load,
    ):
        from .traversal import ProbeCompetence

        self.out_dir = Path(out_dir)
        self.probe_fn = ProbeCompetence(task, bank, stats, cfg, seed, segment_len, members, store=self.out_dir)
        self.members, self.lcb_kappa = int(members), float(cfg.lcb_kappa)
        key = _plain(key)
        self.key, self.initial = key, (key, bank, stats)
        self.latest, self.load = latest, load

    @property
    def bank(self):
        return self.probe_fn.bank

    @property
    def stats(self):
        return self.probe_fn.stats

    def _use(self, key, bank: RewardBank, stats) -> None:
        self.key, self.probe_fn.bank, self.probe_fn.stats = _plain(key), bank, stats

    # ---------------------------------------------------------------- the probe (traversal.ProbeFn)
    def __call__(self, policy, index: int) -> tuple[np.ndarray, np.ndarray]:
        return self.probe_fn(policy, index)

    def rollout_args(self, policy, index: int) -> tuple:
        return self.probe_fn.rollout_args(policy, index)

    def take(self, index: int, seg, alive) -> tuple[np.ndarray, np.ndarray]:
        return self.probe_fn.take(index, seg, alive)

    # ---------------------------------------------------------------- traversal.Ruler
    def models_path(self, stage: int) -> Path:
        return self.out_dir / f"models_{stage:04d}.json"

    def refit(self, state, stage: int, sources: list[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The models current now (``sources`` is a following ruler's: nobody is asked here) and the wake's
        comp table by them: the state's own when they did not change, else every stored probe read again."""
        from .probes import wake_competence

        got = self.latest()
        changed = got is not None and _plain(got) != self.key
        if changed:
            self._use(got, *self.load(got))
        atomic_write_text(self.models_path(stage), json.dumps({"key": self.key}))
        if not changed:
            return np.asarray(state.comp, dtype=np.float64), np.asarray(state.comp_se, dtype=np.float64)
        idx = [n.index for n in state.wake]
        return wake_competence(self.bank, self.stats, self.out_dir, idx, self.members, self.lcb_kappa)

    def restore(self, state) -> None:
        """The models that wrote the saved comp table: those of ``state.bank_version``'s round, else the first."""
        key, bank, stats = self.initial
        if state.bank_version is not None:
            path = self.models_path(state.bank_version)
            if not path.exists():
                raise FileNotFoundError(f"{path}: the models of round {state.bank_version}, which the state names")
            saved = json.loads(path.read_text())["key"]
            if saved != key:
                bank, stats = self.load(saved)
                key = saved
        self._use(key, bank, stats)


def _plain(key):
    """``key`` as JSON gives it back (tuples as lists): the form keys are compared in."""
    return json.loads(json.dumps(key))


def _pair_scores(bank: RewardBank, comb: Segments, idx: np.ndarray, rows: np.ndarray, members: int) -> np.ndarray:
    """(n*K, c): member row r's segment score of combined segment idx[r // K] (each user's own pairs)."""
    out = np.empty((len(rows), idx.shape[1]), dtype=np.float64)
    for i in range(idx.shape[0]):
        uniq, inv = np.unique(idx[i], return_inverse=True)
        sc = bank.segment_scores(comb.obs[uniq], comb.act[uniq], users=rows[i * members : (i + 1) * members].tolist())
        out[i * members : (i + 1) * members] = sc[:, inv]
    return out
