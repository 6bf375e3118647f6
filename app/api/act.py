"""``POST /users/{id}/act`` on warm caches: a pure-ASGI fast path in front of the app, and what it shares
with the route (``routes/policies.act``), which stays the reference for every other case.

Shared, so that both answer alike: the route's path (``ACT_PATH``), who may act (``deps.cached_caller``
and ``deps.self_only``, the functions the route's dependency calls), the cached assignment
(``cached_assignment``) and the check of the observations (``check_batch``).
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Iterable
from typing import Any

import msgspec
import numpy as np
from fastapi import HTTPException, status
from fastapi.security.utils import get_authorization_scheme_param
from sqlmodel import Session
from starlette.concurrency import run_in_threadpool
from uvicorn.protocols.http.flow_control import HIGH_WATER_LIMIT
from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol, RequestResponseCycle

from ..crud import assigned
from ..models import DB_INT_MAX, pk
from .deps import cached_caller, self_only, unprocessable

DECLINED = "curripo.act_declined"
"""Set in the scope of a request ``ActProtocol`` held and ``fast_answer`` declined: ``ActFastPath`` passes it to
the route at once instead of asking ``fast_answer`` the same question again (the same state, the same answer)."""
ACT_PATH = "/users/{user_id}/act"
"""The route's path template (its /metrics label too)."""
FLOAT_JSON_BYTES = 48
"""the most bytes one number of a valid /act body takes in its JSON: "-1.7976931348623157e+308," is 25, the rest
room for a client's indentation."""


def act_body_limit(max_batch: int, obs_dim: int, max_body_bytes: int) -> int:
    """The largest body a valid /act request can have: ``max_batch`` observations of ``obs_dim`` numbers (~0.8 MB
    for HalfCheetah's 17 at the default 1,024), within the service's ``max_body_bytes``. A body is parsed on the
    event loop before the route checks its token, so a larger one is refused (413) unread."""
    return min(max_body_bytes, max_batch * (obs_dim * FLOAT_JSON_BYTES + 8) + 1024)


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
    route, so every error answer comes from one place. Under ``serve`` most warm calls are answered a layer
    further out, by ``ActProtocol``; this one answers what that one does not hold (a large batch, a pipelined
    request) and every caller without uvicorn's httptools protocol (the test client)."""

    def __init__(self, app, fastapi_app):  # the inner stack, and the FastAPI app (its state)
        self.app, self.fa = app, fastapi_app

    async def __call__(self, scope, receive, send):
        if (
            scope["type"] != "http"
            or scope["method"] != "POST"
            or DECLINED in scope
            or _user_id(scope.get("path", "")) is None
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
            out = fast_answer(self.fa.state, scope["path"], scope["headers"], body)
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
        self.fa.state.metrics.observe_fast_act(time.perf_counter() - t0, "asgi")


class _Body(msgspec.Struct, forbid_unknown_fields=True):
    """An /act body as the fast path takes it: ``ActBody``'s fields with strict JSON types (floats or ints, never
    bools; no NaN or out-of-range number, which JSON cannot write); anything else goes to the route."""

    observation: list[float] | None = None
    observations: list[list[float]] | None = None
    deterministic: bool = True


_decode_body = msgspec.json.Decoder(_Body).decode
_encode = msgspec.json.Encoder().encode


def action_body(a: np.ndarray, single: bool) -> bytes:
    """/act's answer, the route's and the fast paths' alike: ``{"action": [...]}`` for one observation, else
    ``{"actions": [[...], ...]}``; a non-finite action is a ValueError (a 500 from the route, never a null)."""
    if single:
        row = a[0].tolist()
        if not all(map(math.isfinite, row)):  # a few floats: cheaper in Python than a numpy call
            raise ValueError("the policy produced a non-finite action")
        return _encode({"action": row})
    if not np.isfinite(a).all():
        raise ValueError("the policy produced a non-finite action")
    return _encode({"actions": a.tolist()})


def fast_answer(state: Any, path: str, headers: Iterable[tuple[bytes, bytes]], body: bytes | bytearray) -> bytes | None:
    """The answer to a warm, well-formed ``POST {path}`` with these headers and body, from memory alone (safe on
    the event loop), or None: let the route answer. Both fast paths (``ActFastPath``, ``ActProtocol``) call it."""
    user_id = _user_id(path)
    if user_id is None:
        return None
    auth = ctype = None
    for k, v in headers:  # the first of each, as Starlette's headers.get reads them
        if k == b"authorization" and auth is None:
            auth = v
        elif k == b"content-type" and ctype is None:
            ctype = v
    if auth is None or ctype is None:
        return None
    if ctype != b"application/json" and ctype.split(b";")[0].strip().lower() != b"application/json":
        return None
    if state.act_callers.get(auth) != user_id and not _may_act(state, auth, user_id):
        return None
    hit = cached_assignment(state, user_id)
    if hit is None:
        return None
    ck_id, _, obs_dim = hit
    try:
        data = _decode_body(body)
    except (msgspec.ValidationError, msgspec.DecodeError):
        return None
    one, many = data.observation, data.observations
    if (one is None) == (many is None):
        return None
    if one is not None:
        batch = [one]
        if len(one) != obs_dim:
            return None  # the route says so
    elif many is not None:
        batch = many
        if not 1 <= len(batch) <= state.settings.max_batch or any(len(o) != obs_dim for o in batch):
            return None  # the route says which rule it breaks
    pol = state.policies.peek(ck_id)
    if pol is None:  # not loaded: the route reads its file, in a worker thread
        return None
    a = pol.act(np.array(batch, dtype=np.float64), state.rng, deterministic=data.deterministic)
    return action_body(a, one is not None)


def _may_act(state: Any, auth: bytes, user_id: int) -> bool:
    """Whether this Authorization header lets its holder act for ``user_id``, by the route's own functions from
    memory (False: the route decides, and answers). A yes for a header written as ``Bearer <token>`` is kept in
    ``state.act_callers`` (header -> user id; tokens never change and users are never deleted, as the token
    cache), so the next call skips the parsing and the hash: one entry per user token, none for a bogus one."""
    # the bearer token as the route's HTTPBearer reads it (Starlette decodes headers as latin-1)
    scheme, token = get_authorization_scheme_param(auth.decode("latin-1"))
    if scheme.lower() != "bearer" or not token:
        return False
    caller = cached_caller(state, token)
    if caller is None:  # not known from memory: the route looks it up
        return False
    try:
        self_only(caller, user_id)  # who may act: the route's own rule
    except HTTPException:
        return False
    if auth == b"Bearer " + token.encode("latin-1"):
        state.act_callers[auth] = user_id
    return True


class ActProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with /act answered inside it: a ``POST /users/{id}/act`` is held back from the
    ASGI app until its body is in, then ``fast_answer`` is asked; its answer is written straight to the socket
    (the default headers, the status line and the connection rule as uvicorn writes them), with no ASGI task,
    no walk through the middleware and no await. Whatever it declines -- and every request it does not hold:
    another route, ``Expect: 100-continue``, a body without a Content-Length or over ``HOLD_LIMIT`` or the app's
    body limit, a client not reading, the concurrency limit -- starts the ASGI app as uvicorn would, body
    included, so ``ActFastPath`` or the route answers it. Built per app by ``act_protocol`` (it needs the app's
    state); ``serve`` and the live test server use it. What it saves is measured in docs/performance.md."""

    state: Any = None
    HOLD_LIMIT = HIGH_WATER_LIMIT
    """A Content-Length over this goes to the app at once (uvicorn pauses reading past it; the app's receive resumes
    it); a held body cannot pass its Content-Length, so a held request never pauses reading."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._held: tuple[RequestResponseCycle, Any, float] | None = None

    def _start_asgi_task(self, cycle: RequestResponseCycle, app: Any) -> None:
        scope = cycle.scope
        if (
            self._held is None
            and cycle.more_body
            and app is self.app
            and not cycle.waiting_for_100_continue
            and scope["method"] == "POST"
            and _user_id(scope["path"]) is not None
            and self._small(scope["headers"])
        ):
            self._held = (cycle, app, time.perf_counter())
            return
        super()._start_asgi_task(cycle, app)

    def _small(self, headers: Iterable[tuple[bytes, bytes]]) -> bool:  # (a method: the bench's ceiling has no app)
        """A Content-Length within the hold limit and the app's /act body limit: a body with none (chunked) or a
        larger one goes to the app at once, whose ``Guard`` refuses one over its limit before reading it."""
        for k, v in headers:
            if k == b"content-length":
                return v.isdigit() and int(v) <= min(self.HOLD_LIMIT, self.state.act_body_bytes)
        return False

    def _release(self) -> None:
        """The held request to the ASGI app, as uvicorn would have started it (its body so far in the cycle)."""
        held, self._held = self._held, None
        if held is not None:
            super()._start_asgi_task(held[0], held[1])

    def on_message_begin(self) -> None:
        # a request has begun: no keep-alive timeout while it is read and answered. uvicorn cancels its timer only
        # in data_received, and arms it when a response completes with nothing queued; a fast answer completes
        # inside the parser, so a pipelined request after it would otherwise run with the timer armed (and be cut
        # off at timeout_keep_alive; found in review, tested)
        self._unset_keepalive_if_required()
        super().on_message_begin()

    def on_message_complete(self) -> None:
        super().on_message_complete()
        held = self._held
        if held is None:
            return
        cycle, _, t0 = held
        if cycle is not self.cycle or self.flow.write_paused or self.transport.is_closing():
            return self._release()
        try:
            out = self.answer(cycle)
        except Exception:  # e.g. a checkpoint gone: the route answers it, with the app's error handling
            out = None
        if out is None:
            cycle.scope[DECLINED] = True  # type: ignore[literal-required]
            return self._release()
        self._held = None
        head = [STATUS_LINE[200]]
        for name, value in self.server_state.default_headers:
            head += [name, b": ", value, b"\r\n"]
        head.append(b"content-type: application/json\r\ncontent-length: %d\r\n" % len(out))
        if not cycle.keep_alive:
            head.append(b"connection: close\r\n")
        head += [b"\r\n", out]
        self.transport.write(b"".join(head))
        cycle.response_started = cycle.response_complete = True
        self.answered(time.perf_counter() - t0)
        if not cycle.keep_alive:
            self.transport.close()
        cycle.on_response()

    def answer(self, cycle: RequestResponseCycle) -> bytes | None:
        """The held request's answer, or None (the app answers)."""
        return fast_answer(self.state, cycle.scope["path"], cycle.scope["headers"], cycle.body)

    def answered(self, seconds: float) -> None:
        self.state.metrics.observe_fast_act(seconds, "protocol")

    def connection_lost(self, exc: Exception | None) -> None:
        self._held = None  # nothing to answer; uvicorn tidies the rest
        super().connection_lost(exc)

    def shutdown(self) -> None:
        # a held request becomes the task uvicorn would have made, so a graceful shutdown waits for it, or cancels it
        # with a 500 at its timeout, as for any other request (held, it had no task to wait for or cancel)
        self._release()
        super().shutdown()


def act_protocol(api: Any) -> type[ActProtocol]:
    """``ActProtocol`` bound to this app's state, for ``uvicorn.Config(http=...)``."""
    return type("ActProtocol", (ActProtocol,), {"state": api.state})
