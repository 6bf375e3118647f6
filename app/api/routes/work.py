"""Background work: reward-model training, traversals, and the jobs that run them."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request, status
from pydantic import ValidationError
from sqlalchemy import update
from sqlmodel import Session, col, select

from curripo_core.pool import resolve_profile
from curripo_core.traversal import TraversalConfig

from ...crud import latest_reward_models, ready_pool
from ...ground_truth import agreement
from ...jobs import end_traversal_row, enqueue, rowcount
from ...models import (
    JOB_FINAL,
    Checkpoint,
    Competence,
    DbId,
    Job,
    JobKind,
    JobPublic,
    JobStatus,
    Preference,
    TrainBody,
    TrainStarted,
    TraversalBody,
    TraversalParams,
    TraversalPublic,
    TraversalRun,
    TraversalStarted,
    TraversalSummary,
    User,
    pk,
    utcnow,
)
from ...segment_source import stored_probes
from ..deps import BODY, AdminDep, SessionDep, SessionRoute, not_found, refusals, unprocessable

router = APIRouter(tags=["work"], route_class=SessionRoute)


def refuse_unknown_users(session: Session, users: list[int]) -> None:
    """404 naming the ids of ``users`` (sorted, distinct) that no user has."""
    known = set(session.exec(select(User.id).where(col(User.id).in_(users))).all())
    missing = [u for u in users if u not in known]
    if missing:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"unknown user id(s) {missing}")


def job_public(job: Job) -> JobPublic:
    return JobPublic(
        id=pk(job),
        kind=job.kind,
        status=JobStatus(job.status),
        progress=job.progress,
        message=job.message,
        error=job.error,
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        result=job.result,
    )


@router.post(
    "/reward-models/train", status_code=202, response_model=TrainStarted, responses=refusals(*BODY, 401, 403, 404, 503)
)
def train(body: TrainBody, request: Request, session: SessionDep, _: AdminDep) -> TrainStarted:
    """Fit the bank for these users (default: every user with labels) in the worker."""
    ready_pool(request, session, "train")
    labelled = set(session.exec(select(Preference.user_id).where(col(Preference.choice) != "skip").distinct()).all())
    if body.user_ids is None:
        users = sorted(labelled)
    else:
        users = sorted(set(body.user_ids))
        refuse_unknown_users(session, users)
        unlabelled = [u for u in users if u not in labelled]
        if unlabelled:
            raise unprocessable(f"user(s) {unlabelled} have no labels yet", "body", "user_ids")
    if not users:
        raise unprocessable("no user has labels yet; collect preferences first", "body")
    job = enqueue(session, JobKind.train_reward_models, {"user_ids": users})
    return TrainStarted(job_id=pk(job), user_ids=users)


@router.post(
    "/traversals",
    status_code=202,
    response_model=TraversalStarted,
    responses=refusals(*BODY, 401, 403, 404, 409, 503),  # 503: a continuation reads the pool, not loaded yet
)
def start_traversal(body: TraversalBody, request: Request, session: SessionDep, _: AdminDep) -> TraversalStarted:
    """CurriPO with these TraversalConfig fields over every user with a trained reward model (or the
    ``user_ids`` given), each by its latest model, whichever training job fitted it; says whom it covers.
    With ``continue``: grows that finished traversal's wake instead of starting from pi_0."""
    parent = None if body.continue_from is None else continuable(request, session, body.continue_from)
    cfg = traversal_config(body, parent)
    seg = segment_length(request)
    if cfg.probe_steps < seg:  # its first probe (of pi_0) would fail in the worker, the job and rows written
        raise unprocessable(
            f"probe_steps {cfg.probe_steps} is shorter than one of the pool's segments ({seg} steps): a probe "
            "would have no segment to read competence from",
            "body",
            "params",
            "probe_steps",
        )
    latest = latest_reward_models(session, None if body.user_ids is None else sorted(set(body.user_ids)))
    if body.user_ids is not None:
        refuse_unknown_users(session, sorted(set(body.user_ids)))
        untrained = sorted(set(body.user_ids) - set(latest))
        if untrained:
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"user(s) {untrained} have no trained reward model yet: POST /reward-models/train first",
            )
    if not latest:
        raise HTTPException(
            status.HTTP_409_CONFLICT, "no reward models yet: POST /reward-models/train and wait for its job"
        )
    users = sorted(latest)
    job = Job(kind=JobKind.traversal, params={})
    session.add(job)
    session.flush()
    members = [[latest[u].bank_path, latest[u].bank_index, latest[u].members] for u in users]
    trav = TraversalRun(
        job_id=pk(job),
        params=asdict(cfg),
        user_ids=users,
        bank_members=members,
        continued_from=None if parent is None else pk(parent),
    )
    session.add(trav)
    session.flush()
    job.params = {"traversal_id": pk(trav)}
    session.add(job)
    session.commit()
    return TraversalStarted(traversal_id=pk(trav), job_id=pk(job), user_ids=users)


def segment_length(request: Request) -> int:
    """The steps of one of the pool's segments: the loaded pool's, else its profile's (the same number)."""
    pool = request.app.state.pool.get()
    return (
        int(pool.segments.length)
        if pool is not None
        else resolve_profile(request.app.state.settings.pool_profile)[1].segment_len
    )


def continuable(request: Request, session: Session, tid: int) -> TraversalRun:
    """The traversal a continuation grows from: it exists (404), it finished (409), its checkpoints take this
    service's observations (409: another task's), and every checkpoint of its wake has its probe segments
    stored (409: a traversal run before the service stored them has none)."""
    parent = session.get(TraversalRun, tid)
    if parent is None:
        raise not_found("traversal", tid)
    job = session.get(Job, parent.job_id)
    status_ = JobStatus(job.status if job else parent.status)
    if status_ != JobStatus.succeeded:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"traversal {tid} is {status_.value}: only a finished (succeeded) one can be continued",
        )
    pool = ready_pool(request, session, "continue")
    dims = set(session.exec(select(Checkpoint.obs_dim).where(col(Checkpoint.traversal_id) == tid)).all())
    obs_dim = int(pool.segments.obs.shape[-1])
    if dims - {obs_dim}:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"traversal {tid} is of another task: its checkpoints take {sorted(dims)} observations, this service's "
            f"{pool.task.name} pool {obs_dim}",
        )
    wake = session.exec(select(Checkpoint.wake_index).where(col(Checkpoint.traversal_id) == tid)).all()
    missing = sorted(set(wake) - stored_probes(request.app.state.engine, request.app.state.settings, tid, session))
    if missing:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"traversal {tid} has no stored probe segments of checkpoints {missing[:10]} (it ran before the service "
            "stored them, or its files are gone), so its wake cannot be read again: start a new traversal",
        )
    return parent


def traversal_config(body: TraversalBody, parent: TraversalRun | None) -> TraversalConfig:
    """The settings: the service's defaults, or a continued traversal's own, each field given replacing them."""
    if parent is None:
        return (body.params or TraversalParams()).config()  # no params: the service's defaults, field by field
    given = {} if body.params is None else body.params.model_dump(exclude_unset=True)
    base = {k: v for k, v in parent.params.items() if k in TraversalParams.model_fields}
    try:
        return TraversalParams.model_validate({**base, **given}).config()
    except ValidationError as e:
        raise unprocessable(
            f"traversal {pk(parent)}'s settings with these changes break the traversal's rules: "
            + "; ".join(f"{'.'.join(map(str, err['loc'])) or 'params'}: {err['msg']}" for err in e.errors()),
            "body",
            "params",
        ) from e


def traversal_summary(session: Session, trav: TraversalRun) -> TraversalSummary:
    job = session.get(Job, trav.job_id)
    return TraversalSummary(
        id=pk(trav),
        job_id=trav.job_id,
        status=JobStatus(job.status if job else trav.status),
        stage_count=trav.stage_count,
        env_steps=trav.env_steps,
        stop_reason=trav.stop_reason,
        stop_detail=trav.stop_detail,
        user_ids=trav.user_ids,
        created_at=trav.created_at,
        continued_from=trav.continued_from,
        inherited=trav.inherited,
    )


@router.get("/traversals", response_model=list[TraversalSummary], responses=refusals(401, 403))
def list_traversals(session: SessionDep, _: AdminDep, limit: int = Query(20, ge=1, le=200)) -> list[TraversalSummary]:
    """The newest traversals first (id, status, stages, steps, stop reason)."""
    rows = session.exec(select(TraversalRun).order_by(col(TraversalRun.id).desc()).limit(limit)).all()
    return [traversal_summary(session, trav) for trav in rows]


@router.get("/traversals/{traversal_id}", response_model=TraversalPublic, responses=refusals(401, 403, 404))
def get_traversal(traversal_id: DbId, session: SessionDep, _: AdminDep) -> TraversalPublic:
    """The run: its wake (a tree of checkpoints), C (and G for scripted users) of every checkpoint for
    every user, coverage, agreement with the ground truth, and why it stopped."""
    trav = session.get(TraversalRun, traversal_id)
    if trav is None:
        raise not_found("traversal", traversal_id)
    cks = session.exec(
        select(Checkpoint).where(col(Checkpoint.traversal_id) == traversal_id).order_by(col(Checkpoint.wake_index))
    ).all()
    cov: dict[str, float] = {}
    comp: dict[str, dict[str, dict]] = {}  # checkpoint id -> user id -> {c: C(w, u) (the probe's), g: G(w, u) | None}
    if cks:
        rows = session.exec(
            select(Competence.checkpoint_id, Competence.user_id, Competence.value, Competence.g).where(
                col(Competence.checkpoint_id).in_([c.id for c in cks])
            )
        ).all()
        for ck_id, u, v, g in rows:
            comp.setdefault(str(ck_id), {})[str(u)] = {"c": float(v), "g": None if g is None else float(g)}
            cov[str(u)] = max(cov.get(str(u), 0.0), float(v))
    return TraversalPublic.model_validate(
        {
            **traversal_summary(session, trav).model_dump(),
            "params": trav.params,
            "user_ids": trav.user_ids,
            "coverage": cov,
            "competence": comp,
            "agreement": traversal_agreement(session, trav.user_ids, [pk(c) for c in cks], comp),
            "wake": [
                {
                    "checkpoint_id": pk(c),
                    "parent_id": c.parent_id,
                    "user_id": c.user_id,
                    "stage": c.stage,
                    "inherited": c.wake_index < trav.inherited,
                }
                for c in cks
            ],
        }
    )


def traversal_agreement(
    session: Session, user_ids: list[int], checkpoint_ids: list[int], comp: dict[str, dict[str, dict]]
) -> dict[str, Any] | None:
    """Policy-level agreement over the traversal's scripted users (curripo_core.metrics.policy_agreement):
    rows are the checkpoints where every one of them has G, in wake order. None when none is scripted."""
    scripted = {
        u
        for u, p in session.exec(select(User.id, User.scripted).where(col(User.id).in_(user_ids))).all()
        if p is not None
    }
    users = [u for u in user_ids if u in scripted]
    if not users:
        return None
    rows = [
        ck for ck in checkpoint_ids if all(comp.get(str(ck), {}).get(str(u), {}).get("g") is not None for u in users)
    ]
    C = np.array([[comp[str(ck)][str(u)]["c"] for u in users] for ck in rows]).reshape(len(rows), len(users))
    G = np.array([[comp[str(ck)][str(u)]["g"] for u in users] for ck in rows]).reshape(len(rows), len(users))
    return agreement(users, rows, C, G)


@router.get("/jobs", response_model=list[JobPublic], responses=refusals(401, 403))
def list_jobs(session: SessionDep, _: AdminDep, limit: int = Query(50, ge=1, le=500)) -> list[JobPublic]:
    """The newest jobs first."""
    return [job_public(j) for j in session.exec(select(Job).order_by(col(Job.id).desc()).limit(limit)).all()]


@router.get("/jobs/{job_id}", response_model=JobPublic, responses=refusals(401, 403, 404))
def get_job(job_id: DbId, session: SessionDep, _: AdminDep) -> JobPublic:
    job = session.get(Job, job_id)
    if job is None:
        raise not_found("job", job_id)
    return job_public(job)


@router.post("/jobs/{job_id}/cancel", response_model=JobPublic, responses=refusals(401, 403, 404, 409))
def cancel_job(job_id: DbId, session: SessionDep, _: AdminDep) -> JobPublic:
    """Cancel a job: a queued one at once, a running one at its next check (its status says when)."""
    job = session.get(Job, job_id)
    if job is None:
        raise not_found("job", job_id)
    if job.status in JOB_FINAL:
        raise HTTPException(status.HTTP_409_CONFLICT, f"job {job_id} already {job.status}")
    if job.kind == JobKind.pool_build:  # nothing queues it again while the service runs: no pairs, no training
        raise HTTPException(
            status.HTTP_409_CONFLICT, f"job {job_id} builds the behaviour pool, which the service cannot work without"
        )
    # each write conditional on the status it was read with: a worker's claim between the read and the commit
    # is not overwritten (a queued one cancelled at once; a running one stops at its next check)
    r = session.execute(
        update(Job)
        .where(col(Job.id) == job_id, col(Job.status) == JobStatus.queued)
        .values(
            status=JobStatus.cancelled, cancel_requested=True, finished_at=utcnow(), error="cancelled before it started"
        )
        .execution_options(synchronize_session=False)
    )
    if rowcount(r) == 1:
        end_traversal_row(session, job_id, JobStatus.cancelled)
    else:
        session.execute(
            update(Job)
            .where(col(Job.id) == job_id, col(Job.status).not_in(JOB_FINAL))
            .values(cancel_requested=True)
            .execution_options(synchronize_session=False)
        )
    session.commit()
    session.refresh(job)
    return job_public(job)
