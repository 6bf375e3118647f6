"""``POST /users/{id}/act`` on warm caches: a pure-ASGI fast path in front of the app, and what it shares
with the route (``routes/policies.act``), which stays the reference for every other case.

Shared, so that both answer alike: the route's path (``ACT_PATH``), who may act (``deps.cached_caller``
and ``deps.self_only``, the functions the route's dependency calls), the cached assignment
(``cached_assignment``) and the check of the observations (``check_batch``).
"""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any

import numpy as np
from fastapi import HTTPException, status
from fastapi.security.utils import get_authorization_scheme_param
from sqlmodel import Session
from starlette.concurrency import run_in_threadpool

from ..crud import assigned
from ..models import DB_INT_MAX, pk
from .deps import cached_caller, self_only, unprocessable

ACT_PATH = "/users/{user_id}/act"
"""The route's path template (its /metrics label too)."""
ASSIGNMENT_TTL_S = 2.0
"""How long a user's cached assignment is trusted (a finishing traversal in the worker process may reassign)."""
ASSIGNMENT_STALE_S = 10.0
"""How long past its TTL a cached assignment still answers while one read of it runs in the background (a user
acting without pause never waits on the database); later, the request reads it itself."""


def read_assignment(state: Any, user_id: int) -> tuple[int, str, int]:
    """(checkpoint id, stored name, obs_dim) of the user's assignment from the database, remembered for
    ``ASSIGNMENT_TTL_S``. Blocking: a worker thread, with a session of its own. 404 if the user has none."""
    with Session(state.engine) as session:
        _, ck = assigned(session, user_id)
    remember_assignment(state, user_id, pk(ck), ck.path, ck.obs_dim)
    return pk(ck), ck.path, ck.obs_dim


def cached_assignment(state: Any, user_id: int) -> tuple[int, str, int] | None:
    """(checkpoint id, stored name, obs_dim) of the user's assignment from the cache while it is fresh; past its
    TTL, for ``ASSIGNMENT_STALE_S`` more, the cached one while a single read of it runs in a worker thread (on
    the running event loop: request handlers only); else None (the caller reads it)."""
    hit = state.assignment_cache.get(user_id)
    if hit is None:
        return None
    now = time.monotonic()
    if hit[0] <= now:
        if hit[0] + ASSIGNMENT_STALE_S <= now:
            return None
        _refresh(state, user_id)
    return hit[1], hit[2], hit[3]


def _refresh(state: Any, user_id: int) -> None:
    """One background read of the user's assignment at a time; if it fails (the user lost it, the database is
    away) the cached one is dropped, so the next request asks the route, which answers why."""
    busy = state.assignment_refresh
    if user_id in busy:
        return

    async def run() -> None:
        try:
            await run_in_threadpool(read_assignment, state, user_id)
        except Exception:
            state.assignment_cache.pop(user_id, None)
        finally:
            busy.pop(user_id, None)

    busy[user_id] = asyncio.get_running_loop().create_task(run())  # kept here until it ends (tasks are weak)


def remember_assignment(state: Any, user_id: int, checkpoint_id: int, path: str, obs_dim: int) -> None:
    state.assignment_cache[user_id] = (time.monotonic() + ASSIGNMENT_TTL_S, checkpoint_id, path, obs_dim)


def check_batch(batch: list, obs_dim: int, limit: int, single: bool = False) -> np.ndarray:
    """The observations (``single``: the one ``observation``) as a float64 array, or the 4xx that says
    what is wrong with them."""

    def loc(i: int) -> tuple[str | int, ...]:
        return ("body", "observation") if single else ("body", "observations", i)

    if not batch:
        raise unprocessable("observations is empty", "body", "observations")
    if len(batch) > limit:
        raise HTTPException(
            status.HTTP_413_CONTENT_TOO_LARGE, f"at most {limit} observations per request, got {len(batch)}"
        )
    bad_len = next((i for i, o in enumerate(batch) if len(o) != obs_dim), None)
    if bad_len is not None:
        raise unprocessable(
            f"observation {bad_len} has {len(batch[bad_len])} entries, this policy takes {obs_dim}", *loc(bad_len)
        )
    obs = np.asarray(batch, dtype=np.float64)
    finite = np.isfinite(obs).all(axis=1)
    if not finite.all():
        bad = int(np.argmin(finite))
        raise unprocessable(f"observation {bad} holds NaN or infinity", *loc(bad))
    return obs


def _numbers(row) -> bool:
    """A JSON array of numbers, as ActBody's strict ``list[float]`` takes it (ints yes, bools no)."""
    return type(row) is list and all(type(x) is float or type(x) is int for x in row)


def _user_id(path: str) -> int | None:
    """The id in ``/users/{id}/act`` when it is one the route's ``DbId`` path parameter takes as written
    (ASCII digits, in range), else None (the route then answers, 404 or 422)."""
    if not (path.startswith("/users/") and path.endswith("/act")):
        return None
    uid = path[len("/users/") : -len("/act")]
    if not (uid.isascii() and uid.isdigit() and len(uid) <= 10):
        return None
    user_id = int(uid)
    return user_id if 1 <= user_id <= DB_INT_MAX else None


class ActFastPath:
    """Pure-ASGI answer to the warm, well-formed ``POST /users/{id}/act``, outermost, in front of
    Starlette's middleware and FastAPI's routing, dependency solving and body model (measured: those
    cost ~0.5 ms a request on this machine, 10x the inference); it counts its answers in /metrics.
    It answers only when every check passes on cached state: a JSON body of exactly ``observation`` or
    ``observations`` (+ optional bool ``deterministic``), a bearer token the route's own functions accept
    for this very user from memory, an unexpired cached assignment, its policy loaded. Anything else --
    a cold cache, a bad token, a malformed body, a wrong length, NaN -- is handed, body replayed, to the
    route, so every error answer comes from one place."""

    def __init__(self, app, fastapi_app):  # the inner stack, and the FastAPI app (its state)
        self.app, self.fa = app, fastapi_app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] != "POST" or _user_id(scope.get("path", "")) is None:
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
        self.fa.state.metrics.observe_fast_act(ACT_PATH, time.perf_counter() - t0)

    def _answer(self, scope, body: bytes) -> bytes | None:
        """The response body, or None: let the route answer."""
        user_id = _user_id(scope["path"])
        if user_id is None:
            return None
        auth = ctype = None
        for k, v in scope["headers"]:  # the first of each, as Starlette's headers.get reads them
            if k == b"authorization" and auth is None:
                auth = v
            elif k == b"content-type" and ctype is None:
                ctype = v
        if auth is None or ctype is None or ctype.split(b";")[0].strip().lower() != b"application/json":
            return None
        # the bearer token as the route's HTTPBearer reads it (Starlette decodes headers as latin-1)
        scheme, token = get_authorization_scheme_param(auth.decode("latin-1"))
        if scheme.lower() != "bearer" or not token:
            return None
        state = self.fa.state
        caller = cached_caller(state, token)
        if caller is None:  # not known from memory: the route looks it up
            return None
        try:
            self_only(caller, user_id)  # who may act: the route's own rule
        except HTTPException:
            return None
        hit = cached_assignment(state, user_id)
        if hit is None:
            return None
        ck_id, _, obs_dim = hit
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
            obs = check_batch(batch, obs_dim, state.settings.max_batch, single)
        except HTTPException:
            return None
        pol = state.policies.peek(ck_id)
        if pol is None:  # not loaded: the route reads its file, in a worker thread
            return None
        a = pol.act(obs, state.rng, deterministic=det)
        out = {"action": a[0].tolist()} if single else {"actions": a.tolist()}
        return json.dumps(out, separators=(",", ":"), allow_nan=False).encode()  # NaN: ValueError -> the route
