"""The comparison page and the operator's dashboard.

A person gets a link ``<base>/label#code=<code>`` from the operator (``GET /users/{id}/label-link``).
The code sits in the URL fragment, which browsers never send to a server (so no access log or proxy
sees it); the page posts it once to ``POST /label/session``, which answers with an HttpOnly,
SameSite=Strict session cookie, and the page drops the fragment from the address bar before it
shows anything. Everything the page does after that goes through ``/label/api/*`` on that cookie.

The two segments play in one saved viser scene per pair (``app/ui/scene.py``), fetched by viser's
own browser client (served here at ``/label/viser/``) from ``/label/scenes/{query_id}.viser``.
"""

from __future__ import annotations

import os
import secrets
from datetime import timedelta
from pathlib import Path
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Cookie, Depends, HTTPException, Query, Request, Response
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse
from sqlmodel import Session, col, select

from curripo_core.queries import HELDOUT_SHOWN

from ..api.deps import BODY, AdminDep, SessionDep, SessionRoute, hash_token, refusals
from ..crud import draw_query, label_count, latest_reward_models, ready_pool, store_answers, undo_last, user_public
from ..models import (
    AnswerBody,
    Assignment,
    Checkpoint,
    DbId,
    LabelLink,
    LabelLinkPublic,
    LabelSession,
    LabelSessionPublic,
    PageQuery,
    PageRobot,
    PageStatus,
    PageUndone,
    PairQuery,
    Preference,
    PreferenceItem,
    Segment,
    SessionBody,
    User,
    as_utc,
    utcnow,
)
from ..segment_source import segment_ref
from ..store import fetch
from .scene import ASPECT, LANES, SPEEDS, SceneSpeed, client_index, framing, playback

STATIC = Path(__file__).resolve().parent.parent / "static"
"""the pages, inside the package (package data), so an installed wheel serves them too."""
COOKIE = "curripo_label"

router = APIRouter(include_in_schema=True, tags=["labelling page"], route_class=SessionRoute)


# -- the link and the session ---------------------------------------------------------------------
@router.get("/users/{user_id}/label-link", response_model=LabelLinkPublic, responses=refusals(401, 403, 404))
def label_link(user_id: DbId, request: Request, session: SessionDep, _: AdminDep) -> dict:
    """A fresh link a person opens to label as this user (valid ``label_link_days``; it can be
    opened again in that time, e.g. on a second device). The code is stored hashed."""
    if session.get(User, user_id) is None:
        raise HTTPException(404, f"user {user_id} not found")
    st = request.app.state.settings
    code = secrets.token_urlsafe(24)
    link = LabelLink(
        user_id=user_id, code_hash=hash_token(code), expires_at=utcnow() + timedelta(days=st.label_link_days)
    )
    session.add(link)
    session.commit()
    base = (st.public_url or str(request.base_url)).rstrip("/")
    return {"url": f"{base}/label#code={code}", "expires_at": link.expires_at.isoformat()}


@router.post("/label/session", response_model=LabelSessionPublic, responses=refusals(*BODY, 401))
def open_session(body: SessionBody, request: Request, response: Response, session: SessionDep) -> dict:
    """Exchange a link's code for a session cookie (HttpOnly: the page's scripts never see it)."""
    link = session.exec(select(LabelLink).where(LabelLink.code_hash == hash_token(body.code))).first()
    if link is None or as_utc(link.expires_at) < utcnow():
        raise HTTPException(401, "this labelling link is unknown or has expired; ask the operator for a new one")
    user = session.get(User, link.user_id)
    if link.id is None or user is None:  # a stored link has an id, and its user (foreign key)
        raise HTTPException(401, "this labelling link is unknown or has expired; ask the operator for a new one")
    st = request.app.state.settings
    token = secrets.token_urlsafe(32)
    expires = utcnow() + timedelta(days=st.label_session_days)
    session.add(LabelSession(user_id=link.user_id, token_hash=hash_token(token), link_id=link.id, expires_at=expires))
    session.commit()
    # Secure when people reach the service over https: the public URL says so (behind a TLS proxy the
    # request itself is plain http, and proxy headers are not read)
    secure = (st.public_url or str(request.base_url)).lower().startswith("https://")
    response.set_cookie(
        COOKIE,
        token,
        max_age=int(st.label_session_days * 86400),
        httponly=True,
        samesite="strict",
        path="/label",
        secure=secure,
    )
    return {"user_id": link.user_id, "name": user.name}


def label_user(request: Request, curripo_label: Annotated[str | None, Cookie()] = None) -> User:
    """The person of this session cookie. A sync dependency (a worker thread) with a session of its own,
    closed before it returns: the endpoint's session is the endpoint's alone (``deps.get_session``)."""
    if not curripo_label:
        raise HTTPException(401, "no labelling session: open the link the operator gave you")
    with Session(request.app.state.engine, expire_on_commit=False) as session:
        ls = session.exec(select(LabelSession).where(LabelSession.token_hash == hash_token(curripo_label))).first()
        user = None if ls is None or as_utc(ls.expires_at) < utcnow() else session.get(User, ls.user_id)
    if user is None:
        raise HTTPException(401, "this labelling session is unknown or has expired; open your link again")
    return user


LabelUser = Annotated[User, Depends(label_user)]


def _uid(user: User) -> int:
    """A stored user's id (a row read back from the database always has one)."""
    if user.id is None:
        raise HTTPException(500, "a labelling session points at a user without an id")
    return user.id


# -- the page's API (cookie) -----------------------------------------------------------------------
def _status(session: Session, user: User) -> dict:
    """Who is labelling, how many pairs they answered, whether their reward model and policy exist."""
    up = user_public(session, user)
    rm, pol = up.reward_model, up.policy
    return {
        "user": {"id": up.id, "name": up.name},
        "answered": up.label_count,
        "reward_model": None
        if rm is None
        else {
            "version": rm.version,
            # shown once it rests on enough answers (a model from before heldout_pairs was kept: as it is)
            "accuracy": rm.accuracy if rm.heldout_pairs is None or rm.heldout_pairs >= HELDOUT_SHOWN else None,
            "heldout_pairs": rm.heldout_pairs,
            "heldout_needed": HELDOUT_SHOWN,
        },
        "policy": None
        if pol is None
        else {"checkpoint_id": pol.checkpoint_id, "competence": pol.competence, "how": pol.how},
    }


SpeedQuery = Annotated[
    SceneSpeed,
    Query(description="playback speed, times the task's own (real time or Hopper's slow motion): " + ", ".join(SPEEDS)),
]


def scene_url(q: PairQuery) -> str:
    return f"/label/scenes/{q.id}.viser"


INSTRUCTIONS = {
    "hc-1d": "Which robot runs the way you want?",
    "hc-2d": "Which robot runs the way you want: its speed and how hard it works?",
    "h-1d": "Which robot hops the way you want?",
    "h-2d": "Which robot hops the way you want: its speed and its height?",
}
"""What a person judges on each task, unless the operator says it in ``CURRIPO_LABEL_INSTRUCTION``."""


def instruction(settings) -> str:
    return settings.label_instruction or INSTRUCTIONS.get(settings.task, "Which robot moves the way you want?")


@router.get("/label/api/next", response_model=PageQuery, responses=refusals(401, 409, 503))
def page_next(request: Request, session: SessionDep, user: LabelUser) -> dict:
    """This user's oldest unanswered pair, else a new one; with the scene to play and how fast, what to
    judge, and the pair after it (``upcoming``, drawn now if need be) for the page to load meanwhile."""
    uid = _uid(user)
    answered = select(Preference.query_id).where(Preference.user_id == uid)
    waiting = list(
        session.exec(
            select(PairQuery)
            .where(PairQuery.user_id == uid, col(PairQuery.id).not_in(answered))
            .order_by(col(PairQuery.id))
            .limit(2)
        ).all()
    )
    if not waiting:
        waiting.append(draw_query(request, session, uid))  # none left to draw: its 409 is the page's answer
    if len(waiting) < 2:  # the pair after this one, whose scene the page loads meanwhile (none left: None)
        try:
            waiting.append(draw_query(request, session, uid))
        except HTTPException as e:
            if e.status_code != 409:
                raise
    q, upcoming = waiting[0], (waiting[1] if len(waiting) > 1 else None)
    pool = ready_pool(request, session, "try again")  # pairs waiting need no draw, but the scene needs the pool
    task = pool.task
    model = request.app.state.scenes.model(task)
    pb = playback(float(model.opt.timestep) * task.env.frame_skip, pool.segments.length)
    return {
        "query_id": q.id,
        "segments": [q.seg_a, q.seg_b],
        "task": task.name,
        "scene_url": scene_url(q),
        "instruction": instruction(request.app.state.settings),
        "upcoming": None
        if upcoming is None
        else {"query_id": upcoming.id, "segments": [upcoming.seg_a, upcoming.seg_b], "scene_url": scene_url(upcoming)},
        "slowdown": pb.slowdown,
        "camera": framing(model).camera,  # the field of view comes with the recording
        **_status(session, user),
    }


@router.post("/label/api/answer", status_code=201, response_model=PageStatus, responses=refusals(*BODY, 401, 404, 409))
def page_answer(body: AnswerBody, session: SessionDep, user: LabelUser) -> dict:
    """The person's answer, stored as a preference row like any other (left = a, right = b). Only a
    JSON body is read (FastAPI refuses others with 422), which a cross-site form cannot send; the
    cookie is SameSite=Strict besides."""
    store_answers(session, _uid(user), [PreferenceItem(query_id=body.query_id, choice=body.choice)])
    return _status(session, user)


@router.post("/label/api/undo", response_model=PageUndone, responses=refusals(401, 409))
def page_undo(session: SessionDep, user: LabelUser) -> dict:
    """Undo the person's latest answer (``u`` on the page): the answer is removed and its pair is the next
    one shown (the oldest unanswered). Nothing to undo: 409."""
    uid = _uid(user)
    q, pref, trained_on = undo_last(session, uid)
    undone = {
        "query_id": q.id,
        "segments": [q.seg_a, q.seg_b],
        "choice": pref.choice,
        "created_at": pref.created_at,
        "trained_on": trained_on,
        "label_count": label_count(session, uid),
    }
    return {**_status(session, user), "undone": undone}


@router.get(
    "/label/scenes/{query_id}.viser",
    response_class=FileResponse,
    responses={
        200: {"description": "The pair's viser recording", "content": {"application/octet-stream": {}}},
        **refusals(401, 404, 410, 503),
    },
)
def page_scene(
    query_id: DbId, request: Request, session: SessionDep, user: LabelUser, speed: SpeedQuery = "1"
) -> FileResponse:
    """The pair's saved viser scene at the person's playback ``speed`` (rendered on first request, then cached
    on disk). A plain def: FastAPI runs it in its thread pool, so neither the DB nor a render blocks the event
    loop."""
    q = session.get(PairQuery, query_id)
    if q is None or q.user_id != user.id:
        raise HTTPException(404, f"query {query_id} not found")
    seg_a, seg_b = session.get(Segment, q.seg_a), session.get(Segment, q.seg_b)
    if seg_a is None or seg_b is None:  # segments are never deleted; a foreign key holds them
        raise HTTPException(404, f"query {query_id}'s segments are gone")
    segs = [seg_a, seg_b]
    state = request.app.state
    pool = state.pool.get()
    if pool is None or pool.segments.qpos is None:
        raise HTTPException(503, "the behaviour pool is not loaded yet")
    if any(s.pool_key != state.pool.key for s in segs):
        raise HTTPException(410, f"query {query_id} is from another behaviour pool than the one loaded")
    try:
        qpos = state.segments.take(session, segs).qpos
    except FileNotFoundError:
        raise HTTPException(410, f"query {query_id}'s probe segment file is gone") from None
    session.close()  # its connection back to the pool before the render waits on the renderer's lock
    key = f"{segs[0].pool_key}/{segment_ref(segs[0])}-{segment_ref(segs[1])}"
    path = state.scenes.pair(pool.task, key, *qpos, speed=speed)
    return FileResponse(path, media_type="application/octet-stream", headers={"Cache-Control": "private, max-age=3600"})


ROBOT_WARMUP_SEGMENTS = 3
"""Segments the served robot runs from its reset before the stretch the "my robot" view replays (past the start)."""


def robot_stretch(task, ck_path: str | os.PathLike, segment_len: int) -> tuple[np.ndarray, float]:
    """The qpos (L, nq) and mean velocity of the last whole segment of ``ROBOT_WARMUP_SEGMENTS + 1`` segments'
    worth of the checkpoint's deterministic gait from a reset (after a fall the episode starts again, so it
    is the last segment before or after one). Seeded: the same checkpoint always replays the same stretch."""
    from curripo_core.policy import load_checkpoint
    from curripo_core.pool import collect_segments

    policy, _ = load_checkpoint(ck_path)
    segs = collect_segments(
        task, policy, (ROBOT_WARMUP_SEGMENTS + 1) * segment_len, 0, segment_len, n_envs=1, deterministic=True
    )
    if len(segs) == 0 or segs.qpos is None:
        raise HTTPException(409, "your robot falls before it has run one segment; there is nothing to replay")
    last = len(segs) - 1
    return segs.qpos[last], float(segs.features[last, :, 0].mean())


@router.get("/label/api/robot", response_model=PageRobot, responses=refusals(401, 404))
def page_robot(session: SessionDep, user: LabelUser) -> dict:
    """Where the "my robot" view's scene is: the person's served robot (left lane) beside the pool segment
    their own newest reward model rates best (right lane). 404 while no robot is served to them."""
    uid = _uid(user)
    asg = session.get(Assignment, uid)
    rm = latest_reward_models(session, [uid]).get(uid)
    if asg is None or rm is None:
        raise HTTPException(404, "no robot is served to you yet: it comes once your answers have trained a model")
    return {
        "checkpoint_id": asg.checkpoint_id,
        "how": asg.how,
        "scene_url": f"/label/robots/{asg.checkpoint_id}.viser",
        **_status(session, user),
    }


@router.get(
    "/label/robots/{checkpoint_id}.viser",
    response_class=FileResponse,
    responses={
        200: {
            "description": "The served robot beside the best-rated pool segment",
            "content": {"application/octet-stream": {}},
        },
        **refusals(401, 404, 409, 503),
    },
)
def robot_scene(
    checkpoint_id: DbId, request: Request, session: SessionDep, user: LabelUser, speed: SpeedQuery = "1"
) -> FileResponse:
    """The "my robot" recording: the person's served checkpoint (only their own; another id reads as unknown)
    replayed for one segment of its gait, beside the pool segment their newest model rates best. Rendered on
    the first request and cached per (checkpoint, reward model); a plain def, in the thread pool."""
    uid = _uid(user)
    asg = session.get(Assignment, uid)
    ck = session.get(Checkpoint, checkpoint_id)
    rm = latest_reward_models(session, [uid]).get(uid)
    if asg is None or ck is None or asg.checkpoint_id != checkpoint_id or rm is None:
        raise HTTPException(404, f"checkpoint {checkpoint_id} is not your robot")
    state = request.app.state
    pool = state.pool.get()
    if pool is None or pool.segments.qpos is None:
        raise HTTPException(503, "the behaviour pool is not loaded yet")
    ck_path, bank_path, bank_index, members, rm_id = ck.path, rm.bank_path, rm.bank_index, rm.members, rm.id
    session.close()  # its connection back to the pool before the rollout and the render
    key = f"{state.pool.key}/robot-{checkpoint_id}-rm{rm_id}"  # the pool's run on the right: per pool, as pairs
    path = state.scenes.cached(key, speed)  # here, or made by another replica
    if path is None:  # (the renderer checks again under its lock: two first requests record once)
        from curripo_core.reward_bank import assemble_bank, member_rows

        bank_file = fetch(state.engine, state.settings, bank_path)  # from the artifact store if not here
        bank, _ = assemble_bank([(bank_file, r) for r in member_rows(bank_index, members)])
        best = int(np.argmax(bank.segment_scores(pool.segments.obs, pool.segments.act).mean(axis=0)))  # members' mean
        mine, _ = robot_stretch(pool.task, fetch(state.engine, state.settings, ck_path), pool.segments.length)
        path = state.scenes.pair(pool.task, key, mine, pool.segments.qpos[best], speed=speed)
    return FileResponse(path, media_type="application/octet-stream", headers={"Cache-Control": "private, max-age=3600"})


# Both pages may talk to this origin only: viser's client fetches whatever ?playbackPath= names and
# renders a recording's HTML elements, so a crafted link could otherwise play a foreign file with
# script in it on this origin. Inline script, wasm and blob workers are what viser's single-file
# client needs; nothing may frame the pages but this origin.
CSP = (
    "default-src 'self'; connect-src 'self'; script-src 'self' 'unsafe-inline' 'wasm-unsafe-eval' blob:; "
    "worker-src 'self' blob:; style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; "
    "font-src 'self' data:; frame-ancestors 'self'; base-uri 'none'; form-action 'none'"
)
PAGE_HEADERS = {"Content-Security-Policy": CSP, "Referrer-Policy": "no-referrer", "X-Content-Type-Options": "nosniff"}


def page_values() -> dict[str, str]:
    """What label.html's ``{{name}}`` placeholders stand for: each lane's colour and its name from
    ``scene.LANES`` (the colour the robot is drawn in), the scene's least width / height, and the playback
    speeds a person can choose (scene.SPEEDS)."""
    out = {"aspect": f"{ASPECT:g}", "speed_options": "".join(f'<option value="{v}">{v}x</option>' for v in SPEEDS)}
    for lane, spec in LANES.items():
        out[f"{lane}_rgb"], out[f"{lane}_colour"] = spec.css, spec.colour
    return out


@router.get("/", include_in_schema=False)
def root() -> RedirectResponse:
    """People who open the service's address land on the operator's dashboard (the API's docs: /docs)."""
    return RedirectResponse("/dashboard", status_code=307)


@router.get("/label", response_class=HTMLResponse, include_in_schema=False)
def label_page() -> HTMLResponse:
    html = (STATIC / "label.html").read_text()
    for name, value in page_values().items():
        html = html.replace("{{" + name + "}}", value)
    return HTMLResponse(html, headers={**PAGE_HEADERS, "Cache-Control": "no-store"})


@router.get("/label/viser/", include_in_schema=False)
def viser_client() -> FileResponse:
    """viser's browser client (one self-contained file from the installed viser package)."""
    return FileResponse(client_index(), media_type="text/html", headers=PAGE_HEADERS)


# -- the dashboard (admin bearer token, kept by the page in sessionStorage) ---------------------------
@router.get("/dashboard", response_class=HTMLResponse, include_in_schema=False)
def dashboard_page() -> HTMLResponse:
    return HTMLResponse((STATIC / "dashboard.html").read_text(), headers={**PAGE_HEADERS, "Cache-Control": "no-store"})
