"""``ActProtocol``: warm ``POST /users/{id}/act`` answered inside uvicorn's httptools protocol, under a real uvicorn
as ``serve`` configures it (``server_config``), over real sockets. What it must keep: the route's very bytes, the
HTTP rules uvicorn keeps (keep-alive, ``Connection: close``, HTTP/1.0, pipelining, ``Expect: 100-continue``), and
every refusal answered by the route. (No database logic here: SQLite only; the route's refusals on both databases
are test_act's.)"""

from __future__ import annotations

import asyncio
import json
import socket
import time
from types import SimpleNamespace

import httpx
import numpy as np
import pytest
from conftest import (
    ADMIN,
    auth,
    free_port,
    label,
    live_server,
    make_settings,
    make_user,
    threaded_server,
    train_and_traverse,
)

from app.bench_serve import CEILING_BODY, CeilingProtocol, drained
from app.main import Metrics, create_app, server_config


@pytest.fixture(scope="module")
def live(data_dir, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("act-protocol")
    app = create_app(make_settings(f"sqlite:///{tmp / 'curripo.db'}", data_dir, tmp / "artifacts"))
    with live_server(app) as port, httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as http:
        c = SimpleNamespace(app=app, get=http.get, post=http.post)
        users = [make_user(c, n) for n in ("ann", "bob")]
        for (uid, tok), target in zip(users, (0.0, 1.0)):
            label(c, uid, tok, 8, target)
        train_and_traverse(c)
        yield SimpleNamespace(app=app, port=port, http=http, users=users)


def _request(uid: int, token: str, body: bytes, extra: str = "", version: str = "1.1") -> bytes:
    head = (
        f"POST /users/{uid}/act HTTP/{version}\r\nHost: x\r\nAuthorization: Bearer {token}\r\n"
        f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n{extra}\r\n"
    )
    return head.encode() + body


def _read_response(sock: socket.socket, buf: bytearray) -> tuple[int, dict[str, str], bytes]:
    """One response from the socket (``buf`` carries what was read past it): status, headers, body."""
    while b"\r\n\r\n" not in buf:
        chunk = sock.recv(65536)
        assert chunk, "the server closed the connection before a full response"
        buf += chunk
    head, _, rest = bytes(buf).partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {k.lower(): v.strip() for k, v in (line.split(":", 1) for line in lines[1:])}
    n = int(headers["content-length"])
    while len(rest) < n:
        chunk = sock.recv(65536)
        assert chunk, "the server closed the connection inside a body"
        rest += chunk
    buf[:] = rest[n:]
    return status, headers, rest[:n]


def _closed(sock: socket.socket) -> bool:
    """Closed by the server at once: well before uvicorn's 5 s keep-alive timeout would close it anyway."""
    sock.settimeout(2)
    try:
        return sock.recv(1) == b""
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


def _obs(seed: int = 0) -> list[float]:
    return np.random.default_rng(seed).standard_normal(17).round(4).tolist()


def _warm(live, uid: int, tok: str) -> None:
    """The route's first answer fills the token, assignment and policy caches (a cold call)."""
    assert live.http.post(f"/users/{uid}/act", json={"observation": _obs()}, headers=auth(tok)).status_code == 200


def test_warm_act_is_answered_inside_the_protocol_with_the_routes_very_bytes(live):
    (uid, tok), m = live.users[0], live.app.state.metrics
    body = {"observations": [_obs(1), _obs(2)]}
    live.app.state.assignment_cache.clear()
    n0 = dict(m.act_fast_by)
    cold = live.http.post(f"/users/{uid}/act", json=body, headers=auth(tok))  # the route answers, fills the caches
    assert cold.status_code == 200 and m.act_fast_by == n0
    warm = [live.http.post(f"/users/{uid}/act", json=body, headers=auth(tok)) for _ in range(5)]
    assert m.act_fast_by["protocol"] == n0["protocol"] + 5 and m.act_fast_by["asgi"] == n0["asgi"]
    for r in warm:
        assert r.status_code == 200 and r.content == cold.content
        assert r.headers["content-type"] == "application/json" and "date" in r.headers and "server" in r.headers
    text = live.http.get("/metrics", headers=auth(ADMIN)).text  # the answers given inside the protocol, counted
    assert f"curripo_act_fast_path_total {float(m.act_fast)}" in text
    # one observation, ints taken as floats, deterministic by default: the route's answer too
    one = {"observation": [1] * 17}
    a = live.http.post(f"/users/{uid}/act", json=one, headers=auth(tok))
    live.app.state.assignment_cache.clear()
    assert live.http.post(f"/users/{uid}/act", json=one, headers=auth(tok)).content == a.content


def test_every_refusal_is_the_routes_and_nothing_is_answered_on_the_fast_path(live):
    """A bogus token, another user's, the admin's, a wrong length, NaN, a bool, an unknown field, both fields,
    neither, a non-JSON content type, a malformed body: each the route's 4xx, none counted as a fast answer."""
    (uid, tok), (other_id, other) = live.users
    _warm(live, uid, tok)
    _warm(live, other_id, other)  # bob's header is now known to the fast path, as bob's
    live.http.post(f"/users/{other_id}/act", json={"observation": _obs()}, headers=auth(other))
    assert live.app.state.act_callers[f"Bearer {other}".encode()] == other_id
    m = live.app.state.metrics
    n0 = m.act_fast
    url, obs = f"/users/{uid}/act", _obs()
    cases = [
        ({"observation": obs}, auth("x" * 40), 401),
        ({"observation": obs}, auth(other), 404),
        ({"observation": obs}, auth(ADMIN), 403),
        ({"observation": obs[:16]}, auth(tok), 422),
        ({"observation": [True] * 17}, auth(tok), 422),
        ({"observation": obs, "extra": 1}, auth(tok), 422),
        ({"observation": obs, "observations": [obs]}, auth(tok), 422),
        ({}, auth(tok), 422),
        ({"observations": []}, auth(tok), 422),
        ({"observations": [obs] * 65}, auth(tok), 413),  # max_batch 64
        ({"observation": obs, "deterministic": 1}, auth(tok), 422),
    ]
    for body, h, code in cases:
        r = live.http.post(url, json=body, headers=h)
        assert r.status_code == code, (body, r.text)
    nan = b'{"observation": [NaN' + b", 0" * 16 + b"]}"
    r = live.http.post(url, content=nan, headers={**auth(tok), "content-type": "application/json"})
    assert r.status_code == 422 and "NaN" in r.text
    r = live.http.post(url, content=b'{"observation": [', headers={**auth(tok), "content-type": "application/json"})
    assert r.status_code == 422
    r = live.http.post(
        url, content=json.dumps({"observation": obs}), headers={**auth(tok), "content-type": "text/plain"}
    )
    assert r.status_code == 422
    assert m.act_fast == n0, "a refused call was answered on the fast path"
    assert live.http.post(url, json={"observation": obs}, headers=auth(tok)).status_code == 200  # still serving


def test_a_request_the_protocol_declined_is_not_asked_again_by_the_asgi_fast_path(live, monkeypatch):
    """A bogus token: ``fast_answer`` is asked once (by the protocol), not again by ``ActFastPath``; the route
    answers 401. A warm call is asked once and answered."""
    import app.api.act as act

    uid, tok = live.users[0]
    _warm(live, uid, tok)
    calls = []
    real = act.fast_answer

    def spy(*args):
        calls.append(args[1])
        return real(*args)

    monkeypatch.setattr(act, "fast_answer", spy)
    assert live.http.post(f"/users/{uid}/act", json={"observation": _obs()}, headers=auth("y" * 40)).status_code == 401
    assert calls == [f"/users/{uid}/act"]
    assert live.http.post(f"/users/{uid}/act", json={"observation": _obs()}, headers=auth(tok)).status_code == 200
    assert len(calls) == 2


def test_keep_alive_pipelining_and_connection_close_behave_as_uvicorn_does(live):
    uid, tok = live.users[0]
    _warm(live, uid, tok)
    ref = live.http.post(f"/users/{uid}/act", json={"observation": _obs(3)}, headers=auth(tok)).content
    body = json.dumps({"observation": _obs(3)}).encode()
    m = live.app.state.metrics
    with socket.create_connection(("127.0.0.1", live.port)) as s:
        buf = bytearray()
        for _ in range(3):  # keep-alive: one after another on one connection
            s.sendall(_request(uid, tok, body))
            status, h, got = _read_response(s, buf)
            assert status == 200 and got == ref and "connection" not in h
        # pipelined: three requests in one write, one of them a refusal, answered in order
        n0 = m.act_fast
        s.sendall(_request(uid, tok, body) + _request(uid, "bogus-token", body) + _request(uid, tok, body))
        answers = [_read_response(s, buf) for _ in range(3)]
        assert [a[0] for a in answers] == [200, 401, 200] and answers[0][2] == answers[2][2] == ref
        assert m.act_fast >= n0 + 1  # the first at least on a fast path (the third may queue behind the refusal)
        # Connection: close: answered, then closed
        s.sendall(_request(uid, tok, body, "Connection: close\r\n"))
        status, h, got = _read_response(s, buf)
        assert status == 200 and got == ref and h["connection"] == "close" and _closed(s)
    with socket.create_connection(("127.0.0.1", live.port)) as s:  # HTTP/1.0: answered, then closed
        s.sendall(_request(uid, tok, body, version="1.0"))
        status, h, got = _read_response(s, bytearray())
        assert status == 200 and got == ref and _closed(s)


def test_a_request_the_protocol_does_not_hold_is_answered_by_the_app(live):
    """``Expect: 100-continue`` (the client waits for the 100 before its body) and a batch body over the hold limit
    go to the ASGI app, whose own fast path or route answers them."""
    uid, tok = live.users[0]
    _warm(live, uid, tok)
    m = live.app.state.metrics
    body = json.dumps({"observation": _obs(4)}).encode()
    ref = live.http.post(f"/users/{uid}/act", content=body, headers={**auth(tok), "content-type": "application/json"})
    with socket.create_connection(("127.0.0.1", live.port)) as s:
        head = _request(uid, tok, b"", "Expect: 100-continue\r\n").replace(
            b"Content-Length: 0", b"Content-Length: %d" % len(body)
        )
        s.sendall(head)
        s.settimeout(10)
        buf = bytearray()
        while b"\r\n\r\n" not in buf:
            buf += s.recv(64)
        assert buf.startswith(b"HTTP/1.1 100 Continue\r\n\r\n"), "the 100 was not sent before the body"
        del buf[: len(b"HTTP/1.1 100 Continue\r\n\r\n")]
        n0 = dict(m.act_fast_by)
        s.sendall(body)
        status, _, got = _read_response(s, buf)
        assert status == 200 and got == ref.content and m.act_fast_by["asgi"] == n0["asgi"] + 1
    big = {"observations": [_obs(i) for i in range(64)]}  # ~8 KB; the hold limit lowered below it for this call
    from app.api.act import ActProtocol

    limit = ActProtocol.HOLD_LIMIT
    ActProtocol.HOLD_LIMIT = 1024
    try:
        n0 = dict(m.act_fast_by)
        r = live.http.post(f"/users/{uid}/act", json=big, headers=auth(tok))
        assert r.status_code == 200 and len(r.json()["actions"]) == 64
        assert m.act_fast_by["asgi"] == n0["asgi"] + 1 and m.act_fast_by["protocol"] == n0["protocol"]
    finally:
        ActProtocol.HOLD_LIMIT = limit


def test_the_fast_tally_folds_into_the_series_as_each_observation_would():
    """``Metrics.flush_fast`` puts a tally into the request counter, the latency histogram and the fast-path counter
    exactly as ``observe`` would have put each answer (the histogram's private per-bucket values are used)."""
    from prometheus_client import generate_latest

    from app.api.act import ACT_PATH

    seconds = [0.0001, 0.0005, 0.0007, 0.003, 0.02, 7.0, 30.0, 0.0005]
    tallied, observed = Metrics(), Metrics()
    for s in seconds:
        tallied.observe_fast_act(s, "protocol")
        observed.observe(ACT_PATH, "POST", 200, s)
        observed.fast.inc()
    tallied.flush_fast()
    tallied.flush_fast()  # nothing new: no change

    def lines(m: Metrics) -> list[str]:
        return [
            x
            for x in generate_latest(m.registry).decode().splitlines()
            if not x.startswith("#") and "_created" not in x
        ]

    assert lines(tallied) == lines(observed) and tallied.act_fast == len(seconds)
    assert tallied.act_fast_by == {"protocol": len(seconds), "asgi": 0}


async def _small_app(scope, receive, send) -> None:
    """Behind the protocol in the mechanics tests: reads the body; ``/slow`` answers after 1.5 s."""
    if scope["type"] != "http" or not await drained(receive):
        return
    if scope["path"] == "/slow":
        await asyncio.sleep(1.5)
    await send({"type": "http.response.start", "status": 200, "headers": [(b"content-length", b"4")]})
    await send({"type": "http.response.body", "body": b"slow" if scope["path"] == "/slow" else b"app!"})


@pytest.fixture
def mechanics():
    """``CeilingProtocol`` (``ActProtocol`` with a fixed answer for every request it holds) in front of
    ``_small_app``, as ``server_config`` sets it, with a 1 s keep-alive timeout and a 1 s graceful-shutdown timeout:
    the protocol's own rules, without a service. Yields the uvicorn server (and its port)."""
    port = free_port()
    cfg = server_config(
        _small_app,
        "127.0.0.1",
        port,
        http=CeilingProtocol,
        lifespan="off",
        timeout_keep_alive=1,
        timeout_graceful_shutdown=1,
    )
    with threaded_server(cfg) as server:
        server.port = port
        yield server


ACT = _request(1, "t", b'{"observation": [0]}')


def _wait_held(server) -> None:
    """Until the server's one connection holds a request (its headers read, its body not yet in)."""
    deadline = time.monotonic() + 10
    while not any(getattr(c, "_held", None) for c in list(server.server_state.connections)):
        assert time.monotonic() < deadline, "the request was not held"
        time.sleep(0.01)


def test_a_request_pipelined_after_a_fast_answer_is_not_cut_off_by_the_keep_alive_timeout(mechanics):
    """A fast answer completes inside the parser; a slow request pipelined behind it (1.5 s, past the 1 s keep-alive
    timeout) must still be answered, as uvicorn answers it after any other response (the timer cut it off at 1 s
    before the fix)."""
    with socket.create_connection(("127.0.0.1", mechanics.port)) as s:
        s.settimeout(10)
        s.sendall(ACT + b"GET /slow HTTP/1.1\r\nHost: x\r\n\r\n")
        buf = bytearray()
        first, second = _read_response(s, buf), _read_response(s, buf)
        assert (first[0], first[2]) == (200, CEILING_BODY) and (second[0], second[2]) == (200, b"slow")
        s.sendall(ACT)  # and the connection is still in use after both
        assert _read_response(s, buf)[2] == CEILING_BODY


def test_a_held_request_at_shutdown_is_answered_as_uvicorn_answers_any_unfinished_request(mechanics):
    """Headers and half a body, then a graceful shutdown: the held request becomes the app's task, which uvicorn
    cancels at the shutdown timeout with a 500 and ``Connection: close`` (held without a task, it got no answer)."""
    with socket.create_connection(("127.0.0.1", mechanics.port)) as s:
        s.settimeout(10)
        s.sendall(ACT[:-5])
        _wait_held(mechanics)
        assert not mechanics.server_state.tasks  # held: no task
        mechanics.should_exit = True
        status, headers, _ = _read_response(s, bytearray())
        assert status == 500 and headers["connection"] == "close"


def test_a_client_gone_while_its_request_is_held_leaves_no_connection_and_no_task(mechanics):
    state = mechanics.server_state
    with socket.create_connection(("127.0.0.1", mechanics.port)) as s:
        s.sendall(ACT[:-5])
        _wait_held(mechanics)
        assert len(state.connections) == 1 and not state.tasks
    deadline = time.monotonic() + 5
    while state.connections:
        assert time.monotonic() < deadline, "the connection was not dropped"
        time.sleep(0.02)
    assert not state.tasks
    with socket.create_connection(("127.0.0.1", mechanics.port)) as s:  # and the server answers as before
        s.sendall(ACT)
        assert _read_response(s, bytearray())[2] == CEILING_BODY
