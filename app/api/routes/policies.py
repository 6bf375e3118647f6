"""Each user's served policy (Eq. serve): its reference, its weights, and actions from it."""

from __future__ import annotations

import time

import numpy as np
from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse
from pydantic import BaseModel, ConfigDict
from sqlmodel import Session

from ...models import Assignment, Checkpoint
from ..deps import CallerDep, CredDep, SessionDep, not_found, resolve_caller, self_only, user_or_admin

router = APIRouter(tags=["policies"])


class ActBody(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    observation: list[float] | None = None
    observations: list[list[float]] | None = None
    deterministic: bool = True


def _assigned(session, user_id: int) -> tuple[Assignment, Checkpoint]:
    asg = session.get(Assignment, user_id)
    if asg is None:
        raise HTTPException(404, f"user {user_id} has no policy yet: a traversal must finish first")
    return asg, session.get(Checkpoint, asg.checkpoint_id)


@router.get("/users/{user_id}/policy")
def get_policy(user_id: int, session: SessionDep, caller: CallerDep) -> dict:
    user_or_admin(caller, session, user_id)
    asg, ck = _assigned(session, user_id)
    return {"checkpoint_id": ck.id, "competence": asg.competence, "traversal_id": asg.traversal_id,
            "obs_dim": ck.obs_dim, "act_dim": ck.act_dim}  # fmt: skip


@router.get("/checkpoints/{checkpoint_id}/weights")
def get_weights(checkpoint_id: int, session: SessionDep, caller: CallerDep):
    ck = session.get(Checkpoint, checkpoint_id)
    if ck is not None and not caller.admin:
        asg = session.get(Assignment, caller.user_id)
        if asg is None or asg.checkpoint_id != checkpoint_id:
            ck = None  # not assigned to this user: the same answer as an unknown id
    if ck is None:
        raise not_found("checkpoint", checkpoint_id)
    return FileResponse(ck.path, media_type="application/octet-stream", filename=f"checkpoint-{ck.id}.safetensors")


ASSIGNMENT_TTL_S = 2.0


def _assigned_cached(request: Request, user_id: int) -> tuple[int, str, int]:
    """(checkpoint id, path, obs_dim) of the user's assignment, re-read from the DB every 2 s at most
    (a finishing traversal in the worker process may reassign)."""
    cache = request.app.state.assignment_cache
    now = time.monotonic()
    hit = cache.get(user_id)
    if hit is not None and hit[0] > now:
        return hit[1:]
    with Session(request.app.state.engine) as session:
        _, ck = _assigned(session, user_id)
    cache[user_id] = (now + ASSIGNMENT_TTL_S, ck.id, ck.path, ck.obs_dim)
    return ck.id, ck.path, ck.obs_dim


@router.post("/users/{user_id}/act")
async def act(user_id: int, body: ActBody, request: Request, cred: CredDep) -> dict:
    """The hot path: async, no thread hop; a warm call reads no table (token and assignment cached) and
    runs numpy inference on the cached policy (microseconds for one observation)."""
    self_only(resolve_caller(request, cred, None), user_id)
    if (body.observation is None) == (body.observations is None):
        raise HTTPException(422, "send exactly one of observation (a list) or observations (a list of lists)")
    ck_id, ck_path, obs_dim = _assigned_cached(request, user_id)
    batch = body.observations if body.observations is not None else [body.observation]
    limit = request.app.state.settings.max_batch
    if not batch:
        raise HTTPException(422, "observations is empty")
    if len(batch) > limit:
        raise HTTPException(413, f"at most {limit} observations per request, got {len(batch)}")
    bad_len = next((i for i, o in enumerate(batch) if len(o) != obs_dim), None)
    if bad_len is not None:
        raise HTTPException(422, f"observation {bad_len} has {len(batch[bad_len])} entries, this policy takes {obs_dim}")
    obs = np.asarray(batch, dtype=np.float64)
    finite = np.isfinite(obs).all(axis=1)
    if not finite.all():
        raise HTTPException(422, f"observation {int(np.argmin(finite))} holds NaN or infinity")
    pol = request.app.state.policies.get(ck_id, ck_path)
    a = pol.act(obs, request.app.state.rng, deterministic=body.deterministic)
    # plain floats straight to JSON (skips FastAPI's recursive jsonable_encoder on a big batch)
    if body.observations is None:
        return JSONResponse({"action": a[0].tolist()})
    return JSONResponse({"actions": a.tolist()})
