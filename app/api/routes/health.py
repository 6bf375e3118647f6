"""Liveness, readiness of the pool and the worker, and Prometheus metrics."""

from __future__ import annotations

from datetime import timedelta

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse
from sqlalchemy import func, text
from sqlmodel import col, select

from ...jobs import STALE_S
from ...models import Job, utcnow
from ..deps import SessionDep

router = APIRouter(tags=["health"])


@router.get("/health")
def health(request: Request, session: SessionDep) -> dict:
    try:
        session.exec(select(text("1"))).one()
        db = "ok"
    except Exception as e:  # reported, not raised: health must answer
        db = f"error: {type(e).__name__}"
    info = request.app.state.pool_info(session)
    cutoff = utcnow() - timedelta(seconds=STALE_S)
    running = session.exec(
        select(func.count()).select_from(Job).where(Job.status == "running", col(Job.heartbeat_at) >= cutoff)
    ).one()
    queued = session.exec(select(func.count()).select_from(Job).where(Job.status == "queued")).one()
    worker = request.app.state.worker_status()
    return {
        "status": "ok" if db == "ok" else "degraded",
        "version": request.app.version,
        "db": db,
        "pool": {"ready": info.ready, "progress": info.progress, "message": info.message},
        "worker": {"embedded": worker, "running_jobs": running, "queued_jobs": queued},
    }


@router.get("/metrics", response_class=PlainTextResponse)
def metrics(request: Request, session: SessionDep) -> str:
    m = request.app.state.metrics
    lines = ["# HELP curripo_requests_total HTTP requests by route and status", "# TYPE curripo_requests_total counter"]
    for (route, method, code), n in sorted(m.counts.items()):
        lines.append(f'curripo_requests_total{{route="{route}",method="{method}",status="{code}"}} {n}')
    lines += ["# HELP curripo_request_seconds HTTP request latency", "# TYPE curripo_request_seconds summary"]
    for (route, method), (n, total) in sorted(m.latency.items()):
        lines.append(f'curripo_request_seconds_count{{route="{route}",method="{method}"}} {n}')
        lines.append(f'curripo_request_seconds_sum{{route="{route}",method="{method}"}} {total:.6f}')
    lines += [
        "# HELP curripo_act_fast_path_total /act answers given by the ASGI fast path (warm caches)",
        "# TYPE curripo_act_fast_path_total counter",
        f"curripo_act_fast_path_total {m.act_fast}",
    ]
    lines += ["# HELP curripo_jobs Jobs by status", "# TYPE curripo_jobs gauge"]
    for status, n in session.exec(select(Job.status, func.count()).group_by(Job.status)).all():
        lines.append(f'curripo_jobs{{status="{status}"}} {n}')
    return "\n".join(lines) + "\n"
