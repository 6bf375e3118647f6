"""``curripo bench serve``: the service on loopback with a real assigned checkpoint, driven by 32
concurrent keep-alive connections on ``POST /users/{id}/act`` and, in the same run, on ``GET /health``
(its peer: the cheapest authenticated-free route, same server, same client). Prints requests/s,
p50 and p99 of both, their ratio, and the batched /act throughput in actions/s.

The load generator is a raw HTTP/1.1 client on asyncio streams over uvloop (no client library in the
loop), one process, so the numbers include its cost on the same 2 cores; both endpoints pay it alike.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from types import SimpleNamespace

import httpx
import numpy as np
import uvloop


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _load(port: int, request: bytes, concurrency: int, seconds: float) -> tuple[list[float], int]:
    latencies: list[float] = []
    errors = 0
    stop = time.perf_counter() + seconds

    async def conn() -> None:
        nonlocal errors
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        try:
            while time.perf_counter() < stop:
                t0 = time.perf_counter()
                writer.write(request)
                await writer.drain()
                head = await reader.readuntil(b"\r\n\r\n")
                length = 0
                for line in head.split(b"\r\n"):
                    if line.lower().startswith(b"content-length:"):
                        length = int(line.split(b":")[1])
                await reader.readexactly(length)
                latencies.append(time.perf_counter() - t0)
                if not head.startswith(b"HTTP/1.1 200"):
                    errors += 1
        finally:
            writer.close()

    await asyncio.gather(*(conn() for _ in range(concurrency)))
    return latencies, errors


def _request(method: str, path: str, token: str | None = None, body: dict | None = None) -> bytes:
    data = json.dumps(body).encode() if body is not None else b""
    lines = [f"{method} {path} HTTP/1.1", "Host: 127.0.0.1", "Connection: keep-alive"]
    if token:
        lines.append(f"Authorization: Bearer {token}")
    if body is not None:
        lines += ["Content-Type: application/json", f"Content-Length: {len(data)}"]
    return ("\r\n".join(lines) + "\r\n\r\n").encode() + data


def _summary(lat: list[float], errors: int, seconds: float) -> dict:
    a = np.asarray(lat) * 1000
    return {
        "rps": len(a) / seconds,
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "requests": int(len(a)),
        "errors": int(errors),
    }


TINY_TRAVERSAL = {"stage_steps": 2048, "budget_steps": 2048, "c_lo": 0.0, "probe_episodes": 1, "probe_steps": 50}
"""One stage from pi_0: seconds, and enough for a real assigned checkpoint."""


@contextmanager
def served_service(env: dict[str, str] | None = None, log=print) -> Iterator[SimpleNamespace]:
    """``curripo serve`` (API and its worker, tiny pool) in a process group of its own, in a temporary
    data directory, with one labelled user trained and served a real checkpoint (a tiny traversal):
    SimpleNamespace(url, port, admin, user_id, token, obs_dim). ``env`` adds settings (e.g. the
    database URL). Stopped, the whole group, on exit."""
    with tempfile.TemporaryDirectory() as tmp:
        port, admin = _free_port(), "bench-admin-token"
        full = dict(
            os.environ,
            CURRIPO_DATA_DIR=tmp,
            CURRIPO_POOL_PROFILE="tiny",
            CURRIPO_ADMIN_TOKEN=admin,
            CURRIPO_PORT=str(port),
            **(env or {}),
        )
        proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve"],
            env=full,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        try:
            url = f"http://127.0.0.1:{port}"
            c = httpx.Client(base_url=url, timeout=60)
            h = {"Authorization": f"Bearer {admin}"}
            for _ in range(300):
                try:
                    if c.get("/health").json()["pool"]["ready"]:
                        break
                except httpx.HTTPError:
                    pass
                if proc.poll() is not None:
                    raise RuntimeError(f"curripo serve exited with {proc.returncode} before it was ready")
                time.sleep(0.5)
            log("service up; assigning a real checkpoint (tiny traversal) ...")
            u = c.post("/users", json={"name": "bench"}, headers=h).json()
            ut = {"Authorization": f"Bearer {u['token']}"}
            for i in range(10):
                q = c.get(f"/users/{u['id']}/queries/next", headers=ut).json()
                c.post(
                    f"/users/{u['id']}/preferences", json={"query_id": q["query_id"], "choice": "ab"[i % 2]}, headers=ut
                )
            _wait(c, c.post("/reward-models/train", json={}, headers=h).json()["job_id"], h)
            _wait(c, c.post("/traversals", json={"params": TINY_TRAVERSAL}, headers=h).json()["job_id"], h)
            pol = c.get(f"/users/{u['id']}/policy", headers=ut).json()
            c.close()
            yield SimpleNamespace(
                url=url, port=port, admin=admin, user_id=u["id"], token=u["token"], obs_dim=pol["obs_dim"]
            )
        finally:  # the server and its worker are one process group
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)


def bench_serve(seconds: float = 15.0, concurrency: int = 32, batch: int = 1024, log=print) -> dict:
    with served_service({"CURRIPO_MAX_BATCH": str(batch)}, log) as svc:
        port = svc.port
        obs = np.random.default_rng(0).standard_normal(svc.obs_dim).round(4).tolist()
        act_req = _request("POST", f"/users/{svc.user_id}/act", svc.token, {"observation": obs})
        health_req = _request("GET", "/health")
        for req in (act_req, health_req):  # warm-up: the LRU load, connection set-up
            uvloop.run(_load(port, req, 4, 1.0))
        log(f"driving /act with {concurrency} connections for {seconds:.0f} s ...")
        act = _summary(*uvloop.run(_load(port, act_req, concurrency, seconds)), seconds)
        log(f"driving /health with {concurrency} connections for {seconds:.0f} s ...")
        health = _summary(*uvloop.run(_load(port, health_req, concurrency, seconds)), seconds)
        batch_req = _request("POST", f"/users/{svc.user_id}/act", svc.token, {"observations": [obs] * batch})
        b = _summary(*uvloop.run(_load(port, batch_req, 4, min(seconds, 5.0))), min(seconds, 5.0))
    return {
        "act_rps": round(act["rps"], 1),
        "act_p50_ms": round(act["p50_ms"], 3),
        "act_p99_ms": round(act["p99_ms"], 3),
        "health_rps": round(health["rps"], 1),
        "health_p50_ms": round(health["p50_ms"], 3),
        "health_p99_ms": round(health["p99_ms"], 3),
        "ratio": round(act["rps"] / health["rps"], 3),
        "batch_actions_per_s": round(b["rps"] * batch, 1),
        "batch": batch,
        "concurrency": concurrency,
        "seconds": seconds,
        "errors": act["errors"] + health["errors"] + b["errors"],
    }


def _wait(c: httpx.Client, job: int, h: dict) -> None:
    for _ in range(1200):
        j = c.get(f"/jobs/{job}", headers=h).json()
        if j["status"] in ("succeeded", "failed", "cancelled"):
            if j["status"] != "succeeded":
                raise RuntimeError(f"job {job} {j['status']}: {j['error']}")
            return
        time.sleep(0.25)
    raise RuntimeError(f"job {job} did not finish")
