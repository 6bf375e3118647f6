"""``create_app(settings)``: the FastAPI service. Heavy work never runs here: it is queued as job rows
for the worker process (``curripo worker``, started beside the API by ``curripo serve``)."""

from __future__ import annotations

import gc
import threading
import time
from collections import defaultdict
from contextlib import asynccontextmanager

import numpy as np
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlmodel import Session, col, select

from . import __version__
from .api.routes import health, policies, segments, users, work
from .db import make_engine, upgrade
from .jobs import enqueue
from .models import Job
from .pool_state import PoolInfo, PoolState
from .serving import PolicyCache
from .settings import Settings, get_settings
from .ui import routes as ui_routes
from .ui.scene import SceneRenderer


class Metrics:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.counts: dict = defaultdict(int)
        self.latency: dict = defaultdict(lambda: [0, 0.0])
        self.act_fast = 0  # /act answers given by ActFastPath (the rest of /act's count went through the route)

    def observe(self, route: str, method: str, code: int, seconds: float) -> None:
        with self.lock:
            self.counts[(route, method, code)] += 1
            lat = self.latency[(route, method)]
            lat[0] += 1
            lat[1] += seconds

    def observe_fast_act(self, route: str, seconds: float) -> None:
        with self.lock:
            self.act_fast += 1
        self.observe(route, "POST", 200, seconds)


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


class CurripoAPI(FastAPI):
    """FastAPI with the warm /act fast path as the outermost layer of its middleware stack."""

    def build_middleware_stack(self):
        return policies.ActFastPath(super().build_middleware_stack(), self)


def ensure_pool_job(engine, pool: PoolState) -> None:
    """On first start with no cached pool: queue its build (once)."""
    if pool.exists():
        return
    with Session(engine) as s:
        pending = s.exec(
            select(Job).where(Job.kind == "pool_build", col(Job.status).in_(("queued", "running")))
        ).first()
        if pending is None:
            enqueue(s, "pool_build", {})


def create_app(settings: Settings | None = None, migrate: bool = True) -> FastAPI:
    settings = settings or get_settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    if migrate:
        upgrade(settings.db_url)
    engine = make_engine(settings.db_url)
    token, created = settings.ensure_admin_token()
    pool = PoolState(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        ensure_pool_job(engine, pool)
        # everything imported and built so far lives as long as the process: keep it out of the
        # cyclic GC's generations, so a collection walks only what requests allocate (cuts /act's p99)
        gc.collect()
        gc.freeze()
        yield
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
    app.state.policies = PolicyCache(settings.policy_cache)
    app.state.token_cache = {}  # token hash -> user id (tokens never change; users are never deleted)
    app.state.assignment_cache = {}  # user id -> (expiry, checkpoint id, path, obs_dim); the worker may reassign
    app.state.rng = np.random.default_rng()
    app.state.metrics = Metrics()
    app.state.scenes = SceneRenderer(settings.artifacts / "scenes")  # the comparison page's pair recordings
    app.state.worker_status = lambda: getattr(app.state, "worker_proc_status", lambda: "external")()

    def pool_info(session: Session) -> PoolInfo:
        if pool.exists():
            return PoolInfo(True, 1.0, "ready")
        job = session.exec(select(Job).where(Job.kind == "pool_build").order_by(col(Job.id).desc())).first()
        if job is None:
            return PoolInfo(False, 0.0, "no build job yet")
        msg = job.message or job.status
        if job.status == "failed":
            msg = f"the pool build failed: {(job.error or '').splitlines()[0] if job.error else 'unknown'}"
        return PoolInfo(False, float(job.progress), msg)

    app.state.pool_info = pool_info

    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errs = [
            {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")} for e in exc.errors()
        ]
        return JSONResponse(status_code=422, content={"detail": errs})

    for r in (users.router, segments.router, work.router, policies.router, health.router, ui_routes.router):
        app.include_router(r)

    return app
