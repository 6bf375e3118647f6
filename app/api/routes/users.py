"""Users, their queries and their preferences (answers to the queries)."""

from __future__ import annotations

import secrets
from typing import Literal

from fastapi import APIRouter, HTTPException, Query, Request, Response, status
from sqlalchemy import func
from sqlmodel import col, select

from curripo_core.queries import QueryStrategy
from curripo_core.tasks import get_task

from ...crud import draw_query, export_jsonl, label_count, store_answers, undo_last, user_public, users_public
from ...models import (
    DbId,
    DbOffset,
    PairQuery,
    Preference,
    PreferenceBody,
    PreferencePublic,
    PreferencesStored,
    QueryPublic,
    QueryPurpose,
    UndonePublic,
    User,
    UserCreate,
    UserCreated,
    UserPublic,
    pk,
)
from ..deps import (
    BODY,
    AdminDep,
    CallerDep,
    SessionDep,
    SessionRoute,
    hash_token,
    refusals,
    self_only,
    unprocessable,
    user_or_admin,
)

router = APIRouter(tags=["users"], route_class=SessionRoute)


@router.post("/users", status_code=201, response_model=UserCreated, responses=refusals(*BODY, 401, 403))
def create_user(body: UserCreate, request: Request, session: SessionDep, _: AdminDep) -> UserCreated:
    """A person, or with ``scripted`` a scripted user whose ground truth is known: the service then
    measures G of every checkpoint of its traversals (a person has no ground truth)."""
    scripted = None
    if body.scripted is not None:
        task = get_task(request.app.state.settings.task)
        f, sp = task.n_features, body.scripted
        if len(sp.target) != f or len(sp.eta) != f:
            raise unprocessable(
                f"scripted.target and scripted.eta need {f} value(s) each, one per feature "
                f"of {task.name} ({', '.join(task.features)}); "
                f"got {len(sp.target)} and {len(sp.eta)}",
                "body",
                "scripted",
            )
        scripted = sp.model_dump()
    token = secrets.token_urlsafe(24)
    user = User(name=body.name, token_hash=hash_token(token), scripted=scripted)
    session.add(user)
    session.commit()
    session.refresh(user)
    return UserCreated(id=pk(user), name=user.name, token=token)


@router.get("/users", response_model=list[UserPublic], responses=refusals(401, 403))
def list_users(
    session: SessionDep,
    _: AdminDep,
    response: Response,
    limit: int = Query(1000, ge=1, le=1000),
    offset: DbOffset = 0,
) -> list[UserPublic]:
    """The users (admin), by id, with label counts, reward models and policies: a page (limit, offset), read in
    5 queries whatever its size; ``X-Total-Count`` says how many users there are in all."""
    page = session.exec(select(User).order_by(col(User.id)).offset(offset).limit(limit)).all()
    response.headers["X-Total-Count"] = str(session.exec(select(func.count()).select_from(User)).one())
    return users_public(session, list(page), admin=True)


@router.get("/users/{user_id}", response_model=UserPublic, responses=refusals(401, 404))
def get_user(user_id: DbId, session: SessionDep, caller: CallerDep) -> UserPublic:
    return user_public(session, user_or_admin(caller, session, user_id), admin=caller.admin)


@router.get("/users/{user_id}/queries/next", response_model=QueryPublic, responses=refusals(401, 403, 404, 409, 503))
def next_query(
    user_id: DbId,
    request: Request,
    session: SessionDep,
    caller: CallerDep,
    strategy: QueryStrategy | None = Query(
        None, description="how the pair is chosen (default: the service's query_strategy setting)"
    ),
) -> QueryPublic:
    """A pair of pool segments this user has not been asked yet (``segments`` is [a, b]), chosen to teach
    the user's reward model (``purpose``: the fixed first set, the pairs its ensemble disagrees on most, or
    one of the held-out pairs the reported accuracy is measured on), or at random (``strategy=uniform``)."""
    self_only(caller, user_id)
    q = draw_query(request, session, user_id, strategy)
    return QueryPublic(query_id=pk(q), segments=[q.seg_a, q.seg_b], purpose=QueryPurpose(q.purpose))


@router.post(
    "/users/{user_id}/preferences",
    status_code=201,
    response_model=PreferencesStored,
    responses={
        200: {"model": PreferencesStored, "description": "Every answer was stored before, the same way (idempotent)"},
        **refusals(*BODY, 401, 403, 404, 409),
    },
)
def post_preferences(
    user_id: DbId, body: PreferenceBody, request: Request, response: Response, session: SessionDep, caller: CallerDep
) -> PreferencesStored:
    """One answer ``{query_id, choice}`` or a batch ``{items: [...]}``; all or nothing. A query answers
    once: the same answer again is idempotent (200), a different one 409. ``a`` is the pair's first segment."""
    self_only(caller, user_id)
    items = body.answers()
    limit = request.app.state.settings.max_batch
    if len(items) > limit:
        raise HTTPException(
            status.HTTP_413_CONTENT_TOO_LARGE, f"at most {limit} preferences per request, got {len(items)}"
        )
    new, already = store_answers(session, user_id, items)
    if not new:
        response.status_code = status.HTTP_200_OK
    return PreferencesStored(stored=new, already=already, label_count=label_count(session, user_id))


@router.delete("/users/{user_id}/preferences/last", response_model=UndonePublic, responses=refusals(401, 403, 404, 409))
def undo_preference(user_id: DbId, session: SessionDep, caller: CallerDep) -> UndonePublic:
    """Undo the user's latest answer (the user itself): it no longer trains, and its query is unanswered
    again (answer it anew with its ``query_id``; the label page shows it next). A model already trained with
    it keeps what it learned until the user's next training (``trained_on`` says whether it was). Nothing to
    undo: 409."""
    self_only(caller, user_id)
    q, pref, trained_on = undo_last(session, user_id)
    return UndonePublic(
        query_id=pk(q),
        segments=[q.seg_a, q.seg_b],
        choice=pref.choice,  # type: ignore[arg-type]  # stored by the Choice-checked API only
        created_at=pref.created_at,
        trained_on=trained_on,
        label_count=label_count(session, user_id),
    )


EXPORT_MEDIA = "application/x-ndjson"


@router.get(
    "/users/{user_id}/preferences",
    response_model=list[PreferencePublic],
    responses={
        200: {
            "content": {EXPORT_MEDIA: {"schema": {"type": "string"}}},
            "description": "with format=jsonl: every answer, one JSON object a line",
        },
        **refusals(401, 404),
    },
)
def list_preferences(
    user_id: DbId,
    session: SessionDep,
    caller: CallerDep,
    limit: int = Query(100, ge=1, le=1000),
    offset: DbOffset = 0,
    format: Literal["json", "jsonl"] = Query(
        "json", description="json: a page (limit, offset); jsonl: the export of every answer, a line each"
    ),
) -> list[PreferencePublic] | Response:
    """This user's answers, oldest first (that user or admin): query, its two segments [a, b], the choice.
    ``format=jsonl`` exports all of them (limit and offset do not apply), each line with the segments'
    pool key and their indices in that pool, so the labels can be read without this service."""
    user_or_admin(caller, session, user_id)
    if format == "jsonl":
        return Response(export_jsonl(session, user_id), media_type=EXPORT_MEDIA)
    rows = session.exec(
        select(Preference, PairQuery)
        .join(PairQuery, col(PairQuery.id) == Preference.query_id)
        .where(col(Preference.user_id) == user_id)
        .order_by(col(Preference.id))
        .offset(offset)
        .limit(limit)
    ).all()
    return [
        PreferencePublic.model_validate(
            {"query_id": p.query_id, "segments": [q.seg_a, q.seg_b], "choice": p.choice, "created_at": p.created_at}
        )
        for p, q in rows
    ]
