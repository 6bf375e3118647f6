"""Each user's served policy (Eq. serve): its reference, its weights, and actions from it."""

from __future__ import annotations

import json
import time

import numpy as np
from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse
from pydantic import BaseModel, ConfigDict
from sqlmodel import Session

from ...models import Assignment, Checkpoint
from ..deps import CallerDep, CredDep, SessionDep, hash_token, not_found, resolve_caller, self_only, user_or_admin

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
    return {
        "checkpoint_id": ck.id,
        "competence": asg.competence,
        "traversal_id": asg.traversal_id,
        "obs_dim": ck.obs_dim,
        "act_dim": ck.act_dim,
    }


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
    assert ck.id is not None  # a row read from the table has its primary key
    cache[user_id] = (now + ASSIGNMENT_TTL_S, ck.id, ck.path, ck.obs_dim)
    return ck.id, ck.path, ck.obs_dim


def check_batch(batch: list, obs_dim: int, limit: int) -> np.ndarray:
    """The observations as a float64 array, or the 4xx that says what is wrong with them."""
    if not batch:
        raise HTTPException(422, "observations is empty")
    if len(batch) > limit:
        raise HTTPException(413, f"at most {limit} observations per request, got {len(batch)}")
    bad_len = next((i for i, o in enumerate(batch) if len(o) != obs_dim), None)
    if bad_len is not None:
        raise HTTPException(
            422, f"observation {bad_len} has {len(batch[bad_len])} entries, this policy takes {obs_dim}"
        )
    obs = np.asarray(batch, dtype=np.float64)
    finite = np.isfinite(obs).all(axis=1)
    if not finite.all():
        raise HTTPException(422, f"observation {int(np.argmin(finite))} holds NaN or infinity")
    return obs


@router.post("/users/{user_id}/act", response_model=dict)  # the OpenAPI shape the JSONResponse body has
async def act(user_id: int, body: ActBody, request: Request, cred: CredDep) -> JSONResponse:
    """Async, no thread hop; a warm call reads no table (token and assignment cached) and runs numpy
    inference on the cached policy. Warm, well-formed calls are answered by ``ActFastPath`` before
    they reach this route; this route is the reference for every other case (all the 4xx answers)."""
    self_only(resolve_caller(request, cred, None), user_id)
    if (body.observation is None) == (body.observations is None):
        raise HTTPException(422, "send exactly one of observation (a list) or observations (a list of lists)")
    ck_id, ck_path, obs_dim = _assigned_cached(request, user_id)
    batch = body.observations if body.observations is not None else [body.observation]
    obs = check_batch(batch, obs_dim, request.app.state.settings.max_batch)
    pol = request.app.state.policies.get(ck_id, ck_path)
    a = pol.act(obs, request.app.state.rng, deterministic=body.deterministic)
    # plain floats straight to JSON (skips FastAPI's recursive jsonable_encoder on a big batch)
    if body.observations is None:
        return JSONResponse({"action": a[0].tolist()})
    return JSONResponse({"actions": a.tolist()})


def _numbers(row) -> bool:
    """A JSON array of numbers, as ActBody's strict ``list[float]`` takes it (ints yes, bools no)."""
    return type(row) is list and all(type(x) is float or type(x) is int for x in row)


class ActFastPath:
    """Pure-ASGI answer to the warm, well-formed ``POST /users/{id}/act``, outermost, in front of
    Starlette's middleware and FastAPI's routing, dependency solving and body model (measured: those
    cost ~0.5 ms a request on this machine, 10x the inference); it counts its answers in /metrics.
    It answers only when every check passes on cached state: a JSON body of exactly ``observation`` or
    ``observations`` (+ optional bool ``deterministic``), a user
    token already in the token cache for this very user, an unexpired cached assignment. Anything
    else -- a cold cache, a bad token, a malformed body, a wrong length, NaN -- is handed, body
    replayed, to the ``act`` route above, so every error answer comes from one place."""

    def __init__(self, app, fastapi_app):  # the inner stack, and the FastAPI app (its state)
        self.app, self.fa = app, fastapi_app

    async def __call__(self, scope, receive, send):
        path = scope.get("path", "")
        if (
            scope["type"] != "http"
            or scope["method"] != "POST"
            or not path.endswith("/act")
            or not path.startswith("/users/")
        ):
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        chunks, more = [], True
        while more:
            msg = await receive()
            if msg["type"] != "http.request":  # the client went away
                return
            chunks.append(msg.get("body", b""))
            more = msg.get("more_body", False)
        body = b"".join(chunks)
        try:
            out = self._answer(scope, body)
        except Exception:  # e.g. a checkpoint file gone: the route answers it, with the app's error handling
            out = None
        if out is None:
            sent = False

            async def replay():
                nonlocal sent
                if not sent:
                    sent = True
                    return {"type": "http.request", "body": body, "more_body": False}
                return await receive()

            return await self.app(scope, replay, send)
        await send(
            {
                "type": "http.response.start",
                "status": 200,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(out)).encode())],
            }
        )
        await send({"type": "http.response.body", "body": out})
        self.fa.state.metrics.observe_fast_act(ACT_ROUTE.path, time.perf_counter() - t0)

    def _answer(self, scope, body: bytes) -> bytes | None:
        """The response body, or None: let the route answer."""
        uid = scope["path"][len("/users/") : -len("/act")]
        if not (uid.isascii() and uid.isdigit()):  # what the route's int path parameter takes, no more
            return None
        user_id = int(uid)
        auth = ctype = None
        for k, v in scope["headers"]:  # the first of each, as Starlette's headers.get reads them
            if k == b"authorization" and auth is None:
                auth = v
            elif k == b"content-type" and ctype is None:
                ctype = v
        if (
            auth is None
            or ctype is None
            or ctype.split(b";")[0].strip().lower() != b"application/json"
            or auth[:7].lower() != b"bearer "
        ):
            return None
        state = self.fa.state
        if state.token_cache.get(hash_token(auth[7:].decode("latin-1"))) != user_id:
            return None  # unknown here (the route looks it up), another user's, or the admin's
        hit = state.assignment_cache.get(user_id)
        if hit is None or hit[0] <= time.monotonic():
            return None
        _, ck_id, ck_path, obs_dim = hit
        try:
            data = json.loads(body)
        except ValueError:
            return None
        if type(data) is not dict or not data.keys() <= {"observation", "observations", "deterministic"}:
            return None
        det = data.get("deterministic", True)
        single = "observation" in data
        if type(det) is not bool or single == ("observations" in data):
            return None
        batch = [data["observation"]] if single else data["observations"]
        if type(batch) is not list or not all(_numbers(row) for row in batch):
            return None
        try:
            obs = check_batch(batch, obs_dim, state.settings.max_batch)
        except HTTPException:
            return None
        a = state.policies.get(ck_id, ck_path).act(obs, state.rng, deterministic=det)
        out = {"action": a[0].tolist()} if single else {"actions": a.tolist()}
        return json.dumps(out, separators=(",", ":"), allow_nan=False).encode()  # NaN: ValueError -> the route


ACT_ROUTE = next(r for r in router.routes if getattr(r, "endpoint", None) is act)  # /metrics labels by it
