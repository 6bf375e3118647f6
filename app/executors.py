"""What the worker runs: database rows -> core objects -> core call -> rows and artifacts.

* ``pool_build``: build (or load) the configured pool and register its segments.
* ``train_reward_models``: the users' labels -> ``Preferences`` -> one batched bank; a new
  ``RewardModel`` version per user with its held-out accuracy (against its own labels); a user no
  traversal has covered is onboarded: served at once by Eq. serve over the newest finished wake's stored
  probe segments, read by its new model.
* ``traversal``: CurriPO over the bank of the latest training job; the wake, competences and
  assignments (Eq. serve) written as rows, and for its scripted users the ground truth G of every
  checkpoint (``competence.g``). Its state lives in the artifact directory, published to the artifact
  store after every stage, so a job taken up again after its worker died, by a worker on this machine or on
  another, resumes from the last finished stage.

Every file another process reads (a bank, a checkpoint, its probe segments, a built pool) goes into the artifact
store (``app.store``) in the transaction of the rows that name it, and rows name files by store key.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import func
from sqlmodel import Session, col, select

from curripo_core.compute import Compute, LocalCompute, RayCompute, beating
from curripo_core.config import BankConfig, PPOConfig
from curripo_core.data import Preferences
from curripo_core.following import LatestModels
from curripo_core.policy import load_checkpoint
from curripo_core.pool import build_pool, file_sha256
from curripo_core.probes import PROBE_DIR, wake_competence
from curripo_core.queries import PLAN_CANDIDATES, PLAN_SIZE, most_disagreed, plan_seed
from curripo_core.reward_bank import (
    assemble_bank,
    compute_stats,
    ensemble_preferences,
    fit_bank,
    member_rows,
    pool_input_stats,
    save_bank,
)
from curripo_core.traversal import Grow, TraversalConfig, TraversalState, WakeNode, build_traversal, serve
from curripo_core.traversal import Traversal as CoreTraversal

from .crud import latest_reward_models, upsert_assignment
from .ground_truth import checkpoint_g, scripted_population
from .jobs import Reporter
from .models import (
    AssignedBy,
    Checkpoint,
    Competence,
    Job,
    JobKind,
    JobStatus,
    PairQuery,
    Preference,
    QueryPurpose,
    RewardModel,
    Segment,
    TraversalRun,
    User,
    pk,
    utcnow,
)
from .pool_state import PoolState
from .segment_source import SegmentSet, SegmentSource, stored_probes
from .settings import Settings
from .store import fetch, key_of, publish, publish_tree, restore_tree

log = logging.getLogger("curripo.executors")


def _traversal_row(s: Session, tid: int) -> TraversalRun:
    trav = s.get(TraversalRun, tid)
    if trav is None:
        raise LookupError(f"traversal {tid} does not exist")
    return trav


def _write_traversal(s: Session, rep: Reporter, tid: int, **values: Any) -> TraversalRun:
    """In ``s``'s open transaction: the job's fence (its row locked until commit, Superseded if it is no longer this
    run's), then ``values`` on the traversal row. The job row first, as every writer of both rows takes them (the
    stale sweep, a cancel, a run's end): with the traversal row first, a sweep holding the job row would wait on the
    traversal row while this waited on the job row, a deadlock PostgreSQL breaks by aborting one of the two."""
    rep.fence(s)
    trav = _traversal_row(s, tid)
    for k, v in values.items():
        setattr(trav, k, v)
    s.add(trav)
    return trav


def bank_rows(bank_members: list) -> tuple[list[tuple[str, int]], int]:
    """A traversal's members (per user [bank file, index] or [bank file, index, K]: its K models at rows
    index * K ... + K - 1) -> the bank rows to assemble, user-major, and the models per user. Users whose latest
    models hold different K (trained under different settings) are read by one model each, their first."""
    ks = {int(m[2]) if len(m) > 2 else 1 for m in bank_members}
    k = ks.pop() if len(ks) == 1 else 1
    rows = [(str(m[0]), r) for m in bank_members for r in member_rows(int(m[1]), int(m[2]) if len(m) > 2 else 1)[:k]]
    return rows, k


def own_stages(st: TraversalState) -> int:
    """The stages a traversal ran itself (a continued one's inherited checkpoints, pi_0 among them, are not)."""
    return len(st.wake) - max(1, st.inherited)


def stage_user(node: WakeNode, users: list[int]) -> int | None:
    """The id of the user whose model a wake node's stage optimised: its column's, or for an inherited stage of
    a user the continuation does not cover, the id the parent had (grow_state's ``user_gone``)."""
    if node.user is not None:
        return users[node.user]
    gone = node.info.get("user_gone")
    return None if gone is None else int(gone)


@dataclass
class Labels:
    """What a training reads (``Executors._labels``)."""

    prefs: Preferences
    """(N, H + T) per user: its held-out pairs, then its training pairs (NaN-padded)."""
    held_out: np.ndarray
    """(N, H + T) bool: the held-out columns (fit_bank's caller split)."""
    counts: list[int]
    heldout: list[int]
    """per user, its decided held-out answers (the pairs its accuracy is measured on: not equal, not skipped)."""
    other_pool: int
    through: int | None
    asked: dict[int, set[tuple[int, int]]]
    """per user, every pair (indices into ``segments``, as asked) it was put, answered or not."""
    segments: SegmentSet
    """what the indices index: the pool's segments, then probe segments."""


LABEL = {"a": 1.0, "b": 0.0, "equal": 0.5}  # y = 1: the first segment (a) preferred (idx1 = a)


class Executors:
    def __init__(self, settings: Settings, engine, pool: PoolState):
        self.settings, self.engine, self.pool = settings, engine, pool
        self.segments = SegmentSource(settings, pool, engine)
        self.compute: Compute = (
            RayCompute(address=settings.ray_address) if settings.compute == "ray" else LocalCompute()
        )  # a RayCompute starts or joins Ray on its first stage, not here

    def table(self) -> dict:
        return {
            JobKind.pool_build: self.pool_build,
            JobKind.train_reward_models: self.train_reward_models,
            JobKind.traversal: self.traversal,
        }

    # ------------------------------------------------------------------ pool
    def pool_build(self, job: Job, rep: Reporter) -> dict:
        st = self.settings
        with beating(rep.touch):  # its policies' PPO rollouts beat, here, in its processes or as Ray tasks
            p = build_pool(
                st.task, st.pool_profile, st.data_dir, progress=lambda f, m: rep(0.95 * f, m), compute=self.compute
            )
        with Session(self.engine) as s:
            if not self.pool.shipped():  # built here: processes elsewhere load it from the store
                publish(s, st, p.path)
                s.commit()
            n = self.pool.register_segments(s)
        return {"segments": n, "path": str(p.path), "velocity": p.velocity_summary()}

    # ------------------------------------------------------------------ bank
    def _labels(self, s: Session, users: list[int]) -> Labels:
        """The users' labels on the current pool's segments and the probe segments registered on it (held-out
        queries apart: never trained on, the accuracy is theirs), over one segment set (SegmentSource.
        segment_set: the pool, the newest traversal's probe segments, any other probe segment they labelled);
        how many were on another pool's (a pool shipped with a new key leaves earlier labels behind: they say
        nothing about the new segments) or on probe segments whose files are gone; every pair each user was
        asked; and the highest preference id read (None: no label)."""
        # the labels up to the newest one now: those read below are exactly the ones up to ``through``
        through = s.exec(select(func.max(Preference.id)).where(col(Preference.user_id).in_(users))).one()
        rows = s.exec(
            select(Preference.user_id, Preference.choice, PairQuery)
            .join(PairQuery, col(PairQuery.id) == Preference.query_id)
            .where(col(Preference.user_id).in_(users), col(Preference.id) <= (through or 0))
            .order_by(col(Preference.id))
        ).all()
        pairs = s.exec(
            select(PairQuery.user_id, PairQuery.seg_a, PairQuery.seg_b).where(col(PairQuery.user_id).in_(users))
        ).all()
        mine = col(PairQuery.user_id).in_(users)
        named = select(PairQuery.seg_a).where(mine).union(select(PairQuery.seg_b).where(mine))
        probe_ids = s.exec(
            select(Segment.id).where(col(Segment.id).in_(named), col(Segment.checkpoint_id).is_not(None))
        ).all()
        sset = self.segments.segment_set(s, [i for i in probe_ids if i is not None])
        index = sset.index
        hold: dict[int, list] = {u: [] for u in users}
        train: dict[int, list] = {u: [] for u in users}
        other_pool = 0
        for uid, choice, q in rows:
            a, b = q.seg_a, q.seg_b
            if a not in index or b not in index:
                other_pool += 1
                continue
            fold = hold if q.purpose == QueryPurpose.heldout else train
            fold[uid].append((index[b], index[a], LABEL.get(choice, np.nan)))
        asked: dict[int, set[tuple[int, int]]] = {u: set() for u in users}
        for uid, a, b in pairs:
            if a in index and b in index:
                asked[uid].add((index[a], index[b]))
        counts = [sum(1 for x in hold[u] + train[u] if np.isfinite(x[2])) for u in users]
        heldout = [sum(1 for x in hold[u] if np.isfinite(x[2]) and x[2] != 0.5) for u in users]  # fit_bank's "decided"
        H = max(1, max(len(v) for v in hold.values()))  # fit_bank holds out as many pairs in every row
        T = max(1, max(len(v) for v in train.values()))
        idx0 = np.zeros((len(users), H + T), np.int64)  # padding: NaN labels train on and count for nothing
        idx1 = np.zeros((len(users), H + T), np.int64)
        y = np.full((len(users), H + T), np.nan, np.float32)
        for i, u in enumerate(users):
            for j, (i0, i1, lab) in [*enumerate(hold[u]), *((H + k, x) for k, x in enumerate(train[u]))]:
                idx0[i, j], idx1[i, j], y[i, j] = i0, i1, lab
        mask = np.zeros((len(users), H + T), dtype=bool)
        mask[:, :H] = True
        return Labels(Preferences(idx0, idx1, y, y.copy()), mask, counts, heldout, other_pool, through, asked, sset)

    @staticmethod
    def _plan(bank, members: int, sset: SegmentSet, row: int, seed: int, exclude: set[tuple[int, int]]) -> list | None:
        """A user's prepared list (queries.most_disagreed over every segment of ``sset``, the pool's and the
        probe segments'), as pairs of segment ids; None without an ensemble."""
        if members < 2:
            return None
        seg = sset.segments
        return [
            [sset.ids[int(a)], sset.ids[int(b)]]
            for a, b in most_disagreed(
                bank, members, seg.obs, seg.act, row, PLAN_SIZE, seed, PLAN_CANDIDATES, exclude=exclude
            )
        ]

    def _replan_quietly(self, users: list[int], touch: Callable[[], None] | None = None) -> None:
        """_replan, best-effort: a failure is logged and the traversal goes on (the lists prepared at the last
        training stay; they are still the model's most disagreed pool pairs)."""
        try:
            self._replan(users, touch)
        except Exception:
            log.exception("preparing the next pairs of users %s again after a stage failed; their lists stay", users)

    def _replan(self, users: list[int], touch: Callable[[], None] | None = None) -> int:
        """Prepare again the lists of ``users``' latest models (an ensemble's) over the segment set as it now
        is: after a stage, its checkpoint's probe segments are candidates. Same seed as the training's list:
        the list is a function of the model, the asked pairs and the segment set. Returns the lists written.
        ``touch`` is called after each user's (the job's stall watch: Reporter.touch)."""
        with Session(self.engine) as s:
            latest = [m for m in latest_reward_models(s, users).values() if m.members >= 2]
            if not latest:
                return 0
            lab = self._labels(s, [m.user_id for m in latest])
        plans = {}
        for m in latest:
            bank, _ = self._assemble([(m.bank_path, r) for r in member_rows(m.bank_index, m.members)])
            seed = plan_seed(m.user_id, m.version)
            plans[pk(m)] = self._plan(bank, m.members, lab.segments, 0, seed, lab.asked[m.user_id])
            if touch is not None:
                touch()
        with Session(self.engine) as s:
            for mid, plan in plans.items():
                row = s.get(RewardModel, mid)
                if row is not None:
                    row.query_plan = plan
                    s.add(row)
            s.commit()
        return len(plans)

    def train_reward_models(self, job: Job, rep: Reporter) -> dict:
        pool = self.pool.get()
        if pool is None:
            raise RuntimeError("the pool is not built yet; its build job must finish first")
        users = [int(u) for u in job.params["user_ids"]]
        with Session(self.engine) as s:
            lab = self._labels(s, users)
            versions = [
                (s.exec(select(func.max(RewardModel.version)).where(RewardModel.user_id == u)).one() or 0) + 1
                for u in users
            ]
        K = self.settings.reward_ensemble
        cfg = BankConfig(ensemble=K)
        rep(0.0, f"fitting {len(users)} x {K} reward models", force=True)
        fit = fit_bank(
            lab.segments.segments,
            ensemble_preferences(lab.prefs, K),
            cfg,
            seed=pk(job),
            threads=1,
            progress=lambda step, mx, acc: rep(0.85 * step / mx, f"step {step}, held-out accuracy {acc:.3f}"),
            held_out=np.repeat(lab.held_out, K, axis=0),  # row u*K + k is user u's k-th member
            input_stats=pool_input_stats(pool.segments),  # the pool's normaliser, whatever probe segments join
        )
        stats = compute_stats(fit.bank, pool.segments)  # percentiles stay over the pool (docs/decisions.md)
        out = self.settings.artifacts / "banks"
        out.mkdir(parents=True, exist_ok=True)
        path = out / f"bank-job{job.id}.safetensors"
        save_bank(
            path,
            fit.bank,
            stats,
            {"user_ids": users, "members": K, "pool": str(pool.path), "job_id": job.id, "config": asdict(cfg)},
        )
        rep(0.9, "preparing each user's next pairs", force=True)
        plans = []
        for i, u in enumerate(users):
            plans.append(self._plan(fit.bank, K, lab.segments, i, plan_seed(u, versions[i]), lab.asked[u]))
            rep.touch()
        accuracy = [float(np.nanmean(a)) if np.isfinite(a).any() else None for a in fit.accuracy.reshape(-1, K)]
        onboard = self._onboarding(users, fit.bank, stats, K)
        with Session(self.engine) as s:
            bank_key = publish(s, self.settings, path)
            onboarded = self._write_onboarding(s, users, onboard)
            for i, u in enumerate(users):
                s.add(
                    RewardModel(
                        user_id=u,
                        version=versions[i],
                        accuracy=accuracy[i],
                        heldout_pairs=lab.heldout[i],
                        label_count=lab.counts[i],
                        bank_path=bank_key,
                        bank_index=i,
                        members=K,
                        query_plan=plans[i],
                        job_id=job.id,
                        labels_through=lab.through,
                    )
                )
            result = {
                "bank_path": bank_key,
                "users": users,
                "members": K,
                "accuracy": accuracy,
                "steps": fit.steps,
                "labels_on_other_pools": lab.other_pool,
                "onboarded": onboarded,
            }
            rep.finish(s, result)  # still this run's job, and its end in the results' own commit
            s.commit()
        return result

    def _assemble(self, rows: list[tuple[str, int]]):
        """assemble_bank over stored bank names (store keys, or the absolute paths of rows from before it)."""
        local = {p: fetch(self.engine, self.settings, p) for p in {p for p, _ in rows}}
        return assemble_bank([(local[p], r) for p, r in rows])

    # ------------------------------------------------------------------ onboarding
    def _onboarding(
        self, users: list[int], bank, stats, members: int = 1
    ) -> tuple[int, dict[int, tuple[int, float]]] | None:
        """Eq. serve over the wake of the newest finished traversal whose probe segments are stored (and whose
        checkpoints take this bank's observations), read by the new models (one batched pass per checkpoint,
        no rollout): (traversal id, {user id: (checkpoint id, competence)}) for every trained user; None when
        no such traversal exists, or when reading it fails (logged: onboarding is best-effort, the new
        models are kept and the users wait for a traversal as before). Whom it is written for is decided at
        the write (``_write_onboarding``)."""
        try:
            return self._onboarding_picks(users, bank, stats, members)
        except Exception:
            log.exception("onboarding users %s failed; their models are kept, and a traversal will serve them", users)
            return None

    def _onboarding_picks(
        self, users: list[int], bank, stats, members: int
    ) -> tuple[int, dict[int, tuple[int, float]]] | None:
        with Session(self.engine) as s:
            done = s.exec(
                select(TraversalRun.id)
                .where(col(TraversalRun.status) == JobStatus.succeeded)
                .order_by(col(TraversalRun.id).desc())
                .limit(20)
            ).all()
            for tid in (t for t in done if t is not None):  # primary keys: never NULL
                work = self.settings.traversal_dir(tid)
                ck: dict[int, int] = {
                    w: c
                    for w, c in s.exec(
                        select(Checkpoint.wake_index, Checkpoint.id).where(
                            Checkpoint.traversal_id == tid, Checkpoint.obs_dim == bank.obs_dim
                        )
                    ).all()
                    if c is not None
                }
                if ck and stored_probes(self.engine, self.settings, tid).issuperset(ck):
                    restore_tree(self.engine, self.settings, work / PROBE_DIR)  # stored by a worker elsewhere
                    break
            else:
                return None
        indices = sorted(ck)
        comp = wake_competence(bank, stats, work, indices, members)[0]  # (W, N): the members' mean
        pick = serve(comp)
        return tid, {u: (ck[indices[int(pick[i])]], float(comp[pick[i], i])) for i, u in enumerate(users)}

    @staticmethod
    def _write_onboarding(
        s: Session, users: list[int], onboard: tuple[int, dict[int, tuple[int, float]]] | None
    ) -> dict[str, dict]:
        """Assignments for the users no traversal has covered (none yet, or an earlier onboarding's), in the
        caller's transaction; a traversal's own assignment is never replaced (crud.upsert_assignment)."""
        if onboard is None:
            return {}
        tid, picks = onboard
        out: dict[str, dict] = {}
        for u in sorted(users):  # the order every writer of assignments takes (no lock-order deadlock)
            ck_id, c = picks[u]
            if upsert_assignment(s, u, ck_id, tid, c, AssignedBy.onboarding):
                out[str(u)] = {"checkpoint_id": ck_id, "traversal_id": tid, "competence": c}
        return out

    # ------------------------------------------------------------------ traversal
    def traversal(self, job: Job, rep: Reporter) -> dict:
        pool = self.pool.get()
        if pool is None:
            raise RuntimeError("the pool is not built yet")
        tid = int(job.params["traversal_id"])
        with Session(self.engine) as s:
            trav = _write_traversal(s, rep, tid, status=JobStatus.running)  # a cancel or a re-queue: nothing written
            s.commit()
            if not trav.bank_members:
                raise RuntimeError(f"traversal {tid} has no reward models to train against")
            rows_, K = bank_rows(trav.bank_members)
            users = list(trav.user_ids)
            params = dict(trav.params)
            grow, dims = None, set()
            if trav.continued_from is not None:
                parent = _traversal_row(s, trav.continued_from)
                restore_tree(self.engine, self.settings, self.settings.traversal_dir(trav.continued_from))
                grow = Grow(self.settings.traversal_dir(trav.continued_from), tuple(parent.user_ids), tuple(users))
                dims = set(s.exec(select(Checkpoint.obs_dim).where(Checkpoint.traversal_id == parent.id)).all())
            rows = s.exec(select(User.id, User.scripted).where(col(User.id).in_(users))).all()
            profiles = {uid: p for uid, p in rows if uid is not None}  # primary keys: never NULL, all kept
        bank, stats = self._assemble(rows_)  # each user's latest model(s), from whichever job's file
        if grow is not None and dims != {bank.obs_dim}:
            raise RuntimeError(
                f"traversal {trav.continued_from}'s checkpoints take {sorted(dims)} observations, the users' current "
                f"reward models {bank.obs_dim} (another task's pool): its wake cannot be continued"
            )
        cfg = TraversalConfig(**params)
        ppo_cfg = PPOConfig()
        measure = self._ground_truth(pool.task, tid, users, profiles, cfg.probe_steps)

        seed = tid
        work = self.settings.traversal_dir(tid)
        restore_tree(self.engine, self.settings, work)  # its stages so far, if another worker ran them
        # the users' models follow the policies through the people: a model trained while the traversal runs
        # (on labels of the wake's gaits, which the queries offer) is read from the end of the next round on
        ruler: LatestModels
        ruler = LatestModels(
            pool.task,
            bank,
            stats,
            cfg,
            seed,
            pool.segments.length,
            K,
            work,
            key=rows_,
            latest=lambda: self._latest_rows(tid, users, K, ruler.key),
            load=self._assemble,
        )

        def callback(ev: dict) -> None:
            frac = min(ev["steps_used"] / cfg.budget_steps, 1.0)
            if ev["event"] == "stage_start":
                rep(frac, f"stage {ev['stage']}: user {users[ev['user']]}, {ev['steps_used']:,} steps", force=True)
            elif ev["event"] == "stage_done":
                record()
                self._replan_quietly(users, rep.touch)
                rep(frac, f"stage {ev['stage']} done; min coverage {ev['min_coverage']:.2f}", force=True)
            elif ev["event"] == "alive":  # a round's call (a Ray task's PPO rollout or probe) made progress
                rep.touch()
            elif ev["event"] == "running":  # a round's Ray tasks are being waited on, every second: alive only
                rep.check_cancel()  # if they beat ("alive"), so a hung task stalls its job (app/jobs.py)

        recorded: list = [None]  # the models whose reading the recorded competences hold (None: not known here)

        def record() -> None:  # the wake's new rows; the recorded ones read again only when the models changed
            self._record_wake(tid, core, users, rep, measure, reread=recorded[0] != ruler.key)
            recorded[0] = ruler.key

        def stage_progress(log: dict) -> None:  # every PPO rollout: progress (within the stage), heartbeat, cancel
            done = core.state.steps_used + core.steps_in_stage + log["steps"]  # finished stages, a race's first run
            rep(min(done / cfg.budget_steps, 1.0), f"PPO {log['steps']:,} steps in this stage")

        core = build_traversal(
            pool.task,
            bank,
            stats,
            cfg,
            ppo_cfg,
            seed,
            pool.segments.length,
            out_dir=work,
            callback=callback,
            stage_progress=stage_progress,
            store_probes=True,  # every checkpoint's probe segments: users who join later are served from them
            grow=grow,
            members=K,
            ruler=ruler,  # (it stores the probes: its re-reading needs them)
            compute=self.compute,
        )
        if core.state.inherited:
            with Session(self.engine) as s:
                _write_traversal(s, rep, tid, inherited=core.state.inherited)
                s.commit()
        res = core.run()
        record()
        self._replan_quietly(users)
        assignment = serve(res.state.comp_array)
        with Session(self.engine) as s:
            ck = {c.wake_index: c for c in s.exec(select(Checkpoint).where(Checkpoint.traversal_id == tid)).all()}
            comp = res.state.comp_array
            for i, u in sorted(enumerate(users), key=lambda iu: iu[1]):  # the writers' one order
                w = int(assignment[i])
                upsert_assignment(s, u, pk(ck[w]), tid, float(comp[w, i]), AssignedBy.traversal)
            result = {
                "traversal_id": tid,
                "stop_reason": res.state.stop_reason,
                "stop_detail": res.state.stop_detail,
                "stages": own_stages(res.state),  # as stage_count: a continuation's own, as its env_steps
                "env_steps": res.state.steps_used,
            }
            rep.finish(s, result)  # still this run's job, and its end in the results' own commit; its row first
            trav = _traversal_row(s, tid)  # (_write_traversal's order: the job row, then the traversal row)
            trav.status, trav.stop_reason = JobStatus.succeeded, res.state.stop_reason
            trav.stop_detail = (res.state.stop_detail or "")[:500] or None
            trav.stage_count, trav.env_steps, trav.finished_at = own_stages(res.state), res.state.steps_used, utcnow()
            s.add(trav)
            s.commit()
        return result

    def _latest_rows(self, tid: int, users: list[int], K: int, current: list) -> list[tuple[str, int]]:
        """The bank rows of ``users``' latest models now (LatestModels' key; ``current``: the rows it reads, K a
        user). A user whose latest model cannot be read as K members (trained under another ensemble size while
        the traversal reads K > 1), or who has none, keeps its rows of ``current`` (logged); with K = 1 (a
        traversal over users of different K) every user is read by its first member, as bank_rows does."""
        with Session(self.engine) as s:
            latest = latest_reward_models(s, users)
        rows: list[tuple[str, int]] = []
        for i, u in enumerate(users):
            m = latest.get(u)
            if m is None or (K > 1 and m.members != K):
                log.warning(
                    "traversal %s keeps reading user %s's model it read: its latest has no %d members", tid, u, K
                )
                rows += [(str(p), int(r)) for p, r in current[i * K : (i + 1) * K]]
            else:
                rows += [(m.bank_path, r) for r in member_rows(m.bank_index, m.members)[:K]]
        return rows

    @staticmethod
    def _ground_truth(
        task, tid: int, users: list[int], profiles: Mapping[int, Mapping[str, Any] | None], horizon: int
    ) -> Callable[[int, Path], dict[int, float]] | None:
        """For the traversal's scripted users: checkpoint (wake index, file) -> {user column: G(w, u)}.
        None when every user is a person (no ground truth to measure)."""
        scripted = {u: p for u in users if (p := profiles.get(u)) is not None}
        cols = [i for i, u in enumerate(users) if u in scripted and len(scripted[u]["target"]) == task.n_features]
        if not cols:
            return None
        pop = scripted_population(task, [scripted[users[i]] for i in cols])

        def measure(wake_index: int, path: Path) -> dict[int, float]:
            policy, _ = load_checkpoint(path)  # the file that is served, not the trainer's live copy
            G = checkpoint_g(task, policy, pop, horizon, tid, wake_index)
            return {i: float(g) for i, g in zip(cols, G)}

        return measure

    def _record_wake(
        self,
        tid: int,
        core: CoreTraversal,
        users: list[int],
        rep: Reporter,
        measure: Callable[[int, Path], dict[int, float]] | None = None,
        reread: bool = True,
    ) -> None:
        """Rows for every wake node not yet recorded (idempotent: a resumed job re-runs it safely), with
        the scripted users' G measured first, outside the transaction that writes the rows; with ``reread``,
        the competences already recorded are set to the table's (newer models read it again)."""
        st = core.state
        if core.out_dir is None:
            raise ValueError("the traversal has no out_dir, so its checkpoints have no files to record")
        with Session(self.engine) as s:
            known = set(s.exec(select(Checkpoint.wake_index).where(Checkpoint.traversal_id == tid)).all())
        G: dict[int, dict[int, float]] = {}
        if measure is not None:
            for node in st.wake:
                if node.index not in known:
                    G[node.index] = measure(node.index, core.out_dir / node.checkpoint)
        with Session(self.engine) as s:
            have = {c.wake_index: c for c in s.exec(select(Checkpoint).where(Checkpoint.traversal_id == tid)).all()}
            if have and reread:  # the recorded checkpoints' competences as the table now reads them
                now = {
                    (pk(have[n.index]), users[i]): float(v)
                    for n in st.wake
                    if n.index in have
                    for i, v in enumerate(st.comp[n.index])
                }
                for row in s.exec(
                    select(Competence).where(col(Competence.checkpoint_id).in_([pk(c) for c in have.values()]))
                ):
                    v = now.get((row.checkpoint_id, row.user_id))
                    if v is not None and v != row.value:
                        row.value = v
                        s.add(row)
            for node in st.wake:
                if node.index in have:
                    continue
                path = core.out_dir / node.checkpoint
                pol = core.policies[node.index]
                c = Checkpoint(
                    traversal_id=tid,
                    wake_index=node.index,
                    parent_id=None if node.parent is None else have[node.parent].id,
                    user_id=stage_user(node, users),
                    stage=node.stage,
                    path=key_of(self.settings, path),
                    sha256=file_sha256(path),
                    obs_dim=pol.obs_dim,
                    act_dim=pol.act_dim,
                )
                s.add(c)
                s.flush()
                self.segments.register_probes(s, c, core.out_dir)  # its gaits: a person can be asked about them
                have[node.index] = c
                g = G.get(node.index, {})
                s.add_all(
                    [
                        Competence(checkpoint_id=pk(c), user_id=users[i], value=float(v), g=g.get(i))
                        for i, v in enumerate(st.comp[node.index])
                    ]
                )
            # the checkpoints, their probes and the state so far, with the rows that name them: another replica
            # serves them, another worker resumes from them
            publish_tree(s, self.settings, core.out_dir)
            # still this run's job: results and a re-queue cannot interleave
            _write_traversal(s, rep, tid, stage_count=own_stages(st), env_steps=st.steps_used)
            s.commit()
