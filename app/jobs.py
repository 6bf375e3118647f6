"""Durable jobs: rows in the ``job`` table, claimed atomically by worker processes.

* ``enqueue`` writes a queued row; the API never runs heavy work itself.
* ``claim`` takes the oldest queued job in ONE atomic statement (PostgreSQL: a ``FOR UPDATE SKIP
  LOCKED`` sub-select; SQLite: the UPDATE holds the database write lock), so no job runs twice even
  with several workers.
* A running job heartbeats; ``requeue_stale`` gives a job whose worker stopped heartbeating back to
  the queue (its executor resumes from what it saved), up to ``MAX_ATTEMPTS``, then fails it with
  the reason.
* ``Reporter`` is the executor's handle: progress (throttled writes) and the cancel flag.
* A job that heartbeats but reports no progress for ``stall_s`` (its executor hung: a deadlock, a wait that never
  ends) is re-queued, or failed after MAX_ATTEMPTS, with the reason; a worker process then exits, so its supervisor
  (``serve``'s, or a container's) starts a fresh one, since the hung thread cannot be stopped from inside.
* Fencing: a run owns its job only while the row is running under the same attempt number it was
  claimed with. Every write a run makes to its job row is one conditional UPDATE on exactly that
  (so a re-queue in between makes it match nothing), and executors call ``Reporter.fence(session)``
  inside each transaction that writes results elsewhere: it takes the job row's write lock until
  that commit, so re-queue and results cannot interleave. A worker presumed dead whose job was
  re-queued (and maybe claimed again) finds out at its next write, stops (``Superseded``) and writes
  nothing more.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import threading
import time
import traceback
from collections.abc import Callable
from datetime import timedelta
from typing import Any, cast

from sqlalchemy import ColumnElement, DateTime, bindparam, text, update
from sqlalchemy.engine import CursorResult, Engine, Result
from sqlalchemy.exc import DBAPIError
from sqlmodel import Session, col, select

from .db import db_unavailable
from .models import Job, JobKind, JobStatus, TraversalRun, pk, utcnow

log = logging.getLogger("curripo.jobs")
MAX_ATTEMPTS = 3
HEARTBEAT_S = 2.0
STALE_S = 20.0
STALL_WATCHED: tuple[str, ...] = (JobKind.train_reward_models, JobKind.traversal, JobKind.pool_build)
"""the kinds watched for a stall (Settings.job_stall_s): their executors report, or touch, at least every few minutes
(a fitting step, a PPO rollout, each user's pairs prepared; PPO beats after every rollout, curripo_core.compute.beat,
wherever it runs: in the executor's thread, in a pool build's worker processes, as a Ray task, so a Ray task or a
pool process that hangs stalls its job too)."""
STALL_EXIT = 75
"""the exit code of a worker process that gave its hung job back (EX_TEMPFAIL: start it again)."""


class Cancelled(Exception):
    """Raised inside an executor when its job's cancel flag is set."""


class Superseded(Exception):
    """Raised inside an executor whose job was taken from it (re-queued as stale, maybe re-claimed)."""


HAND_BACK_BEFORE = 0.9
"""a job hands back only at a report below this fraction: in its last tenth it writes what it made (a fitted bank,
a built pool), which a hand-back would throw away."""


class HandBack(Exception):
    """Raised inside an executor whose worker was asked to stop (SIGTERM: a restart, a deploy): its job goes back to
    the queue, this attempt not counted, and resumes elsewhere from what it recorded."""


def rowcount(result: Result[Any]) -> int:
    """Rows an UPDATE matched (``Session.execute`` is typed as returning a ``Result``; for an UPDATE
    it is a ``CursorResult``, which has ``rowcount``)."""
    return cast(CursorResult[Any], result).rowcount


def enqueue(session: Session, kind: str, params: dict | None = None) -> Job:
    job = Job(kind=kind, params=params or {})
    session.add(job)
    session.commit()
    session.refresh(job)
    return job


LANES: dict[str, tuple[str, ...] | None] = {"any": None, "short": (JobKind.train_reward_models,)}
"""The job kinds a worker of each lane claims (None: every kind). A ``short`` worker runs only reward-model
training, so a person's own model never waits behind a traversal or a pool build (``serve`` starts one
beside its general workers)."""


CLAIM_LOCK = 0x63757272
"""PostgreSQL advisory lock key that serialises claims (SQLite's UPDATE holds the database's write lock)."""


def claim(engine: Engine, worker_id: str, kinds: tuple[str, ...] | None = None) -> int | None:
    """Atomically mark the oldest queued job (of ``kinds``, default any) running for ``worker_id``; its id, or None.
    A training job waits while another training runs (any worker's): training is one job at a time."""
    params: dict = {"w": worker_id, "now": utcnow()}
    lock = " FOR UPDATE SKIP LOCKED" if engine.dialect.name == "postgresql" else ""
    only = ""
    if kinds is not None:
        only = " AND kind IN :kinds"
        params["kinds"] = [str(k) for k in kinds]
    # reward-model training runs one job at a time (two lanes could otherwise train one user twice at once:
    # the later commit would fail on its version, or the older labels would become the newest model)
    one_training = (
        " AND (kind <> :train OR NOT EXISTS (SELECT 1 FROM job AS r WHERE r.status = 'running' AND r.kind = :train))"
    )
    params["train"] = str(JobKind.train_reward_models)
    sql = text(
        "UPDATE job SET status = 'running', worker_id = :w, started_at = COALESCE(started_at, :now), "
        "heartbeat_at = :now, attempts = attempts + 1 "
        f"WHERE id = (SELECT id FROM job WHERE status = 'queued'{only}{one_training} ORDER BY id LIMIT 1{lock}) "
        "AND status = 'queued' RETURNING id"
    )
    sql = sql.bindparams(bindparam("now", type_=DateTime(timezone=True)))
    if kinds is not None:
        sql = sql.bindparams(bindparam("kinds", expanding=True))
    with engine.begin() as conn:
        if engine.dialect.name == "postgresql":  # claims one at a time, so "no training runs" holds at commit
            conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": CLAIM_LOCK})
        row = conn.execute(sql, params).first()
    return None if row is None else int(row[0])


def requeue_stale(engine: Engine, stale_s: float = STALE_S) -> list[int]:
    """Jobs running without a heartbeat for ``stale_s``: back to queued, or failed after MAX_ATTEMPTS.
    Each change is conditional on the row being as it was read (running, same attempt, still stale),
    so a run that heartbeats or finishes meanwhile keeps its job."""
    cutoff = utcnow() - timedelta(seconds=stale_s)
    return _requeue(engine, [col(Job.heartbeat_at) < cutoff], "stopped heartbeating")


def requeue_stalled(engine: Engine, job_id: int, attempt: int, stall_s: float, worker: str | None = None) -> bool:
    """The job's attempt ``attempt`` (by ``worker``, when given), still running, taken for hung: queued again, or
    failed after MAX_ATTEMPTS, saying so (whether it matched)."""
    why = f"stalled (no progress reported for {stall_s:g} s)"
    mine = [col(Job.id) == job_id, col(Job.attempts) == attempt]
    return bool(_requeue(engine, mine if worker is None else [*mine, col(Job.worker_id) == worker], why))


def requeue_dead(engine: Engine, worker_ids: list[str]) -> list[int]:
    """Jobs held by workers known to be dead (``serve`` reaped the process): back to queued at once,
    or failed after MAX_ATTEMPTS, without waiting for their heartbeat to go stale."""
    if not worker_ids:
        return []
    return _requeue(engine, [col(Job.worker_id).in_(worker_ids)], "died")


def _requeue(engine: Engine, which: list[ColumnElement[bool]], why: str) -> list[int]:
    out: list[int] = []
    with Session(engine) as s:
        found = s.exec(select(Job).where(col(Job.status) == JobStatus.running, *which)).all()
        for job in found:
            final: JobStatus | None = None  # the end it gives the job (None: queued again)
            if job.cancel_requested:
                final = JobStatus.cancelled
                values = {
                    "status": JobStatus.cancelled,
                    "finished_at": utcnow(),
                    "error": "cancelled (its worker had died)",
                }
            elif job.attempts >= MAX_ATTEMPTS:
                final = JobStatus.failed
                values = {
                    "status": JobStatus.failed,
                    "finished_at": utcnow(),
                    "error": f"its worker {why} {job.attempts} times (worker {job.worker_id}); giving up",
                }
            else:
                values = {
                    "status": JobStatus.queued,
                    "worker_id": None,
                    "message": f"re-queued: its worker {why} (attempt {job.attempts})",
                }
            r = s.execute(
                update(Job)
                .where(
                    col(Job.id) == pk(job),
                    col(Job.status) == JobStatus.running,
                    col(Job.attempts) == job.attempts,
                    *which,
                )
                .values(**values)
                .execution_options(synchronize_session=False)
            )  # SQLite's naive datetimes
            if rowcount(r) == 1:
                out.append(pk(job))
                if final is not None:
                    end_traversal_row(s, pk(job), final)
        s.commit()
    return out


def end_traversal_row(s: Session, job_id: int, status: JobStatus) -> None:
    """A traversal job that ended without its results (failed, cancelled): its traversal row says so too (the
    executor writes running and succeeded; without this a failed one's row stayed "running"). In ``s``'s
    transaction; no row (another kind of job) changes nothing."""
    s.execute(
        update(TraversalRun)
        .where(col(TraversalRun.job_id) == job_id, col(TraversalRun.status) != JobStatus.succeeded)
        .values(status=status)
        .execution_options(synchronize_session=False)
    )


class Reporter:
    """Progress and cancel for one running job (thread-safe; DB writes at most every 0.5 s)."""

    def __init__(
        self,
        engine: Engine,
        job_id: int,
        attempt: int | None = None,
        stopping: threading.Event | None = None,
        worker: str | None = None,
    ):
        """``attempt`` and ``worker``: the claim this run owns the job by (None: any). ``stopping``: set when the
        worker is to stop; the next report then hands the job back (HandBack)."""
        self.engine, self.job_id, self.attempt, self.stopping = engine, job_id, attempt, stopping
        self.worker = worker
        self._frac = 0.0  # the latest report's
        self.reported_at = time.monotonic()  # the latest report's that said something new, for the stall watch
        self._said: tuple[float, str] | None = None
        self._last = 0.0
        self._lock = threading.Lock()
        self.cancelled = False
        self.superseded = False
        self.finished: dict | None = None
        """the result ``finish`` wrote with the executor's own results (run_one then writes no end of its own)."""

    def _mine(self) -> list[ColumnElement[bool]]:
        # the attempt alone does not name a run: a hand-back takes its attempt back (attempts - 1), so the next
        # claim, by another worker, runs under the same number; the claiming worker's id tells the two apart
        cond = [col(Job.id) == self.job_id, col(Job.status) == JobStatus.running]
        if self.attempt is not None:
            cond.append(col(Job.attempts) == self.attempt)
        if self.worker is not None:
            cond.append(col(Job.worker_id) == self.worker)
        return cond

    def _lost(self) -> Superseded:
        self.superseded = True
        return Superseded(f"job {self.job_id} is no longer this run's (attempt {self.attempt})")

    def fence(self, session: Session) -> None:
        """Inside ``session``'s open transaction, before it commits results: confirm the job is still
        this run's, holding the job row's write lock until that commit; else roll back, Superseded."""
        r = session.execute(update(Job).where(*self._mine()).values(heartbeat_at=utcnow()))
        if rowcount(r) != 1:
            session.rollback()
            raise self._lost()

    def finish(self, session: Session, result: dict) -> None:
        """Inside ``session``'s open transaction, with the results it commits: the job succeeded, with ``result``
        (as ``fence``, Superseded if it is no longer this run's). One commit writes both, so no kill between the
        results and the job's end can leave a finished job running, to run again over its own results."""
        r = session.execute(
            update(Job)
            .where(*self._mine())
            .values(status=JobStatus.succeeded, finished_at=utcnow(), progress=1.0, result=result, error=None)
        )
        if rowcount(r) != 1:
            session.rollback()
            raise self._lost()
        self.finished = result

    def __call__(self, frac: float, message: str = "", force: bool = False) -> None:
        now = time.monotonic()
        if (frac, message) != self._said:  # the same words again (a poll while work runs elsewhere) are not progress
            self._said, self.reported_at = (frac, message), now
        self._frac = frac
        with self._lock:
            if not force and now - self._last < 0.5:
                self.check_cancel()
                return
            self._last = now
            try:
                with Session(self.engine) as s:
                    r = s.execute(
                        update(Job)
                        .where(*self._mine())
                        .values(progress=float(min(max(frac, 0.0), 1.0)), message=message[:500], heartbeat_at=utcnow())
                    )
                    s.commit()
                    if rowcount(r) != 1:
                        raise self._lost()
                    self.cancelled = bool(s.exec(select(Job.cancel_requested).where(Job.id == self.job_id)).one())
            except DBAPIError as e:  # progress is a report: the job goes on, and the next report tries again
                log.warning("job %s: its progress could not be written (%s)", self.job_id, _first(e))
        self.check_cancel()

    def touch(self) -> None:
        """Alive, with nothing to write: a long stretch of work between reports (each user's pairs prepared again, a
        beat of a PPO rollout run elsewhere: compute.beat) keeps the stall watch off, without a report's write and
        its exceptions."""
        self.reported_at = time.monotonic()

    def check_cancel(self) -> None:
        if self.superseded:
            raise self._lost()
        if self.cancelled:
            raise Cancelled()
        if self.stopping is not None and self.stopping.is_set() and self._frac < HAND_BACK_BEFORE:
            raise HandBack(f"job {self.job_id}: its worker is stopping")

    def heartbeat(self) -> None:
        with Session(self.engine) as s:
            r = s.execute(update(Job).where(*self._mine()).values(heartbeat_at=utcnow()))
            s.commit()
            if rowcount(r) != 1:
                self.superseded = True
                return
            self.cancelled = self.cancelled or bool(
                s.exec(select(Job.cancel_requested).where(Job.id == self.job_id)).one()
            )


Executor = Callable[[Job, Reporter], dict]


def run_one(
    engine: Engine,
    job_id: int,
    executors: dict[str, Executor],
    heartbeat_s: float = HEARTBEAT_S,
    stopping: threading.Event | None = None,
    stall_s: float | None = None,
    on_stall: Callable[[int], None] | None = None,
) -> str:
    """Run a claimed job to its end state, heartbeating every ``heartbeat_s``; returns that status
    ("superseded": the job was taken from this run meanwhile, and its row was left to its new owner; "queued":
    ``stopping`` was set, and its next report handed the job back, this attempt not counted).

    ``stall_s``: a job of a STALL_WATCHED kind that reports no progress this long is given back (requeue_stalled),
    the heartbeat stops, and ``on_stall(job_id)`` is called from the heartbeat thread (a worker process exits
    there); the executor, should it ever report again, stops as a superseded one does and writes nothing."""
    with Session(engine) as s:
        job = s.get(Job, job_id)
        if job is None:
            raise LookupError(f"job {job_id} does not exist")
        s.expunge(job)
    rep = Reporter(engine, job_id, attempt=job.attempts, stopping=stopping, worker=job.worker_id)
    stop = threading.Event()

    limit = stall_s if job.kind in STALL_WATCHED else None

    def beat() -> None:
        while not stop.wait(heartbeat_s):
            # (read again right before acting: a report, or the run's end, in between keeps the job its own)
            if limit is not None and time.monotonic() - rep.reported_at > limit and not stop.is_set():
                rep.superseded = True  # its next report or fence raises Superseded, writing nothing
                try:
                    given: bool | None = requeue_stalled(engine, job_id, job.attempts, limit, job.worker_id)
                except Exception:  # the database away: the heartbeat stops anyway, and the stale sweep gives it back
                    log.exception("job %s: its stall could not be written", job_id)
                    given = None
                if given is False and stop.wait(heartbeat_s):
                    return  # no longer running under this attempt because the run just ended: nothing hangs
                said = (
                    "its stall was not written (the stale sweep gives it back)"
                    if given is None
                    else "queued again, or failed after its last attempt"
                    if given
                    else "no longer this run's"
                )
                log.error("job %s (%s) reported no progress for %g s: %s", job_id, job.kind, limit, said)
                if on_stall is not None:
                    on_stall(job_id)
                return
            try:
                rep.heartbeat()
            except Exception:  # a transient DB error must not kill the heartbeat
                log.exception("heartbeat failed")

    t = threading.Thread(target=beat, daemon=True)
    t.start()
    t0 = time.monotonic()
    status, result, error = "succeeded", None, None
    try:
        fn = executors.get(job.kind)
        if fn is None:
            raise ValueError(f"no executor for job kind {job.kind!r}")
        result = fn(job, rep)
    except Superseded as e:
        log.warning("%s: stopping without writing", e)
        status = "superseded"
    except Cancelled:
        status, error = "cancelled", "cancelled on request"
    except HandBack:
        status = "queued"
    except Exception as e:
        if db_unavailable(e):  # the database away mid-job: the job is not at fault, it runs again
            status, error = "requeued", f"{type(e).__name__}: {_first(e)}"
            log.warning("job %s (%s): the database did not answer (%s); queued again", job_id, job.kind, error)
        else:  # the job fails loudly, with the reason (a statement's own error too: "no such table" or a full disk
            # is not the database being away, and would fail the same way again); the worker goes on
            status, error = "failed", f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=5)}"
            log.error(
                "job %s (%s) failed after %.1f s: %s: %s", job_id, job.kind, time.monotonic() - t0, type(e).__name__, e
            )
    finally:
        stop.set()
        t.join(timeout=5)
    if status == "superseded":
        return status
    if status == "requeued":  # as a stale job is: queued again, failed once its attempts are used up
        status = "failed" if job.attempts >= MAX_ATTEMPTS else "queued"
        values: dict[str, Any] = (
            {
                "status": status,
                "finished_at": utcnow(),
                "error": f"the database did not answer {job.attempts} times (the last: {error})",
            }
            if status == "failed"
            else {"status": status, "worker_id": None, "message": f"re-queued: the database did not answer ({error})"}
        )
    elif status == "queued":  # handed back
        values = {
            "status": status,
            "worker_id": None,
            "attempts": col(Job.attempts) - 1,
            "message": "handed back: its worker was asked to stop (this attempt not counted)",
        }
    else:
        values = {"status": status, "finished_at": utcnow(), "error": error}
        if status == "succeeded":
            values.update(progress=1.0, result=result)
    if status != "succeeded" or rep.finished is None:  # else written with the results, in their commit
        for attempt in range(END_WRITE_TRIES):  # conditional on this run's ownership: safe to write again
            try:
                with Session(engine) as s:
                    matched, status = _write_end(s, rep, job_id, status, values)
                    s.commit()
                break
            except DBAPIError as e:
                if attempt == END_WRITE_TRIES - 1:  # the sweep re-queues it once its heartbeat is stale
                    log.error("job %s: its end (%s) could not be written: %s", job_id, status, _first(e))
                    return "unwritten"
                log.warning("job %s: writing its end failed (%s); trying again", job_id, _first(e))
                time.sleep(DB_RETRY_S[0] * 2**attempt)
        if matched != 1:
            log.warning("job %s was taken from this run (attempt %s); its end is not written", job_id, rep.attempt)
            return "superseded"
    if status != "failed":  # a failure was logged where it happened (even if this write fails)
        took = time.monotonic() - t0
        log.info("job %s (%s) %s in %.1f s%s", job_id, job.kind, status, took, _summary(job.kind, result))
    return status


def _write_end(s: Session, rep: Reporter, job_id: int, status: str, values: dict[str, Any]) -> tuple[int, str]:
    """A run's end, in ``s``, conditional on the job still being this run's: (rows matched, the status written). A
    job to be queued again whose cancel was asked meanwhile (not yet read by a heartbeat) ends cancelled, as the
    stale sweep ends it; a traversal job that ends without results says so in its traversal row too."""
    r = None
    if status == JobStatus.queued:
        r = s.execute(
            update(Job)
            .where(*rep._mine(), col(Job.cancel_requested))
            .values(status=JobStatus.cancelled, finished_at=utcnow(), error="cancelled on request")
        )
        status, r = (JobStatus.cancelled, r) if rowcount(r) == 1 else (status, None)
    if r is None:
        r = s.execute(update(Job).where(*rep._mine()).values(**values))
    if rowcount(r) == 1 and status in (JobStatus.failed, JobStatus.cancelled):
        end_traversal_row(s, job_id, JobStatus(status))
    return rowcount(r), status


def _summary(kind: str, result: dict | None) -> str:
    """What a finished job made, in a few words for the console."""
    if not result:
        return ""
    if kind == "pool_build":
        return f": behaviour pool ready, {result.get('segments')} segments"
    if kind == "train_reward_models":
        acc = [a for a in result.get("accuracy", []) if a == a]  # NaN: no held-out labels
        mean = f", mean held-out accuracy {sum(acc) / len(acc):.3f}" if acc else ""
        return f": {len(result.get('users', []))} reward model(s){mean}"
    if kind == "traversal":
        return (
            f": traversal {result.get('traversal_id')}, {result.get('stages')} stage(s), "
            f"{result.get('env_steps', 0):,} env steps, stopped: {result.get('stop_reason')}"
        )
    return ""


WORKER_NONCE_ENV = "CURRIPO_WORKER_NONCE"
"""a word naming one worker process, set by ``serve`` for each one it starts (so it can name one it reaps)."""
_NONCE = os.environ.get(WORKER_NONCE_ENV) or secrets.token_hex(4)


DB_RETRY_S = (0.5, 30.0)
"""a worker's wait after the database did not answer, doubling per failure up to the second."""
END_WRITE_TRIES = 6
"""tries of a job's end write (waits 0.5, 1, 2, 4, 8 s between): about 15 s of a database away."""


def _first(e: BaseException) -> str:
    return str(e).splitlines()[0] if str(e) else type(e).__name__


def _exit(job_id: int) -> None:
    """A worker process's end after its job ``job_id`` stalled (called from the heartbeat thread: the hung one never
    returns). One line straight to stderr, not through logging: the hung thread may hold a handler's lock."""
    try:
        os.write(
            2, f"worker {worker_id()}: exiting ({STALL_EXIT}) after job {job_id} stalled, to start afresh\n".encode()
        )
    finally:
        os._exit(STALL_EXIT)


def worker_id(pid: int | None = None, nonce: str | None = None) -> str:
    """How a worker process names itself in ``job.worker_id``: host, pid and a random word of the process's
    (``CURRIPO_WORKER_NONCE`` from ``serve``, else its own), so containers of one host name and their small pids,
    or a pid used again, never name two workers alike (a dead one's clean-up re-queued a live one's job).
    Default: this process; ``pid`` and ``nonce``: a process ``serve`` started."""
    me = pid is None
    return f"{socket.gethostname()[:80]}:{os.getpid() if me else pid}:{_NONCE if me else nonce}"


def work_loop(
    engine: Engine,
    executors: dict[str, Executor],
    stop: threading.Event | None = None,
    poll_s: float = 0.5,
    once: bool = False,
    heartbeat_s: float = HEARTBEAT_S,
    stale_s: float = STALE_S,
    lane: str = "any",
    stall_s: float | None = None,
    exit_on_stall: bool = False,
) -> None:
    """Claim and run jobs of ``lane`` (LANES) until ``stop`` is set (or none is queued, with ``once``); every
    ``stale_s / 4`` (at most 5 s) between jobs, re-queue the jobs of workers that stopped heartbeating. A job that
    stalls for ``stall_s`` (run_one) is given back; with ``exit_on_stall`` (a worker process) the process then exits
    with STALL_EXIT, since its hung thread would hold it forever, and its supervisor starts a fresh one."""
    if lane not in LANES:
        raise ValueError(f"lane must be one of {', '.join(LANES)}, not {lane!r}")
    wid = worker_id()
    stop = stop or threading.Event()
    last_sweep = 0.0
    sweep_s = min(5.0, stale_s / 4)
    wait = DB_RETRY_S[0]
    while not stop.is_set():
        try:
            if time.monotonic() - last_sweep > sweep_s:
                requeue_stale(engine, stale_s)
                last_sweep = time.monotonic()
            jid = claim(engine, wid, LANES[lane])
        except DBAPIError as e:  # the database away (a restart, the network): wait for it, the worker lives on
            said = "did not answer" if db_unavailable(e) else "refused the job queue's statements"  # (a defect)
            (log.warning if db_unavailable(e) else log.error)(
                "worker %s: the database %s (%s); trying again in %.1f s", wid, said, _first(e), wait
            )
            stop.wait(wait)
            wait = min(2 * wait, DB_RETRY_S[1])
            continue
        wait = DB_RETRY_S[0]
        if jid is None:
            if once:
                return
            stop.wait(poll_s)
            continue
        log.info("job %s started (worker %s, lane %s)", jid, wid, lane)
        try:
            run_one(
                engine,
                jid,
                executors,
                heartbeat_s,
                stopping=stop,
                stall_s=stall_s,
                on_stall=_exit if exit_on_stall else None,
            )
        except DBAPIError as e:  # its first read or its hand-back: the stale sweep gives the job back
            log.warning("worker %s: job %s: the database did not answer (%s)", wid, jid, _first(e))
            stop.wait(wait)
