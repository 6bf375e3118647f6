"""Liveness and readiness (the database, the pool, the workers), and Prometheus metrics.

``/health`` answers from a snapshot a background thread refreshes every ``health_refresh_s`` (so it is
at most a second old and costs a request no query); ``/health?deep=true`` checks everything now, and
more. ``status`` is ``degraded`` when the database fails, or when jobs wait and no worker lives (no
running job heartbeats, no embedded worker process is alive). ``/metrics`` needs the admin token
unless ``metrics_public`` is set."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import threading
import time
from datetime import UTC, datetime, timedelta

from fastapi import APIRouter, FastAPI, HTTPException, Request
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from sqlalchemy import case, func, text
from sqlmodel import Session, col, select
from starlette.concurrency import run_in_threadpool

from ...db import writes_blocked
from ...jobs import LANES
from ...models import Job, utcnow
from ...pool_state import PoolInfo
from ..deps import CredDep, SessionRoute, refusals, resolve_caller

SHORT_KINDS = [str(k) for k in LANES["short"] or ()]

log = logging.getLogger("curripo.health")
MAX_AGE_S = 1.0  # an older snapshot is not served: the request checks now instead

THREAD_NAME = "health-refresh"  # the monitor's thread: the tests tell its statements from a request's by it


class HealthMonitor:
    """The state /health answers from, checked by a background thread and kept as JSON bytes."""

    def __init__(self, app: FastAPI):
        self.app = app
        self._body: bytes | None = None
        self._at = float("-inf")
        self._deep_check: asyncio.Future[bytes] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def check(self, deep: bool = False) -> dict:
        st = self.app.state
        settings, sup = st.settings, st.workers
        t0 = time.perf_counter()
        counts = {"queued": 0, "running": 0, "stale": 0, "queued_general": 0}
        extra: dict = {}
        try:
            with Session(st.engine) as s:
                cutoff = utcnow() - timedelta(seconds=settings.stale_s)
                fresh = func.sum(case((col(Job.heartbeat_at) >= cutoff, 1), else_=0))
                general = func.sum(case((col(Job.kind).in_(SHORT_KINDS), 0), else_=1))  # no short worker runs
                rows = s.exec(
                    select(Job.status, func.count(), fresh, general)
                    .where(col(Job.status).in_(("queued", "running")))
                    .group_by(Job.status)
                ).all()
                for status, n, n_fresh, n_general in rows:
                    if status == "queued":
                        counts["queued"], counts["queued_general"] = int(n), int(n_general or 0)
                    else:
                        counts["running"], counts["stale"] = int(n_fresh or 0), int(n) - int(n_fresh or 0)
                info = st.pool.info(s)
                if deep:
                    s.exec(select(text("1"))).one()
                    extra["db_latency_ms"] = round(1000 * (time.perf_counter() - t0), 3)
                    extra["jobs"] = dict(s.exec(select(Job.status, func.count()).group_by(Job.status)).all())
                    oldest = s.exec(select(func.min(Job.created_at)).where(Job.status == "queued")).one()
                    extra["oldest_queued_s"] = None if oldest is None else round(_age_s(oldest), 3)
            blocked = writes_blocked(st.engine) if deep else None  # reads answer while writes wait on a lock
            db = "ok" if blocked is None else f"error: {blocked}"
        except Exception as e:  # reported, not raised: health must answer
            db = f"error: {type(e).__name__}"
            info = PoolInfo(st.pool.get() is not None, 0.0, "unknown: the database did not answer")
        if deep:
            art = settings.artifacts
            extra["artifacts_writable"] = os.access(art if art.exists() else settings.data_dir, os.W_OK)
        alive = sup.alive() if sup is not None else 0
        live = counts["running"] > 0 or alive > 0
        waiting = counts["queued"] + counts["stale"]
        problems = []
        if db != "ok":
            problems.append(f"the database: {db}")
        if waiting and not live:
            problems.append(f"{waiting} job(s) waiting and no live worker")
        elif counts["queued_general"] and sup is not None and sup.slots("any") and not sup.alive("any"):
            problems.append(
                f"{counts['queued_general']} job(s) waiting for a general worker and none lives "
                "(the short lane runs reward-model training only)"
            )
        return {
            "status": "degraded" if problems else "ok",
            "problems": problems,
            "version": self.app.version,
            "db": db,
            "pool": {"ready": info.ready, "progress": info.progress, "message": info.message},
            "worker": {
                "embedded": "external" if sup is None else sup.status(),
                "embedded_pids": [] if sup is None else sup.pids(),
                "embedded_alive": {} if sup is None else {lane: sup.alive(lane) for lane in LANES},
                "restarts": 0 if sup is None else sup.restarts,
                "live": live,
                "running_jobs": counts["running"],
                "stale_jobs": counts["stale"],
                "queued_jobs": counts["queued"],
            },
            "checked_at": utcnow().isoformat(),
            **extra,
        }

    def refresh(self, deep: bool = False) -> bytes:
        """Check now; the plain check also becomes the snapshot that requests are answered from."""
        at = time.monotonic()
        body = json.dumps({**self.check(deep), **({"deep": True} if deep else {})}).encode()
        if not deep:
            self._body, self._at = body, at
        return body

    async def deep(self) -> bytes:
        """A deep check's answer: the check in flight if there is one, else a new one. On the event loop, so the
        check is shared without a lock: however many (unauthenticated) deep requests come at once, one check runs
        at a time (one connection trying the write lock), and the waiting ones hold no worker thread."""
        if self._deep_check is None or self._deep_check.done():
            self._deep_check = asyncio.ensure_future(run_in_threadpool(self.refresh, True))
        return await asyncio.shield(self._deep_check)  # one client gone does not cancel the others' check

    def cached(self) -> bytes | None:
        """The snapshot, or None if it is older than MAX_AGE_S (never taken, or the refresher lags)."""
        return self._body if time.monotonic() - self._at <= MAX_AGE_S else None

    def start(self) -> None:
        self.refresh()
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._loop, name=THREAD_NAME, daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
            self._thread = None

    def _loop(self) -> None:
        while not self._stop.wait(self.app.state.settings.health_refresh_s):
            try:
                self.refresh()
            except Exception:  # the next round tries again; a request meanwhile checks for itself
                log.exception("refreshing the health snapshot failed")


def _age_s(dt: datetime) -> float:
    """Seconds since ``dt`` (SQLite hands back naive datetimes; they were written in UTC)."""
    return (utcnow() - (dt if dt.tzinfo is not None else dt.replace(tzinfo=UTC))).total_seconds()


class ServiceCollector:
    """Read at scrape time: jobs by status (one query) and the embedded workers."""

    def __init__(self, app: FastAPI):
        self.app = app

    def describe(self):  # no scrape at registration
        return []

    def collect(self):
        st = self.app.state
        jobs = GaugeMetricFamily("curripo_jobs", "Jobs by status", labels=["status"])
        with Session(st.engine) as s:
            for status, n in s.exec(select(Job.status, func.count()).group_by(Job.status)).all():
                jobs.add_metric([status], n)
        yield jobs
        sup = st.workers
        yield GaugeMetricFamily(
            "curripo_workers_alive", "Embedded worker processes alive", value=0 if sup is None else sup.alive()
        )
        yield CounterMetricFamily(
            "curripo_worker_restarts",
            "Embedded workers restarted after dying",
            value=0 if sup is None else sup.restarts,
        )


router = APIRouter(tags=["health"], route_class=SessionRoute)


@router.get("/health", response_model=dict)
async def health(request: Request, deep: bool = False) -> Response:
    """Liveness and readiness from the background snapshot (at most 1 s old; no query per request);
    ``deep=true``: everything checked now (deep requests that come together share one check), plus the
    database's latency, jobs by status, the oldest queued job's age and whether the artifact directory is
    writable. Always 200 while the API answers: ``status`` says ok or degraded, and ``problems`` why."""
    mon = request.app.state.health
    if deep:
        return Response(await mon.deep(), media_type="application/json")
    body = mon.cached()
    if body is None:
        body = await run_in_threadpool(mon.refresh)
    return Response(body, media_type="application/json")


@router.get("/metrics", response_class=Response, responses=refusals(401, 403))
async def metrics(request: Request, cred: CredDep) -> Response:
    """Prometheus text: requests and latency histograms by route, jobs by status, workers. The admin
    token is needed unless the service is configured with ``CURRIPO_METRICS_PUBLIC=true``. Async so that the
    fast path's tally is folded in on the event loop that writes it; the lookups and the text in a thread."""
    st = request.app.state
    if not st.settings.metrics_public and not (await run_in_threadpool(resolve_caller, request, cred)).admin:
        raise HTTPException(403, "/metrics needs the admin token (or CURRIPO_METRICS_PUBLIC=true)")
    st.metrics.flush_fast()
    return Response(await run_in_threadpool(generate_latest, st.metrics.registry), media_type=CONTENT_TYPE_LATEST)
