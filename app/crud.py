"""Data logic more than one route module needs (the API's routes and the labelling page's): users'
public shape, drawing a query, storing answers, a user's served checkpoint."""

from __future__ import annotations

import numpy as np
from fastapi import HTTPException, Request, status
from sqlalchemy import delete, func
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import aliased
from sqlmodel import Session, col, select

from curripo_core.pool import Pool
from curripo_core.queries import HELDOUT_EVERY, HELDOUT_SIZE, held_out_pairs

from .jobs import rowcount
from .models import (
    AssignedBy,
    Assignment,
    Checkpoint,
    PairQuery,
    PolicyRef,
    Preference,
    PreferenceItem,
    QueryPurpose,
    RewardModel,
    RewardModelPublic,
    ScriptedProfile,
    Segment,
    User,
    UserPublic,
    as_utc,
    pk,
    utcnow,
)

STORE_ATTEMPTS = 5
"""How often an answer is re-read and stored again when a concurrent request stored one of its queries first."""


def label_count(session: Session, user_id: int) -> int:
    """The user's answers that train (every answer but skip)."""
    return session.exec(
        select(func.count())
        .select_from(Preference)
        .where(col(Preference.user_id) == user_id, col(Preference.choice) != "skip")
    ).one()


def latest_reward_models(session: Session, user_ids: list[int] | None = None) -> dict[int, RewardModel]:
    """Each user's latest reward model (highest version), of the users given or of every user that has
    one: the one source of "this user's model" for a traversal, whichever training job fitted it."""
    newest = select(RewardModel.user_id, func.max(RewardModel.version).label("v")).group_by(col(RewardModel.user_id))
    if user_ids is not None:
        newest = newest.where(col(RewardModel.user_id).in_(user_ids))
    sub = newest.subquery()
    rows = session.exec(
        select(RewardModel).join(
            sub, (col(RewardModel.user_id) == sub.c.user_id) & (col(RewardModel.version) == sub.c.v)
        )
    ).all()
    return {r.user_id: r for r in rows}


def user_public(session: Session, user: User, admin: bool = False) -> UserPublic:
    """The user's public shape; the scripted profile (its ground truth) only for the admin."""
    return users_public(session, [user], admin)[0]


def users_public(session: Session, users: list[User], admin: bool = False) -> list[UserPublic]:
    """Their public shapes (user_public's), in three queries whatever their number: their label counts, latest
    reward models and assignments, each read for all of them at once."""
    ids = [pk(u) for u in users]
    counts: dict[int, int] = dict(
        session.exec(
            select(Preference.user_id, func.count())
            .where(col(Preference.user_id).in_(ids), col(Preference.choice) != "skip")
            .group_by(col(Preference.user_id))
        ).all()
    )
    models = latest_reward_models(session, ids)
    assigned = {a.user_id: a for a in session.exec(select(Assignment).where(col(Assignment.user_id).in_(ids))).all()}
    out = []
    for user, user_id in zip(users, ids):
        rm, asg = models.get(user_id), assigned.get(user_id)
        out.append(
            UserPublic(
                id=user_id,
                name=user.name,
                label_count=counts.get(user_id, 0),
                reward_model=None
                if rm is None
                else RewardModelPublic(
                    version=rm.version, accuracy=rm.accuracy, heldout_pairs=rm.heldout_pairs, label_count=rm.label_count
                ),
                policy=None
                if asg is None
                else PolicyRef(
                    checkpoint_id=asg.checkpoint_id,
                    competence=asg.competence,
                    traversal_id=asg.traversal_id,
                    how=AssignedBy(asg.how),
                ),
                scripted=user.scripted is not None,
                profile=ScriptedProfile(**user.scripted) if admin and user.scripted is not None else None,
            )
        )
    return out


def ready_pool(request: Request, session: Session, then: str) -> Pool:
    """The service's behaviour pool, or 503: while its build runs, how far it has got, with Retry-After (``then``:
    what to do once GET /health says pool.ready); once its build has failed, why, and that a restart builds it."""
    pool = request.app.state.pool.get()
    if pool is not None:
        return pool
    info = request.app.state.pool_info(session)
    if info.failed:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            f"the behaviour pool was not built ({info.message}); restarting the service queues its build again",
        )
    raise HTTPException(
        status.HTTP_503_SERVICE_UNAVAILABLE,
        f"the behaviour pool is still being built ({100 * info.progress:.0f}%: {info.message}); "
        f"{then} once GET /health says pool.ready",
        headers={"Retry-After": "30"},
    )


def draw_query(request: Request, session: Session, user_id: int, strategy: str | None = None) -> PairQuery:
    """The user's next pair of pool segments, one it has not been asked yet (either way round), by
    ``strategy`` (default: the service's ``query_strategy``; docs/decisions.md, "queries that teach"):
    every HELDOUT_EVERY-th query the next pair of the user's fixed held-out set (uniform pairs seeded by the
    user's id: never trained on, the accuracy reported); otherwise, "active": the pool's fixed first set while
    the user has no reward model, then its latest model's prepared list (the pairs its ensemble disagrees on
    most); "uniform", or once those run out: a uniform random pair. 503 while the pool is being built."""
    pool_state = request.app.state.pool
    ready_pool(request, session, "try again")
    ids = pool_state.segment_ids(session)
    strategy = strategy or request.app.state.settings.query_strategy
    mine = select(PairQuery.seg_a, PairQuery.seg_b).where(PairQuery.user_id == user_id)
    asked = {frozenset(ab) for ab in session.exec(mine)}

    def lists():  # (purpose, pairs of segment ids), in the order they are tried
        if (len(asked) + 1) % HELDOUT_EVERY == 0:
            yield QueryPurpose.heldout, ((ids[a], ids[b]) for a, b in held_out_pairs(len(ids), HELDOUT_SIZE, user_id))
        if strategy == "active":
            newest = session.exec(
                select(RewardModel)
                .where(RewardModel.user_id == user_id)
                .order_by(col(RewardModel.version).desc())
                .limit(1)
            ).first()
            if newest is None:
                yield QueryPurpose.first, ((ids[a], ids[b]) for a, b in pool_state.first_set())
            elif newest.query_plan:
                yield QueryPurpose.active, ((int(a), int(b)) for a, b in newest.query_plan)

    for purpose, pairs in lists():
        for a, b in pairs:
            if frozenset((a, b)) in asked:
                continue
            q = _insert_query(session, PairQuery(user_id=user_id, seg_a=a, seg_b=b, purpose=purpose))
            if q is not None:
                return q
            asked.add(frozenset((a, b)))  # a concurrent request asked it first
    rng = np.random.default_rng()
    for _ in range(20):
        a, b = rng.choice(len(ids), size=2, replace=False)
        if frozenset((ids[int(a)], ids[int(b)])) in asked:
            continue
        q = _insert_query(session, PairQuery(user_id=user_id, seg_a=ids[int(a)], seg_b=ids[int(b)]))
        if q is not None:
            return q
    raise HTTPException(status.HTTP_409_CONFLICT, "could not find a pair this user has not been asked")


def _insert_query(session: Session, q: PairQuery) -> PairQuery | None:
    """``q`` stored and read back, or None when the user was asked that pair already (a unique violation)."""
    session.add(q)
    try:
        session.commit()
    except IntegrityError:
        session.rollback()
        return None
    session.refresh(q)
    return q


def store_answers(session: Session, user_id: int, items: list[PreferenceItem]) -> tuple[int, int]:
    """Store answers (each query once) to this user's queries, all or nothing: (stored, already answered
    the same way). Unknown or another user's query: 404; a different answer to an answered query: 409.
    A concurrent request that stores one of these queries first (the unique query_id refuses the second
    insert) is read back: the same answer counts as already stored (idempotent), a different one is 409."""
    ids = [it.query_id for it in items]
    owners = dict(session.exec(select(PairQuery.id, PairQuery.user_id).where(col(PairQuery.id).in_(ids))).all())
    for it in items:
        if owners.get(it.query_id) != user_id:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"query {it.query_id} not found")
    for _ in range(STORE_ATTEMPTS):
        existing = dict(
            session.exec(select(Preference.query_id, Preference.choice).where(col(Preference.query_id).in_(ids))).all()
        )
        new = []
        for it in items:
            old = existing.get(it.query_id)
            if old is None:
                new.append(Preference(query_id=it.query_id, user_id=user_id, choice=it.choice))
            elif old != it.choice:
                raise HTTPException(status.HTTP_409_CONFLICT, f"query {it.query_id} was already answered {old!r}")
        if not new:
            return 0, len(items)
        session.add_all(new)
        try:
            session.commit()
        except IntegrityError:  # a concurrent answer to one of these queries came first: read them again
            session.rollback()
            continue
        return len(new), len(items) - len(new)
    raise HTTPException(
        status.HTTP_409_CONFLICT, "the queries of this request keep being answered concurrently; fetch and retry"
    )


def undo_last(session: Session, user_id: int) -> tuple[PairQuery, Preference, bool]:
    """Remove the user's latest answer (its query stays, unanswered: the label page, oldest unanswered first,
    shows it next, and an API client may answer it anew):
    (its query, the removed answer, whether the user's newest reward model was trained with it). A model
    keeps what it learned from an undone answer until the user's next training, which leaves it out.
    Nothing to undo: 409. Two undos at once remove two answers, each its own latest at that moment."""
    for _ in range(STORE_ATTEMPTS):
        row = session.exec(
            select(Preference, PairQuery)
            .join(PairQuery, col(PairQuery.id) == Preference.query_id)
            .where(col(Preference.user_id) == user_id)
            .order_by(col(Preference.id).desc())
            .limit(1)
        ).first()
        if row is None:
            raise HTTPException(status.HTTP_409_CONFLICT, f"user {user_id} has no answer to undo")
        pref, q = row
        rm = session.exec(
            select(RewardModel).where(col(RewardModel.user_id) == user_id).order_by(col(RewardModel.version).desc())
        ).first()
        if rm is None:
            trained_on = False
        elif rm.labels_through is not None:  # the highest answer id its training read
            trained_on = pk(pref) <= rm.labels_through
        else:  # a model trained before that was recorded: by the times
            trained_on = as_utc(rm.created_at) >= as_utc(pref.created_at)
        session.expunge(pref)
        removed = session.execute(delete(Preference).where(col(Preference.id) == pref.id))
        session.commit()
        if rowcount(removed) == 1:
            return q, pref, trained_on
        # a concurrent undo removed this one first: read the latest again
    raise HTTPException(status.HTTP_409_CONFLICT, "this user's answers keep being undone concurrently; retry")


def export_jsonl(session: Session, user_id: int) -> str:
    """Every answer of the user, oldest first, one JSON object a line: query id, choice ('a' = the first
    segment), time, the segment ids and, for each, its pool key and index in that pool, or (a probe segment:
    a gait a traversal produced, ``pool_index`` null) its checkpoint id and index in that checkpoint's probes."""
    import json

    sa, sb = aliased(Segment), aliased(Segment)
    rows = session.exec(
        select(Preference, PairQuery, sa, sb)
        .join(PairQuery, col(PairQuery.id) == Preference.query_id)
        .join(sa, col(sa.id) == PairQuery.seg_a)
        .join(sb, col(sb.id) == PairQuery.seg_b)
        .where(col(Preference.user_id) == user_id)
        .order_by(col(Preference.id))
    ).all()
    lines = [
        json.dumps(
            {
                "query_id": q.id,
                "choice": p.choice,
                "created_at": as_utc(p.created_at).isoformat(),
                "segments": [q.seg_a, q.seg_b],
                "task": a.task,
                "pool_key": [a.pool_key, b.pool_key],
                "pool_index": [a.pool_index, b.pool_index],
                "probe": [None if x.checkpoint_id is None else [x.checkpoint_id, x.probe_index] for x in (a, b)],
            }
        )
        for p, q, a, b in rows
    ]
    return "".join(line + "\n" for line in lines)


def upsert_assignment(
    session: Session, user_id: int, checkpoint_id: int, traversal_id: int, competence: float, how: AssignedBy
) -> bool:
    """Write the user's served checkpoint in ONE statement (INSERT ... ON CONFLICT DO UPDATE, SQLite and
    PostgreSQL), so a traversal finishing and a training onboarding the same user at once never both insert
    (one would fail) nor read-then-overwrite each other. An onboarding never replaces a traversal's
    assignment (the conflict's update is conditional on the stored row being an onboarding's); a traversal's
    always replaces. True if the row was written. Callers write their users in increasing id order."""
    from sqlalchemy.dialects import postgresql, sqlite

    insert = postgresql.insert if session.get_bind().dialect.name == "postgresql" else sqlite.insert
    stmt = insert(Assignment).values(
        user_id=user_id,
        checkpoint_id=checkpoint_id,
        traversal_id=traversal_id,
        competence=competence,
        how=str(how),
        updated_at=utcnow(),
    )
    cols = ("checkpoint_id", "traversal_id", "competence", "how", "updated_at")
    stmt = stmt.on_conflict_do_update(
        index_elements=["user_id"],
        set_={c: stmt.excluded[c] for c in cols},
        where=(col(Assignment.how) == AssignedBy.onboarding) if how == AssignedBy.onboarding else None,
    )
    # RETURNING, not rowcount: an ORM session's INSERT reports no rowcount on PostgreSQL (-1)
    return session.execute(stmt.returning(col(Assignment.user_id))).first() is not None


def assigned(session: Session, user_id: int) -> tuple[Assignment, Checkpoint]:
    """The user's served checkpoint (Eq. serve) and its assignment row; 404 before a traversal finished."""
    asg = session.get(Assignment, user_id)
    ck = None if asg is None else session.get(Checkpoint, asg.checkpoint_id)
    if asg is None or ck is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"user {user_id} has no policy yet: a traversal must finish first"
        )
    return asg, ck
