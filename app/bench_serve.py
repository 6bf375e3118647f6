"""``curripo bench serve``: the service on loopback with a real assigned checkpoint, driven by 32
concurrent keep-alive connections on ``POST /users/{id}/act`` and, in the same run, on ``GET /health``
(its peer: the cheapest authenticated-free route, same server, same client). Prints requests/s,
p50 and p99 of both, their ratio, and the batched /act throughput in actions/s.

Also in the same run, the ceiling: ``ceiling_app``, an ASGI app that answers every request with a fixed /act
answer and does nothing else, under the same uvicorn settings and the same client, so /act's figures can be
read as a fraction of what this machine's server and client can do at all. ``replicas=2`` starts a second API
process (``serve --workers 0``, an empty data directory of its own, the same database: it reads the checkpoint
from the artifact store) and drives /act on both at once, half the connections each, for the same user.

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
from pathlib import Path
from types import SimpleNamespace

import httpx
import numpy as np
import uvloop

from .api.act import ActProtocol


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


CEILING_BODY = b'{"action":[0.1,0.2,0.3,0.4,0.5,0.6]}'


async def drained(receive) -> bool:
    """Read an ASGI request's whole body; False if the client went away first."""
    more = True
    while more:
        msg = await receive()
        if msg["type"] != "http.request":
            return False
        more = msg.get("more_body", False)
    return True


async def ceiling_app(scope, receive, send) -> None:
    """The peer: reads the request, answers a fixed 200 of /act's size; no routing, no checks, no inference."""
    if scope["type"] != "http" or not await drained(receive):
        return
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(CEILING_BODY)).encode())]
    await send({"type": "http.response.start", "status": 200, "headers": headers})
    await send({"type": "http.response.body", "body": CEILING_BODY})


class CeilingProtocol(ActProtocol):
    """The protocol-level peer: ``ActProtocol`` as ``serve`` runs it, with an answer that costs nothing (the fixed
    body of ``ceiling_app``) for every request it holds; what our /act protocol path can do at all here."""

    def _small(self, headers) -> bool:
        return True

    def answer(self, cycle) -> bytes:
        return CEILING_BODY

    def answered(self, seconds: float) -> None:
        pass


def run_ceiling(port: int, layer: str) -> None:
    """``ceiling_app`` under uvicorn as ``serve`` configures it (``server_config``): ``layer`` "asgi" with uvicorn's
    own httptools protocol (every answer an ASGI call), "protocol" with ``CeilingProtocol``."""
    import uvicorn

    from .main import server_config

    http = {"asgi": "httptools", "protocol": CeilingProtocol}[layer]
    uvicorn.Server(server_config(ceiling_app, "127.0.0.1", port, http=http, lifespan="off")).run()


async def _load_many(targets: list[tuple[int, bytes, int]], seconds: float) -> tuple[list[float], int]:
    """``_load`` on several (port, request, connections) at once, latencies pooled."""
    got = await asyncio.gather(*(_load(port, req, n, seconds) for port, req, n in targets))
    return [x for lat, _ in got for x in lat], sum(e for _, e in got)


@contextmanager
def _process(args: list[str], env: dict[str, str], port: int, ready: str = "/health") -> Iterator[subprocess.Popen]:
    """A server process (``python args``) in a process group of its own, yielded once it answers ``ready``;
    stopped, the whole group (a server and its workers), on exit."""
    proc = subprocess.Popen(
        [sys.executable, "-P", *args],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )  # (-P: this code, not the working directory's: supervisor.WORKER_CMD)
    try:
        c = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10)
        for _ in range(600):
            try:
                if c.get(ready).status_code < 500:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None:
                raise RuntimeError(f"{' '.join(args)} exited with {proc.returncode} before it answered")
            time.sleep(0.2)
        c.close()
        yield proc
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


def _request(method: str, path: str, token: str | None = None, body: dict | None = None) -> bytes:
    data = json.dumps(body).encode() if body is not None else b""
    lines = [f"{method} {path} HTTP/1.1", "Host: 127.0.0.1", "Connection: keep-alive"]
    if token:
        lines.append(f"Authorization: Bearer {token}")
    if body is not None:
        lines += ["Content-Type: application/json", f"Content-Length: {len(data)}"]
    return ("\r\n".join(lines) + "\r\n\r\n").encode() + data


def _figures(prefix: str, summary: dict) -> dict:
    """``<prefix>_rps``, ``_p50_ms`` and ``_p99_ms`` of a ``_summary``, rounded as the JSON keeps them."""
    return {
        f"{prefix}_rps": round(summary["rps"], 1),
        f"{prefix}_p50_ms": round(summary["p50_ms"], 3),
        f"{prefix}_p99_ms": round(summary["p99_ms"], 3),
    }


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
        with _process(["-m", "app.cli", "serve"], full, port) as proc:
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
                url=url,
                port=port,
                admin=admin,
                user_id=u["id"],
                token=u["token"],
                obs_dim=pol["obs_dim"],
                env=full,
            )


def bench_serve(seconds: float = 15.0, concurrency: int = 32, batch: int = 1024, replicas: int = 1, log=print) -> dict:
    if replicas not in (1, 2):
        raise ValueError("replicas is 1 or 2")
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
        two = None
        if replicas == 2:
            two = _two_replicas(svc, act_req, obs, concurrency, seconds, log)
    ceiling = _ceiling(svc.env, act_req, concurrency, seconds, log, "asgi")
    ceiling_protocol = _ceiling(svc.env, act_req, concurrency, seconds, log, "protocol")
    extra = {} if two is None else {"replicas": two}
    return {
        **_figures("act", act),
        **_figures("health", health),
        "ratio": round(act["rps"] / health["rps"], 3),
        "batch_actions_per_s": round(b["rps"] * batch, 1),
        "batch": batch,
        "concurrency": concurrency,
        "seconds": seconds,
        **_figures("ceiling", ceiling),
        "act_of_ceiling": round(act["rps"] / ceiling["rps"], 3),
        **_figures("ceiling_protocol", ceiling_protocol),
        "act_of_ceiling_protocol": round(act["rps"] / ceiling_protocol["rps"], 3),
        "errors": act["errors"]
        + health["errors"]
        + b["errors"]
        + ceiling["errors"]
        + ceiling_protocol["errors"]
        + (two or {}).get("errors", 0),
        **extra,
    }


def _two_replicas(svc: SimpleNamespace, act_req: bytes, obs: list, concurrency: int, seconds: float, log) -> dict:
    """A second API replica (``serve --workers 0``, its own empty data directory, the same database), checked
    to answer what the first answers, then /act on both at once, half the connections each, and on the first
    alone in the same way for the same seconds (its peer in this run)."""
    with tempfile.TemporaryDirectory() as tmp:
        port2 = _free_port()
        env = dict(svc.env, CURRIPO_DATA_DIR=tmp, CURRIPO_PORT=str(port2))
        if "CURRIPO_DATABASE_URL" not in env:  # the first replica's SQLite file, shared (one machine)
            env["CURRIPO_DATABASE_URL"] = f"sqlite:///{Path(svc.env['CURRIPO_DATA_DIR']) / 'curripo.db'}"
        log("starting a second API replica (its own empty data directory, the same database) ...")
        with _process(["-m", "app.cli", "serve", "--workers", "0"], env, port2):
            h = {"Authorization": f"Bearer {svc.token}"}
            answers = [
                httpx.post(f"http://127.0.0.1:{p}/users/{svc.user_id}/act", json={"observation": obs}, headers=h).json()
                for p in (svc.port, port2)
            ]
            if answers[0] != answers[1]:
                raise RuntimeError(f"the replicas answer differently: {answers}")
            for p in (svc.port, port2):
                uvloop.run(_load(p, act_req, 4, 1.0))
            half = max(concurrency // 2, 1)
            log(f"driving /act on both replicas, {half} connections each, for {seconds:.0f} s ...")
            both = _summary(
                *uvloop.run(_load_many([(svc.port, act_req, half), (port2, act_req, half)], seconds)), seconds
            )
            log(f"driving /act on the first alone, {2 * half} connections, for {seconds:.0f} s ...")
            one = _summary(*uvloop.run(_load(svc.port, act_req, 2 * half, seconds)), seconds)
    return {
        **_figures("one", one),
        **_figures("two", both),
        "two_over_one": round(both["rps"] / one["rps"], 3),
        "same_actions": True,
        "errors": one["errors"] + both["errors"],
    }


def _ceiling(env: dict[str, str], act_req: bytes, concurrency: int, seconds: float, log, layer: str) -> dict:
    """``ceiling_app`` (``run_ceiling``: ASGI, or inside the protocol), the same client."""
    port = _free_port()
    with _process(["-c", f"from app.bench_serve import run_ceiling; run_ceiling({port}, {layer!r})"], env, port, "/"):
        uvloop.run(_load(port, act_req, 4, 1.0))
        log(f"driving the {layer} ceiling (a fixed answer, the same uvicorn) with {concurrency} connections ...")
        return _summary(*uvloop.run(_load(port, act_req, concurrency, seconds)), seconds)


def _wait(c: httpx.Client, job: int, h: dict) -> None:
    for _ in range(1200):
        j = c.get(f"/jobs/{job}", headers=h).json()
        if j["status"] in ("succeeded", "failed", "cancelled"):
            if j["status"] != "succeeded":
                raise RuntimeError(f"job {job} {j['status']}: {j['error']}")
            return
        time.sleep(0.25)
    raise RuntimeError(f"job {job} did not finish")
