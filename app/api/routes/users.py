"""Users, their queries and preferences, and the link a person labels through."""

from __future__ import annotations

import secrets

import numpy as np
from fastapi import APIRouter, HTTPException, Request, Response, status
from fastapi import Query as QueryParam
from sqlalchemy import func
from sqlalchemy.exc import IntegrityError
from sqlmodel import col, select

from curripo_core.tasks import get_task

from ...models import (
    Assignment,
    PolicyRef,
    Preference,
    PreferenceBody,
    PreferenceItem,
    Query,
    QueryPublic,
    RewardModel,
    RewardModelPublic,
    ScriptedProfile,
    User,
    UserCreate,
    UserCreated,
    UserPublic,
)
from ..deps import AdminDep, CallerDep, SessionDep, hash_token, self_only, user_or_admin

router = APIRouter(tags=["users"])


@router.post("/users", status_code=201, response_model=UserCreated)
def create_user(body: UserCreate, request: Request, session: SessionDep, _: AdminDep) -> UserCreated:
    """A person, or with ``scripted`` a scripted user whose ground truth is known: the service then
    measures G of every checkpoint of its traversals (a person has no ground truth)."""
    scripted = None
    if body.scripted is not None:
        task = get_task(request.app.state.settings.task)
        f, sp = task.n_features, body.scripted
        if len(sp.target) != f or len(sp.eta) != f:
            raise HTTPException(
                422,
                f"scripted.target and scripted.eta need {f} value(s) each, one per feature "
                f"of {task.name} ({', '.join(task.features)}); "
                f"got {len(sp.target)} and {len(sp.eta)}",
            )
        scripted = sp.model_dump()
    token = secrets.token_urlsafe(24)
    user = User(name=body.name, token_hash=hash_token(token), scripted=scripted)
    session.add(user)
    session.commit()
    session.refresh(user)
    assert user.id is not None  # the primary key, set by the commit
    return UserCreated(id=user.id, name=user.name, token=token)


def label_count(session, user_id: int) -> int:
    return session.exec(
        select(func.count()).select_from(Preference).where(Preference.user_id == user_id, Preference.choice != "skip")
    ).one()


@router.get("/users", response_model=list[UserPublic])
def list_users(session: SessionDep, _: AdminDep) -> list[UserPublic]:
    """Every user (admin), with label counts, reward models and policies."""
    return [user_public(session, u, admin=True) for u in session.exec(select(User).order_by(col(User.id))).all()]


@router.get("/users/{user_id}", response_model=UserPublic)
def get_user(user_id: int, session: SessionDep, caller: CallerDep) -> UserPublic:
    return user_public(session, user_or_admin(caller, session, user_id), admin=caller.admin)


def user_public(session, user: User, admin: bool = False) -> UserPublic:
    """The user's public shape; the scripted profile (its ground truth) only for the admin."""
    user_id = user.id
    assert user_id is not None  # a row read from the table has its primary key
    rm = session.exec(
        select(RewardModel).where(RewardModel.user_id == user_id).order_by(col(RewardModel.version).desc())
    ).first()
    asg = session.get(Assignment, user_id)
    return UserPublic(
        id=user_id,
        name=user.name,
        label_count=label_count(session, user_id),
        reward_model=None
        if rm is None
        else RewardModelPublic(version=rm.version, accuracy=rm.accuracy, label_count=rm.label_count),
        policy=None
        if asg is None
        else PolicyRef(checkpoint_id=asg.checkpoint_id, competence=asg.competence, traversal_id=asg.traversal_id),
        scripted=user.scripted is not None,
        profile=ScriptedProfile(**user.scripted) if admin and user.scripted is not None else None,
    )


def draw_query(request: Request, session, user_id: int) -> Query:
    """A new uniform random pair of pool segments this user has not been asked yet (503 while the
    pool is being built)."""
    pool_state = request.app.state.pool
    pool = pool_state.get()
    if pool is None:
        info = request.app.state.pool_info(session)
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            f"the behaviour pool is still being built ({100 * info.progress:.0f}%: {info.message}); "
            "try again when GET /health says pool.ready",
            headers={"Retry-After": "30"},
        )
    ids = pool_state.segment_ids(session)
    rng = np.random.default_rng()
    for _ in range(20):
        a, b = rng.choice(len(ids), size=2, replace=False)
        q = Query(user_id=user_id, seg_a=ids[int(a)], seg_b=ids[int(b)])
        session.add(q)
        try:
            session.commit()
        except IntegrityError:  # asked before: draw again
            session.rollback()
            continue
        session.refresh(q)
        return q
    raise HTTPException(status.HTTP_409_CONFLICT, "could not find a pair this user has not been asked")


@router.get("/users/{user_id}/queries/next", response_model=QueryPublic)
def next_query(user_id: int, request: Request, session: SessionDep, caller: CallerDep) -> QueryPublic:
    """A uniform random pair of pool segments this user has not been asked yet."""
    self_only(caller, user_id)
    q = draw_query(request, session, user_id)
    assert q.id is not None  # the primary key, set by the commit
    return QueryPublic(query_id=q.id, segments=[q.seg_a, q.seg_b])


@router.post("/users/{user_id}/preferences", status_code=201)
def post_preferences(
    user_id: int, body: PreferenceBody, request: Request, response: Response, session: SessionDep, caller: CallerDep
) -> dict:
    """One answer ``{query_id, choice}`` or a batch ``{items: [...]}``; all or nothing. A query answers
    once: the same answer again is idempotent (200), a different one 409."""
    self_only(caller, user_id)
    if body.items is not None:
        if body.query_id is not None or body.choice is not None:
            raise HTTPException(422, "send either {query_id, choice} or {items: [...]}, not both")
        items = body.items
    else:
        if body.query_id is None or body.choice is None:
            raise HTTPException(422, "a preference needs query_id and choice (a | b | equal | skip), or items")
        items = [PreferenceItem(query_id=body.query_id, choice=body.choice)]
    limit = request.app.state.settings.max_batch
    if not items:
        raise HTTPException(422, "items is empty")
    if len(items) > limit:
        raise HTTPException(413, f"at most {limit} preferences per request, got {len(items)}")
    new, already = store_answers(session, user_id, items)
    if not new:
        response.status_code = 200
    return {"stored": new, "already": already, "label_count": label_count(session, user_id)}


@router.get("/users/{user_id}/preferences")
def list_preferences(
    user_id: int,
    session: SessionDep,
    caller: CallerDep,
    limit: int = QueryParam(100, ge=1, le=1000),
    offset: int = QueryParam(0, ge=0),
) -> list[dict]:
    """This user's answers, oldest first (that user or admin): query, its two segments, the choice."""
    user_or_admin(caller, session, user_id)
    rows = session.exec(
        select(Preference, Query)
        .join(Query, col(Query.id) == Preference.query_id)
        .where(Preference.user_id == user_id)
        .order_by(col(Preference.id))
        .offset(offset)
        .limit(limit)
    ).all()
    return [
        {
            "query_id": p.query_id,
            "segments": [q.seg_a, q.seg_b],
            "choice": p.choice,
            "created_at": p.created_at.isoformat(),
        }
        for p, q in rows
    ]


def store_answers(session, user_id: int, items: list[PreferenceItem]) -> tuple[int, int]:
    """Store answers to this user's queries, all or nothing: (stored, already answered the same way).
    Unknown or another user's query: 404; a different answer to an answered query: 409."""
    ids = [it.query_id for it in items]
    if len(set(ids)) != len(ids):
        raise HTTPException(422, "a query_id appears twice in one batch")
    queries = {q.id: q for q in session.exec(select(Query).where(col(Query.id).in_(ids))).all()}
    existing = {p.query_id: p for p in session.exec(select(Preference).where(col(Preference.query_id).in_(ids))).all()}
    new = []
    for it in items:
        q = queries.get(it.query_id)
        if q is None or q.user_id != user_id:
            raise HTTPException(404, f"query {it.query_id} not found")
        old = existing.get(it.query_id)
        if old is not None:
            if old.choice != it.choice:
                raise HTTPException(409, f"query {it.query_id} was already answered {old.choice!r}")
            continue
        new.append(Preference(query_id=it.query_id, user_id=user_id, choice=it.choice))
    session.add_all(new)
    try:
        session.commit()
    except IntegrityError as e:  # a concurrent answer to the same query
        session.rollback()
        raise HTTPException(409, "a query in this request was answered concurrently; fetch and retry") from e
    return len(new), len(items) - len(new)
