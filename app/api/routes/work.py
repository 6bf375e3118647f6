"""Background work: reward-model training, traversals, and the jobs that run them."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request
from pydantic import BaseModel, ConfigDict, Field
from sqlmodel import col, select

from curripo_core.traversal import TraversalConfig

from ...ground_truth import agreement
from ...jobs import as_utc, enqueue
from ...models import Checkpoint, Competence, Job, JobPublic, Preference, RewardModel, Traversal, User, pk, utcnow
from ..deps import AdminDep, SessionDep

router = APIRouter(tags=["work"])


class TrainBody(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    user_ids: list[int] | None = Field(default=None, max_length=10_000)


class TraversalParams(BaseModel):
    """Any field of the core TraversalConfig; unknown fields are rejected."""

    model_config = ConfigDict(extra="forbid", strict=True)
    c_lo: float | None = Field(default=None, ge=0, le=1)
    c_stop: float | None = Field(default=None, ge=0, le=1)
    beta: float | None = Field(default=None, ge=0)
    q: int | None = Field(default=None, ge=1)
    stage_steps: int | None = Field(default=None, ge=1)
    budget_steps: int | None = Field(default=None, ge=1)
    probe_episodes: int | None = Field(default=None, ge=1, le=100)
    probe_steps: int | None = Field(default=None, ge=1, le=10_000)


class TraversalBody(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    params: TraversalParams | None = None


def job_public(job: Job) -> JobPublic:
    return JobPublic(
        id=pk(job),
        kind=job.kind,
        status=job.status,
        progress=job.progress,
        message=job.message,
        error=job.error,
        created_at=as_utc(job.created_at),
        started_at=as_utc(job.started_at),
        finished_at=as_utc(job.finished_at),
        result=job.result,
    )


@router.post("/reward-models/train", status_code=202)
def train(body: TrainBody, request: Request, session: SessionDep, _: AdminDep) -> dict:
    """Fit the bank for these users (default: every user with labels) in the worker."""
    if request.app.state.pool.get() is None:
        raise HTTPException(503, "the behaviour pool is still being built; train once GET /health says pool.ready")
    labelled = set(session.exec(select(Preference.user_id).where(Preference.choice != "skip").distinct()).all())
    if body.user_ids is None:
        users = sorted(labelled)
    else:
        users = sorted(set(body.user_ids))
        known = set(session.exec(select(User.id).where(col(User.id).in_(users))).all())
        missing = [u for u in users if u not in known]
        if missing:
            raise HTTPException(404, f"unknown user id(s) {missing}")
        unlabelled = [u for u in users if u not in labelled]
        if unlabelled:
            raise HTTPException(422, f"user(s) {unlabelled} have no labels yet")
    if not users:
        raise HTTPException(422, "no user has labels yet; collect preferences first")
    job = enqueue(session, "train_reward_models", {"user_ids": users})
    return {"job_id": job.id, "user_ids": users}


@router.post("/traversals", status_code=202)
def start_traversal(body: TraversalBody, session: SessionDep, _: AdminDep) -> dict:
    """CurriPO over the bank of the latest finished training job."""
    params = {k: v for k, v in (body.params.model_dump() if body.params else {}).items() if v is not None}
    try:
        cfg = TraversalConfig(**params)
    except ValueError as e:
        raise HTTPException(422, str(e)) from e
    rm = session.exec(select(RewardModel).order_by(col(RewardModel.id).desc())).first()
    if rm is None:
        raise HTTPException(409, "no reward models yet: POST /reward-models/train and wait for its job")
    rows = session.exec(
        select(RewardModel).where(RewardModel.bank_path == rm.bank_path).order_by(col(RewardModel.bank_index))
    ).all()
    users = [r.user_id for r in rows]
    job = Job(kind="traversal", params={})
    session.add(job)
    session.flush()
    trav = Traversal(job_id=pk(job), params=asdict(cfg), user_ids=users, bank_path=rm.bank_path)
    session.add(trav)
    session.flush()
    job.params = {"traversal_id": trav.id}
    session.add(job)
    session.commit()
    return {"traversal_id": trav.id, "job_id": job.id}


@router.get("/traversals")
def list_traversals(session: SessionDep, _: AdminDep, limit: int = Query(20, ge=1, le=200)) -> list[dict[str, Any]]:
    """The newest traversals first (id, status, stages, steps, stop reason)."""
    out = []
    for trav in session.exec(select(Traversal).order_by(col(Traversal.id).desc()).limit(limit)).all():
        job = session.get(Job, trav.job_id)
        out.append(
            {
                "id": trav.id,
                "job_id": trav.job_id,
                "status": job.status if job else trav.status,
                "stage_count": trav.stage_count,
                "env_steps": trav.env_steps,
                "stop_reason": trav.stop_reason,
            }
        )
    return out


@router.get("/traversals/{traversal_id}")
def get_traversal(traversal_id: int, session: SessionDep, _: AdminDep) -> dict[str, Any]:
    trav = session.get(Traversal, traversal_id)
    if trav is None:
        raise HTTPException(404, f"traversal {traversal_id} not found")
    job = session.get(Job, trav.job_id)
    cks = session.exec(
        select(Checkpoint).where(Checkpoint.traversal_id == traversal_id).order_by(col(Checkpoint.wake_index))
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
    return {
        "id": trav.id,
        "status": job.status if job else trav.status,
        "job_id": trav.job_id,
        "params": trav.params,
        "user_ids": trav.user_ids,
        "stage_count": trav.stage_count,
        "env_steps": trav.env_steps,
        "stop_reason": trav.stop_reason,
        "coverage": cov,
        "competence": comp,
        "agreement": traversal_agreement(session, trav.user_ids, [pk(c) for c in cks], comp),
        "wake": [
            {"checkpoint_id": c.id, "parent_id": c.parent_id, "user_id": c.user_id, "stage": c.stage} for c in cks
        ],
    }


def traversal_agreement(
    session, user_ids: list[int], checkpoint_ids: list[int], comp: dict[str, dict[str, dict]]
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


@router.get("/jobs", response_model=list[JobPublic])
def list_jobs(session: SessionDep, _: AdminDep, limit: int = Query(50, ge=1, le=500)) -> list[JobPublic]:
    """The newest jobs first."""
    return [job_public(j) for j in session.exec(select(Job).order_by(col(Job.id).desc()).limit(limit)).all()]


@router.get("/jobs/{job_id}", response_model=JobPublic)
def get_job(job_id: int, session: SessionDep, _: AdminDep) -> JobPublic:
    job = session.get(Job, job_id)
    if job is None:
        raise HTTPException(404, f"job {job_id} not found")
    return job_public(job)


@router.post("/jobs/{job_id}/cancel", response_model=JobPublic)
def cancel_job(job_id: int, session: SessionDep, _: AdminDep) -> JobPublic:
    job = session.get(Job, job_id)
    if job is None:
        raise HTTPException(404, f"job {job_id} not found")
    if job.status in ("succeeded", "failed", "cancelled"):
        raise HTTPException(409, f"job {job_id} already {job.status}")
    job.cancel_requested = True
    if job.status == "queued":  # never started: cancelled at once; a running one stops at its next check
        job.status, job.finished_at, job.error = "cancelled", utcnow(), "cancelled before it started"
    session.add(job)
    session.commit()
    return job_public(job)
