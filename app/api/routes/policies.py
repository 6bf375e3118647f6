"""Each user's served policy (Eq. serve): its reference, its weights, and actions from it."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException, Request, status
from fastapi.responses import FileResponse, Response
from sqlmodel import Session
from starlette.concurrency import run_in_threadpool

from ...crud import assigned
from ...models import ActBody, ActionPublic, ActionsPublic, AssignedBy, Assignment, Checkpoint, DbId, PolicyPublic, pk
from ...store import fetch
from ..act import ACT_PATH, action_body, cached_assignment, check_batch, read_assignment
from ..deps import BODY, ActorDep, CallerDep, SessionDep, SessionRoute, not_found, refusals, user_or_admin

router = APIRouter(tags=["policies"], route_class=SessionRoute)


@router.get("/users/{user_id}/policy", response_model=PolicyPublic, responses=refusals(401, 404))
def get_policy(user_id: DbId, session: SessionDep, caller: CallerDep) -> PolicyPublic:
    """The user's served checkpoint (Eq. serve: its best over the wake of the last traversal it was in, or, for
    a user who joined after it, over that traversal's wake by the user's own model: ``how``)."""
    user_or_admin(caller, session, user_id)
    asg, ck = assigned(session, user_id)
    return PolicyPublic(
        checkpoint_id=pk(ck),
        competence=asg.competence,
        traversal_id=asg.traversal_id,
        how=AssignedBy(asg.how),
        obs_dim=ck.obs_dim,
        act_dim=ck.act_dim,
    )


@router.get(
    "/checkpoints/{checkpoint_id}/weights",
    response_class=FileResponse,
    responses={
        200: {
            "description": "The checkpoint (safetensors; curripo_core.policy.load_checkpoint reads it)",
            "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
        },
        **refusals(401, 404, 410),
    },
)
def get_weights(checkpoint_id: DbId, request: Request, session: SessionDep, caller: CallerDep) -> FileResponse:
    """A checkpoint's weights: the admin any, a user only the one it is served."""
    ck = _readable_checkpoint(session, caller, checkpoint_id)
    return FileResponse(
        _checkpoint_file(request, session, ck),
        media_type="application/octet-stream",
        filename=f"checkpoint-{ck.id}.safetensors",
    )


@router.get(
    "/checkpoints/{checkpoint_id}/onnx",
    response_class=Response,
    responses={
        200: {
            "description": "The checkpoint's deterministic policy as an ONNX model (curripo_core.onnx_export): input "
            "`observation` (batch, obs_dim) float64, output `action` (batch, act_dim) float32, the observation "
            "normaliser folded in; onnxruntime's actions equal /act's with deterministic=true",
            "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
        },
        **refusals(401, 404, 410),
    },
)
def get_onnx(checkpoint_id: DbId, request: Request, session: SessionDep, caller: CallerDep) -> Response:
    """A checkpoint's policy as ONNX, for a robot that runs it without a round trip per action: the admin any, a
    user only the one it is served. Built from the stored weights on each call (a few milliseconds, in a worker
    thread: this route is sync)."""
    from curripo_core.onnx_export import policy_onnx
    from curripo_core.policy import load_checkpoint

    ck = _readable_checkpoint(session, caller, checkpoint_id)
    ck_id, path = ck.id, _checkpoint_file(request, session, ck)
    session.close()  # its connection back to the pool before the build
    pol, _ = load_checkpoint(path)
    return Response(
        policy_onnx(pol, name=f"curripo-checkpoint-{ck_id}"),
        media_type="application/octet-stream",
        headers={"Content-Disposition": f'attachment; filename="checkpoint-{ck_id}.onnx"', "ETag": f'"{ck_id}"'},
    )


def _checkpoint_file(request: Request, session: Session, ck: Checkpoint) -> Path:
    """The checkpoint's file here (from the artifact store when this replica has no copy, checked against its
    sha256, read with the request's own session); 410 when neither has it (a row from before the store whose
    file was removed)."""
    st = request.app.state
    try:
        return fetch(st.engine, st.settings, ck.path, ck.sha256, session=session)
    except FileNotFoundError:
        raise HTTPException(status.HTTP_410_GONE, f"checkpoint {ck.id}'s stored file is gone") from None


def _readable_checkpoint(session: Session, caller, checkpoint_id: int) -> Checkpoint:
    """The checkpoint, if the caller may read it (the admin any, a user only the one it is served); 404 otherwise,
    the same answer as for an unknown id."""
    ck = session.get(Checkpoint, checkpoint_id)
    if ck is not None and not caller.admin:
        asg = session.get(Assignment, caller.user_id)
        if asg is None or asg.checkpoint_id != checkpoint_id:
            ck = None
    if ck is None:
        raise not_found("checkpoint", checkpoint_id)
    return ck


@router.post(
    ACT_PATH,
    response_model=ActionPublic | ActionsPublic,  # the OpenAPI shape of the body action_body writes
    responses=refusals(*BODY, 401, 403, 404),
)
async def act(user_id: ActorDep, body: ActBody, request: Request) -> Response:
    """Actions of the user's served policy: ``{observation}`` -> ``{action}``, ``{observations}`` ->
    ``{actions}``. Async: a warm call reads no table and no file (token, assignment and policy cached)
    and runs numpy inference on the cached policy on the loop; each miss is read in a worker thread.
    Warm, well-formed calls are answered by ``app.api.act.ActFastPath`` before they reach this route;
    this route is the reference for every other case (all the 4xx answers)."""
    state = request.app.state
    # a miss (cold cache, or expired) reads the database in a worker thread, never on the event loop
    hit = cached_assignment(state, user_id)
    ck_id, ck_path, obs_dim = hit if hit is not None else await run_in_threadpool(read_assignment, state, user_id)
    if body.observations is None:
        assert body.observation is not None  # ActBody: exactly one of the two
        batch, single = [body.observation], True
    else:
        batch, single = body.observations, False
    obs = check_batch(batch, obs_dim, state.settings.max_batch, single)
    pol = state.policies.peek(ck_id) or await run_in_threadpool(state.policies.get, ck_id, ck_path)
    a = pol.act(obs, state.rng, deterministic=body.deterministic)
    # the fast paths' very bytes (one encoder; skips FastAPI's recursive jsonable_encoder on a big batch)
    return Response(action_body(a, single), media_type="application/json")
