"""/health, /metrics and the service's outermost HTTP behaviour (body limit, 500s), through TestClient
and through a live uvicorn server on loopback (raw HTTP/1.1 on one socket, where the connection matters)."""

from __future__ import annotations

import json
import socket
import threading
import time

import pytest
from conftest import ADMIN, auth, live_server
from fastapi.testclient import TestClient
from sqlalchemy import event
from sqlmodel import Session

from app.api.routes.health import THREAD_NAME
from app.jobs import claim, enqueue
from app.main import create_app


class Raw:
    """One keep-alive HTTP/1.1 connection: requests written by hand, responses read by Content-Length."""

    def __init__(self, port: int, timeout: float = 10.0):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        self.file = self.sock.makefile("rb")

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def request(self, method: str, path: str, headers: dict | None = None, body: bytes | None = None) -> None:
        lines = [f"{method} {path} HTTP/1.1", "Host: 127.0.0.1", "Connection: keep-alive"]
        lines += [f"{k}: {v}" for k, v in (headers or {}).items()]
        if body is not None:
            lines.append(f"Content-Length: {len(body)}")
        self.send(("\r\n".join(lines) + "\r\n\r\n").encode() + (body or b""))

    def response(self) -> tuple[int, dict[str, str], bytes]:
        status_line = self.file.readline()
        assert status_line, "the server closed the connection"
        status = int(status_line.split()[1])
        headers: dict[str, str] = {}
        while (line := self.file.readline()) not in (b"\r\n", b""):
            k, v = line.decode().split(":", 1)
            headers[k.strip().lower()] = v.strip()
        return status, headers, self.file.read(int(headers.get("content-length", 0)))

    def closed_by_server(self) -> bool:
        self.sock.settimeout(2.0)
        try:
            return self.sock.recv(1) == b""
        except TimeoutError:
            return False

    def close(self) -> None:
        self.file.close()
        self.sock.close()


def test_health_answers_from_the_background_snapshot_without_a_query_per_request(client):
    eng = client.app.state.engine
    by_thread: list[str] = []

    def seen(*_):
        by_thread.append(threading.current_thread().name)

    event.listen(eng, "before_cursor_execute", seen)
    try:
        for _ in range(50):
            r = client.get("/health")
            assert r.status_code == 200 and r.json()["status"] == "ok", r.text
    finally:
        event.remove(eng, "before_cursor_execute", seen)
    assert set(by_thread) <= {THREAD_NAME}, f"/health queried the database itself: {by_thread}"

    with Session(eng) as s:  # a job appears: the snapshot shows it within a second, deep=true at once
        enqueue(s, "noop")
    deep = client.get("/health", params={"deep": "true"}).json()
    assert deep["deep"] is True and deep["worker"]["queued_jobs"] == 1 and deep["jobs"] == {"queued": 1}
    assert deep["db_latency_ms"] >= 0 and deep["oldest_queued_s"] >= 0 and deep["artifacts_writable"] is True
    t0 = time.monotonic()
    while client.get("/health").json()["worker"]["queued_jobs"] != 1:
        assert time.monotonic() - t0 < 1.5, "the /health snapshot is more than a second old"
        time.sleep(0.02)
    assert "jobs" not in client.get("/health").json()  # the deeper check only behind the parameter


def test_deep_health_requests_that_come_together_share_one_check_and_each_later_one_checks_again(settings):
    """/health?deep=true needs no token and tries the database's write lock: 20 at once (over a real server)
    run one check at a time (each used to take a worker thread and a connection of its own), all answered;
    a deep request after them checks anew."""
    import httpx

    app = create_app(settings)
    with live_server(app) as port:
        mon = app.state.health
        real = mon.check
        state = {"now": 0, "most": 0, "calls": 0}
        lock = threading.Lock()

        def check(deep: bool = False) -> dict:
            if not deep:
                return real(deep)
            with lock:
                state["now"] += 1
                state["calls"] += 1
                state["most"] = max(state["most"], state["now"])
            try:
                time.sleep(0.2)  # a deep check that takes a while, so the requests overlap it
                return real(deep)
            finally:
                with lock:
                    state["now"] -= 1

        mon.check = check
        barrier = threading.Barrier(20)
        codes: list[int] = []

        def one() -> None:
            barrier.wait()
            r = httpx.get(f"http://127.0.0.1:{port}/health", params={"deep": "true"}, timeout=30)
            codes.append(r.status_code if r.json().get("deep") is True else -1)

        threads = [threading.Thread(target=one) for _ in range(20)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert codes == [200] * 20
        assert state["most"] == 1 and state["calls"] < 20, state
        before = state["calls"]
        assert httpx.get(f"http://127.0.0.1:{port}/health", params={"deep": "true"}).json()["deep"] is True
        assert state["calls"] == before + 1  # none in flight: a check of its own


def test_health_is_degraded_while_jobs_wait_and_no_worker_heartbeats(client):
    eng = client.app.state.engine
    h = client.get("/health", params={"deep": "true"}).json()
    assert h["status"] == "ok" and h["problems"] == [] and h["worker"]["embedded"] == "external"
    with Session(eng) as s:
        enqueue(s, "noop")
        enqueue(s, "noop")
    h = client.get("/health", params={"deep": "true"}).json()
    assert h["status"] == "degraded" and h["worker"]["live"] is False
    assert h["problems"] == ["2 job(s) waiting and no live worker"], h
    assert claim(eng, "w1") is not None  # a worker takes one: its heartbeat is fresh, the other job waits for it
    h = client.get("/health", params={"deep": "true"}).json()
    assert h["status"] == "ok" and h["worker"]["live"] is True
    assert (h["worker"]["running_jobs"], h["worker"]["queued_jobs"]) == (1, 1)


def test_metrics_need_the_admin_token_unless_configured_public_and_hold_latency_histograms(client, settings):
    client.get("/health")
    assert client.post("/users", json={"name": "m"}, headers=auth(ADMIN)).status_code == 201
    user_tok = client.post("/users", json={"name": "n"}, headers=auth(ADMIN)).json()["token"]
    assert client.get("/metrics").status_code == 401
    assert client.get("/metrics", headers=auth(user_tok)).status_code == 403
    r = client.get("/metrics", headers=auth(ADMIN))
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    m = r.text
    assert "# TYPE curripo_request_seconds histogram" in m
    assert 'curripo_request_seconds_bucket{le="0.005",method="GET",route="/health"}' in m
    assert 'curripo_requests_total{method="POST",route="/users",status="201"} 2.0' in m
    assert 'curripo_requests_total{method="GET",route="/metrics",status="403"} 1.0' in m
    assert "curripo_jobs" in m and "curripo_act_fast_path_total 0.0" in m and "curripo_workers_alive 0.0" in m

    public = create_app(settings.model_copy(update={"metrics_public": True}))
    with TestClient(public) as c:
        r = c.get("/metrics")
        assert r.status_code == 200 and "# TYPE curripo_requests_total counter" in r.text


def limits(app) -> list[tuple[str, int]]:
    """A route under the service's body limit, and /act under its own (the smaller of the two)."""
    return [("/users/1/preferences", app.state.settings.max_body_bytes), ("/users/1/act", app.state.act_body_bytes)]


def test_a_body_over_the_limit_is_refused_by_content_length_before_it_is_read(settings):
    app = create_app(settings.model_copy(update={"max_body_bytes": 64 * 1024}))
    with live_server(app) as port:
        for path, limit in limits(app):  # a route, and the /act fast path in front
            c = Raw(port)
            # a 23 MB body announced; not a byte of it sent: the answer must come from the header alone
            c.send(
                f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                f"Content-Length: {23 * 1024 * 1024}\r\n\r\n".encode()
            )
            t0 = time.monotonic()
            status, headers, body = c.response()
            assert status == 413 and time.monotonic() - t0 < 5, (path, status, body)
            assert f"{limit} bytes" in json.loads(body)["detail"] and headers["connection"] == "close"
            c.close()
        c = Raw(port)  # a body under the limit is read and answered as before (here: no token, 401)
        c.request("POST", "/users/1/preferences", {"Content-Type": "application/json"}, b'{"items": []}')
        assert c.response()[0] == 401
        c.close()


def test_act_and_the_label_session_are_held_to_the_largest_body_they_can_validly_take(settings):
    """A body is parsed (json.loads on the event loop) before its route checks the token, and every route took up
    to max_body_bytes (4 MiB: ~0.1 s of the loop each, from clients with no valid token). /act is now held to
    max_batch observations of the task's numbers, each as long as JSON writes one and indented, and the label
    page's session exchange (one code, no credentials) to 4 KiB; other routes keep the service's limit."""
    from app.main import LABEL_SESSION_BODY_BYTES

    assert settings.max_body_bytes == 4 << 20  # the default
    app = create_app(settings)
    obs_dim = app.state.task_shape[1]
    act = app.state.act_body_bytes
    largest = json.dumps({"observations": [[-1.7976931348623157e308] * obs_dim] * settings.max_batch}, indent=2)
    assert len(largest) < act < settings.max_body_bytes // 4

    def status(c: Raw, path: str, length: int, body: bytes = b"") -> tuple[int, dict]:
        head = f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {length}\r\n\r\n"
        c.send(head.encode() + body)
        got, _, text = c.response()
        return got, json.loads(text)

    with live_server(app) as port:
        c = Raw(port)
        code, _ = status(c, "/users/1/act", len(largest), largest.encode())
        assert code == 401  # the largest valid batch is read (no token here: 401), not refused for its size
        c.close()
        for path, limit in (("/users/1/act", act), ("/label/session", LABEL_SESSION_BODY_BYTES)):
            c = Raw(port)  # (a body /act's protocol would hold is sent: it waits for one within 64 KiB)
            code, body = status(c, path, limit + 1, b" " * (limit + 1) if limit < 64 * 1024 else b"")
            assert code == 413 and f"{limit} bytes" in body["detail"], (path, body)
            c.close()
        c = Raw(port)  # a route with no tighter limit reads such a body (no token: 401)
        filler = b'{"items": []' + b" " * (act - 11) + b"}"
        assert status(c, "/users/1/preferences", len(filler), filler)[0] == 401
        c.close()


def test_a_chunked_body_over_the_limit_is_refused_while_it_streams(settings):
    app = create_app(settings.model_copy(update={"max_body_bytes": 64 * 1024}))
    with live_server(app) as port:
        for path, limit in limits(app):
            c = Raw(port)
            c.send(
                f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                "Transfer-Encoding: chunked\r\n\r\n".encode()
            )
            chunk = b"[" + b"0," * (8 * 1024 - 1)  # 16 KiB of an endless JSON array
            for _ in range(5):  # 80 KiB, past the 64 KiB limit, and the body never ends (no last chunk)
                c.send(f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n")
            status, headers, body = c.response()
            assert status == 413 and f"{limit} bytes" in json.loads(body)["detail"], (path, status, body)
            assert headers["connection"] == "close"
            c.close()


def test_a_500_is_a_json_answer_and_the_keep_alive_connection_stays_open(settings):
    app = create_app(settings)

    def broken_sync():
        raise RuntimeError("a bug in a sync route")

    async def broken_async():
        raise KeyError("a bug in an async route")

    app.add_api_route("/test/broken-sync", broken_sync)
    app.add_api_route("/test/broken-async", broken_async)
    with live_server(app) as port:
        c = Raw(port)
        for path in ("/test/broken-sync", "/test/broken-async", "/test/broken-sync"):
            c.request("GET", path)
            status, headers, body = c.response()
            assert status == 500 and headers["content-type"] == "application/json", (status, headers, body)
            assert json.loads(body) == {"detail": "internal server error"}
            assert headers.get("connection") != "close"
            c.request("GET", "/health")  # the same connection answers the next request
            status, _, body = c.response()
            assert status == 200 and json.loads(body)["db"] == "ok"
        assert not c.closed_by_server()
        c.request("GET", "/metrics", {"Authorization": f"Bearer {ADMIN}"})
        status, _, body = c.response()
        assert status == 200
        assert 'curripo_requests_total{method="GET",route="/test/broken-sync",status="500"} 2.0' in body.decode()
        c.close()


@pytest.mark.parametrize("bad", [{"stale_s": 1.0, "heartbeat_s": 2.0}, {"health_refresh_s": 2.0}])
def test_timing_settings_out_of_bounds_are_refused(settings, bad):
    from pydantic import ValidationError

    from app.settings import Settings

    with pytest.raises(ValidationError):
        Settings(**{**settings.model_dump(), **bad})


@pytest.mark.parametrize(
    "env",
    [
        {"CURRIPO_LABEL_LINK_DAYS": "1e7"},  # past datetime's range: every label link answered 500
        {"CURRIPO_LABEL_LINK_DAYS": "inf"},
        {"CURRIPO_LABEL_SESSION_DAYS": "inf"},
        {"CURRIPO_POLICY_CACHE": "-1"},  # an LRU that evicts from an empty dict: every cold /act answered 500
        {"CURRIPO_POLICY_CACHE": "0"},
        {"CURRIPO_MAX_BATCH": "0"},  # every preference post and /act refused
        {"CURRIPO_PORT": "99999"},  # accepted, then failing only at bind
        {"CURRIPO_ADMIN_TOKEN": "short"},
        {"CURRIPO_PUBLIC_URL": "h" * 501},
    ],
)
def test_a_setting_out_of_its_bounds_is_refused_at_start_naming_it(settings, monkeypatch, env):
    from pydantic import ValidationError

    from app.settings import Settings

    for k, v in env.items():
        monkeypatch.setenv(k, v)
    name = next(iter(env)).removeprefix("CURRIPO_").lower()
    with pytest.raises(ValidationError, match=name):
        Settings(data_dir=settings.data_dir, database_url=settings.db_url)


def test_every_numeric_setting_declares_both_bounds():
    """A number read from the environment reaches timedeltas, dict sizes and sockets: each one has a floor and
    a ceiling (a new setting without them fails here)."""
    import annotated_types as at

    from app.settings import Settings

    unbounded = []
    for name, f in Settings.model_fields.items():
        if f.annotation not in (int, float):
            continue
        low = any(isinstance(m, (at.Ge, at.Gt)) for m in f.metadata)
        high = any(isinstance(m, (at.Le, at.Lt)) for m in f.metadata)
        if not (low and high):
            unbounded.append(name)
    assert unbounded == []


def test_compute_settings_refuse_an_unknown_kind_and_read_an_empty_ray_address_as_none(settings, monkeypatch):
    from pydantic import ValidationError

    from app.settings import Settings

    with pytest.raises(ValidationError, match="compute"):
        Settings(**{**settings.model_dump(), "compute": "spark"})
    with pytest.raises(ValidationError, match="ray_address"):
        Settings(**{**settings.model_dump(), "ray_address": "x" * 501})
    monkeypatch.setenv("CURRIPO_RAY_ADDRESS", "  ")  # set but empty: the local Ray, not a refusal
    monkeypatch.setenv("CURRIPO_COMPUTE", "ray")
    st = Settings(data_dir=settings.data_dir, database_url=settings.db_url)
    assert st.ray_address is None and st.compute == "ray"


# -- moved from test_api.py's scenarios (issue 12: the API tests split per resource) ----------------
def test_health_needs_no_token_and_says_the_database_and_the_pool_are_ready(client):
    r = client.get("/health")
    assert r.status_code == 200  # no auth
    h = r.json()
    assert h["db"] == "ok" and h["pool"]["ready"] is True and h["version"]


def test_health_says_the_pool_is_not_ready_while_its_build_job_is_queued(unbuilt_client):
    h = unbuilt_client.get("/health").json()
    assert h["pool"]["ready"] is False and h["worker"]["queued_jobs"] == 1


def test_metrics_count_requests_finished_jobs_and_fast_path_answers(served):
    client, (uid, tok) = served.client, served.users[0]
    m = client.get("/metrics", headers=auth(ADMIN)).text
    assert "curripo_requests_total" in m and 'curripo_jobs{status="succeeded"} 2.0' in m  # training + traversal
    for _ in range(2):  # the second call is warm: the fast path answers it
        assert client.post(f"/users/{uid}/act", json={"observation": [0.0] * 17}, headers=auth(tok)).status_code == 200
    n_fast = client.app.state.metrics.act_fast
    assert n_fast >= 1
    assert f"curripo_act_fast_path_total {float(n_fast)}" in client.get("/metrics", headers=auth(ADMIN)).text


def test_deep_health_says_degraded_while_a_lock_blocks_every_write(client, settings):
    """Reads still answer while another connection holds the write lock; the deep check tries the lock
    itself (it waits half a second, writes nothing) and names the problem; released, it is ok again."""
    import sqlalchemy as sa

    assert client.get("/health", params={"deep": "true"}).json()["db"] == "ok"
    holder = sa.create_engine(settings.db_url)
    with holder.connect() as c:
        if settings.db_url.startswith("sqlite"):
            c.exec_driver_sql("BEGIN IMMEDIATE")  # SQLite's one write lock
        else:
            c.execute(sa.text("BEGIN"))
            c.execute(sa.text("LOCK TABLE job IN SHARE MODE"))  # what a long migration or dump would hold
        h = client.get("/health", params={"deep": "true"}).json()
        assert h["status"] == "degraded" and h["db"].startswith("error: writes blocked"), h
        assert any("database" in p for p in h["problems"])
        c.exec_driver_sql("ROLLBACK")
    holder.dispose()
    h = client.get("/health", params={"deep": "true"}).json()
    assert h["status"] == "ok" and h["db"] == "ok", h
