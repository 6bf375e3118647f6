"""``create_app(settings)``: the FastAPI service. Heavy work never runs here: it is queued as job rows
for the worker process (``curripo worker``, started beside the API by ``curripo serve``)."""

from __future__ import annotations

import gc
import json
import logging
import math
import re
import time
from bisect import bisect_left
from contextlib import asynccontextmanager
from typing import Any

import numpy as np
from fastapi import FastAPI, HTTPException, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from prometheus_client import CollectorRegistry, Counter, Histogram
from sqlalchemy import exc as sa_exc
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from curripo_core.tasks import get_task
from curripo_core.vecenv import observation_dim

from . import __version__
from .api.act import ACT_PATH, ActFastPath, act_body_limit
from .api.routes import health, policies, segments, users, work
from .db import db_unavailable, make_engine, upgrade
from .pool_state import PoolState
from .segment_source import SegmentSource
from .serving import PolicyCache
from .settings import Settings, get_settings
from .store import fetch
from .ui import routes as ui_routes
from .ui.scene import SceneRenderer

log = logging.getLogger("curripo.api")


class Metrics:
    """Prometheus metrics of one app (its own registry: tests build many apps in one process): requests
    by route template, method and status; latency histograms by route and method; /act fast-path
    answers. ``/metrics`` adds the jobs by status and the embedded workers (``health.ServiceCollector``)."""

    BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "curripo_requests",
            "HTTP requests by route and status",
            ["route", "method", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "curripo_request_seconds",
            "HTTP request latency by route",
            ["route", "method"],
            buckets=self.BUCKETS,
            registry=self.registry,
        )
        self.fast = Counter(
            "curripo_act_fast_path", "/act answers given by the fast paths (warm caches)", registry=self.registry
        )
        self.act_fast = 0  # the same count, as a plain number for tests
        self.act_fast_by = {"protocol": 0, "asgi": 0}  # ... by the layer that answered (act.ActProtocol, ActFastPath)
        self._fast_bounds = [*self.BUCKETS, math.inf]  # the histogram's buckets, +Inf last, as it keeps them
        self._fast_counts, self._fast_sum = [0] * len(self._fast_bounds), 0.0
        self._children: dict[tuple[str, str, int], tuple[Any, Any]] = {}  # label lookups cached per key

    def _child(self, route: str, method: str, code: int) -> tuple[Any, Any]:
        key = (route, method, code)
        ch = self._children.get(key)
        if ch is None:
            ch = self._children[key] = (
                self.requests.labels(route, method, str(code)),
                self.latency.labels(route, method),
            )
        return ch

    def observe(self, route: str, method: str, code: int, seconds: float) -> None:
        ch = self._child(route, method, code)
        ch[0].inc()
        ch[1].observe(seconds)

    def observe_fast_act(self, seconds: float, layer: str) -> None:
        """A fast-path /act answer (on the event loop): tallied in plain numbers, folded into the Prometheus
        series by ``flush_fast`` before each scrape (measured: the series' own locked updates cost ~12 us of an
        answer's ~170 under load, docs/performance.md)."""
        self.act_fast += 1
        self.act_fast_by[layer] += 1
        self._fast_counts[bisect_left(self._fast_bounds, seconds)] += 1
        self._fast_sum += seconds

    def flush_fast(self) -> None:
        """Fold the fast path's tally into the request counter, the latency histogram and the fast-path counter,
        as ``observe`` would have put each answer there. On the event loop (where the tally is written)."""
        counts, total = self._fast_counts, self._fast_sum
        n = sum(counts)
        if n == 0:
            return
        self._fast_counts, self._fast_sum = [0] * len(self._fast_bounds), 0.0
        requests, latency = self._child(ACT_PATH, "POST", 200)
        requests.inc(n)
        self.fast.inc(n)
        # Histogram has no public "observe many": its sum and per-bucket values, as Histogram.observe fills them
        # (the bucket of the first bound >= the value; tested against observe itself)
        latency._sum.inc(total)
        for bucket, k in zip(latency._buckets, counts, strict=True):
            if k:
                bucket.inc(k)


class MetricsMiddleware:
    """Pure ASGI (no BaseHTTPMiddleware round trip): request counts and latency by route template."""

    def __init__(self, app, metrics: Metrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        code = 500

        async def send_wrapper(message):
            nonlocal code
            if message["type"] == "http.response.start":
                code = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            self.metrics.observe(getattr(route, "path", "unmatched"), scope["method"], code, time.perf_counter() - t0)


class BodyTooLarge(HTTPException):
    """Raised by ``Guard``'s receive once a streamed body passes the limit. An HTTPException, so a route
    reading its body answers it with the app's own 413; anything else reading (the /act fast path)
    lets it reach ``Guard``, which answers it."""

    def __init__(self, limit: int):
        super().__init__(413, f"request body over {limit} bytes", headers={"Connection": "close"})


def _json_response(status: int, detail: str, close: bool = False) -> list[dict]:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if close:
        headers.append((b"connection", b"close"))
    return [
        {"type": "http.response.start", "status": status, "headers": headers},
        {"type": "http.response.body", "body": body},
    ]


class Guard:
    """The outermost ASGI layer.

    * Bodies over ``max_body_bytes`` answer 413 before they are parsed: from the Content-Length header
      before a byte of the body is read, and for a body without one (chunked) as soon as the bytes
      received pass the limit, without waiting for the rest.
    * An exception that escapes the app after its answer was sent (Starlette's ServerErrorMiddleware
      sends the 500, JSON by the app's handler, then re-raises it for the server to log) is logged here
      and ends here: uvicorn closes the connection on any exception the app raises, so without this a
      500 drops the client's keep-alive connection. One raised before any answer gets a JSON 500.
    * A route whose valid bodies are small (``tight``: its path's pattern -> its limit) is held to that, below
      ``max_body_bytes``: a body is parsed (json.loads, on the event loop) before the route's token is checked,
      so a client with no valid token could keep the loop busy for ~0.1 s a request with 4 MB bodies."""

    def __init__(self, app, max_body_bytes: int, tight: dict[str, int] | None = None):
        self.app, self.max = app, max_body_bytes
        self.tight = [(re.compile(p), min(n, max_body_bytes)) for p, n in (tight or {}).items()]

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = next((n for p, n in self.tight if p.fullmatch(scope["path"])), self.max)
        length = None
        for k, v in scope["headers"]:
            if k == b"content-length":
                length = v
                break
        if length is not None:
            try:
                too_big = int(length) > limit
            except ValueError:  # uvicorn refuses a malformed Content-Length before the app sees it
                too_big = False
            if too_big:
                for m in _json_response(413, f"request body over {limit} bytes", close=True):
                    await send(m)
                return
            inner_receive = receive  # the server stops at Content-Length: nothing more to count
        else:
            seen = 0

            async def inner_receive():
                nonlocal seen
                msg = await receive()
                if msg["type"] == "http.request":
                    seen += len(msg.get("body", b""))
                    if seen > limit:
                        raise BodyTooLarge(limit)
                return msg

        started = done = False

        async def inner_send(msg):
            nonlocal started, done
            if msg["type"] == "http.response.start":
                started = True
            elif msg["type"] == "http.response.body" and not msg.get("more_body", False):
                done = True
            await send(msg)

        try:
            await self.app(scope, inner_receive, inner_send)
        except BodyTooLarge as e:
            if started:
                raise
            for m in _json_response(413, str(e.detail), close=True):
                await send(m)
        except Exception as e:
            log.error("%s %s raised %s", scope.get("method"), scope.get("path"), type(e).__name__, exc_info=e)
            if done:  # answered (500) already: the connection goes on
                return
            if started:  # half an answer: only closing the connection can tell the client
                raise
            for m in _json_response(500, "internal server error"):
                await send(m)


ROUTERS = (users.router, segments.router, work.router, policies.router, health.router, ui_routes.router)
"""Every router of the service, in the order they are included."""
DB_RETRY_AFTER_S = 2
"""``Retry-After`` of the 503 answered while the database is away."""


HTTP_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def allowed_methods(app, scope) -> list[str]:
    """Every method some route serves at this path (a 405's ``Allow``): each asked of the router's
    routes as the request itself is (``Route.matches``; FastAPI nests included routers)."""
    return [
        m for m in HTTP_METHODS if any(r.matches({**scope, "method": m})[0] == Match.FULL for r in app.router.routes)
    ]


def task_openapi(app: FastAPI) -> dict:
    """The OpenAPI document with the bounds that depend on the service's task stated too, so that a
    client generated from it refuses what the service refuses: a scripted profile's ``target`` and
    ``eta`` have one entry per feature, an observation the policy's length, a batch at most
    ``max_batch`` observations."""
    if not getattr(app.state, "openapi_task_bounds", False):
        doc = FastAPI.openapi(app)  # FastAPI's own document (its servers, tags, ...), cached on the app
        comps = doc["components"]["schemas"]
        f, d = app.state.task_shape
        for name in ("target", "eta"):
            comps["ScriptedProfile"]["properties"][name].update(minItems=f, maxItems=f)
        obs = {"type": "array", "items": {"type": "number"}, "minItems": d, "maxItems": d}
        act = comps["ActBody"]["properties"]
        act["observation"] = {**obs, "title": "Observation"}
        batch = app.state.settings.max_batch
        act["observations"] = {"type": "array", "items": obs, "minItems": 1, "maxItems": batch, "title": "Observations"}
        app.state.openapi_task_bounds = True
    return FastAPI.openapi(app)  # the cached, patched document


class CurripoAPI(FastAPI):
    """FastAPI with ``Guard`` (body limit, errors) and the warm /act fast path as the outermost layers."""

    def build_middleware_stack(self):
        inner = ActFastPath(super().build_middleware_stack(), self)
        st = self.state.settings
        return Guard(inner, st.max_body_bytes, tight_body_limits(self.state))


LABEL_SESSION_BODY_BYTES = 4096
"""POST /label/session's body: one link code (SessionBody), unauthenticated by nature."""


def tight_body_limits(state: Any) -> dict[str, int]:
    """Guard's limits of the routes whose valid bodies are small: /act's (``state.act_body_bytes``,
    api.act.act_body_limit), the label page's session exchange."""
    return {ACT_PATH.replace("{user_id}", "[^/]+"): state.act_body_bytes, "/label/session": LABEL_SESSION_BODY_BYTES}


def server_config(app: Any, host: str, port: int, http: Any = None, **extra: Any) -> Any:
    """The uvicorn settings ``serve`` runs the app under (and the tests' live server and the bench's peers):
    httptools with /act answered inside the protocol (``ActProtocol``, unless ``http`` names another), uvloop, no
    access log, no proxy-header rewriting (nothing here reads the client address, and it costs every request);
    ``extra`` overrides any of them or adds others (the tests' timeouts, the bench's ``lifespan="off"``)."""
    import uvicorn

    from .api.act import act_protocol

    settings = dict(loop="uvloop", log_level="warning", access_log=False, proxy_headers=False)
    return uvicorn.Config(
        app, host=host, port=port, http=act_protocol(app) if http is None else http, **{**settings, **extra}
    )


def create_app(settings: Settings | None = None, migrate: bool = True) -> FastAPI:
    settings = settings or get_settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    if migrate:
        upgrade(settings.db_url)
    engine = make_engine(settings.db_url)
    token, created = settings.ensure_admin_token()
    pool = PoolState(settings, engine)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        pool.ensure_build_job(engine)
        if app.state.workers is not None:  # serve's supervised workers (serve sets them)
            await run_in_threadpool(app.state.workers.start)
        app.state.health.start()
        # everything imported and built so far lives as long as the process: keep it out of the
        # cyclic GC's generations, so a collection walks only what requests allocate (cuts /act's p99)
        gc.collect()
        gc.freeze()
        yield
        app.state.health.stop()
        if app.state.workers is not None:
            await run_in_threadpool(app.state.workers.stop)
        app.state.scenes.close()
        engine.dispose()

    app = CurripoAPI(
        title="curripo",
        version=__version__,
        lifespan=lifespan,
        description="Per-user policies from pairwise preferences (CurriPO).",
    )
    app.state.settings, app.state.engine, app.state.pool = settings, engine, pool
    app.state.admin_token, app.state.admin_token_created = token, created
    app.state.policies = PolicyCache(settings.policy_cache, lambda stored: fetch(engine, settings, stored))
    app.state.token_cache = {}  # token hash -> user id (tokens never change; users are never deleted)
    app.state.act_callers = {}  # "Bearer <token>" as sent -> user id, the /act fast paths' (act._may_act)
    app.state.assignment_cache = {}  # user id -> (expiry, checkpoint id, path, obs_dim); the worker may reassign
    app.state.assignment_refresh = {}  # user id -> the task reading its assignment again (act.cached_assignment)
    app.state.rng = np.random.default_rng()
    app.state.metrics = Metrics()
    app.state.scenes = SceneRenderer(settings.artifacts / "scenes", engine, settings)  # pair recordings, stored
    app.state.segments = SegmentSource(settings, pool, engine)  # a segment's arrays: the pool's, or a stored probe's
    app.state.workers = None  # a WorkerSupervisor under `curripo serve`; None: workers run elsewhere
    app.state.pool_info = pool.info  # the name the routes know
    app.state.health = health.HealthMonitor(app)
    app.state.metrics.registry.register(health.ServiceCollector(app))

    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)
    # the task's shape, read once here (loading the MuJoCo model is blocking: never on the event loop)
    task = get_task(settings.task)
    app.state.task_shape = (task.n_features, observation_dim(task))
    app.state.act_body_bytes = act_body_limit(settings.max_batch, app.state.task_shape[1], settings.max_body_bytes)
    app.openapi = lambda: task_openapi(app)  # type: ignore[method-assign]

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        # ServerErrorMiddleware sends this, then re-raises exc; Guard logs it and keeps the connection
        return JSONResponse(status_code=500, content={"detail": "internal server error"})

    @app.exception_handler(sa_exc.OperationalError)
    @app.exception_handler(sa_exc.InterfaceError)
    @app.exception_handler(sa_exc.TimeoutError)
    async def _db_away(request: Request, exc: Exception):
        if not db_unavailable(exc):  # e.g. "no such table": a defect, answered as every other one
            log.error("%s %s raised %s", request.method, request.url.path, type(exc).__name__, exc_info=exc)
            return JSONResponse(status_code=500, content={"detail": "internal server error"})
        log.warning("%s %s: the database is unavailable (%s)", request.method, request.url.path, type(exc).__name__)
        return JSONResponse(
            status_code=503,
            content={"detail": "the database is unavailable for the moment; try again shortly"},
            headers={"Retry-After": str(DB_RETRY_AFTER_S)},
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        if exc.status_code == 405:  # Starlette names only the first route of the path: name them all
            exc.headers = {**(exc.headers or {}), "Allow": ", ".join(allowed_methods(request.app, request.scope))}
        return await http_exception_handler(request, exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errs = [
            {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")} for e in exc.errors()
        ]
        return JSONResponse(status_code=422, content={"detail": errs})

    for r in ROUTERS:
        app.include_router(r)

    return app
