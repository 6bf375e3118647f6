"""The service under concurrency: no request holds a pooled connection past its endpoint, nothing blocks
the event loop on the database, mixed clients (readers, actors, labellers, bogus tokens) against real
``curripo serve`` processes on both databases get no 5xx and no hang, and while the database is away
the answer is 503 with Retry-After."""

from __future__ import annotations

import socket
import threading
import time

import pytest
from conftest import ADMIN, auth, label, make_settings, make_user, pg_database, train_and_traverse
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient

from app.api.deps import SessionRoute, get_session
from app.bench_mixed import bench_mixed
from app.main import DB_RETRY_AFTER_S, ROUTERS, create_app


def _asks_for_session(d: Dependant) -> bool:
    return any(sub.call is get_session or _asks_for_session(sub) for sub in d.dependencies)


def test_every_route_closes_its_session_in_the_endpoint_and_no_dependency_takes_one():
    """A dependency that queried the request's session would hold its connection across the await to the
    endpoint; a route of another class would keep it until FastAPI's clean-up, after the answer."""
    routes = [r for router in ROUTERS for r in router.routes if isinstance(r, APIRoute)]
    assert len(routes) > 20
    for r in routes:
        assert isinstance(r, SessionRoute), r.path
        for sub in r.dependant.dependencies:
            if sub.call is not get_session:
                assert not _asks_for_session(sub), f"{r.path}: dependency {sub.call} takes the request's session"


def test_no_connection_is_checked_out_when_the_answer_starts(settings):
    """Each request's connection is back in the pool by the time its response starts (it used to wait for
    the dependency clean-up after the answer was sent): a reader, a writer, an unknown token, a 404."""
    app = create_app(settings)
    seen: list[int] = []

    async def probe(scope, receive, send):
        async def watch(msg):
            if msg["type"] == "http.response.start":
                seen.append(app.state.engine.pool.checkedout())
            await send(msg)

        await app(scope, receive, watch if scope["type"] == "http" else send)

    with TestClient(probe) as c:
        uid, tok = make_user(c)
        calls = [
            c.get("/users", headers=auth(ADMIN)),
            c.get(f"/users/{uid}", headers=auth(tok)),
            c.get(f"/users/{uid}/preferences", headers=auth(tok)),
            c.get(f"/users/{uid}/preferences", headers=auth("not-a-real-token")),
            c.post(f"/users/{uid}/act", json={"observation": [0.0] * 17}, headers=auth("not-a-real-token")),
            c.get("/users/999", headers=auth(ADMIN)),
            c.post("/users", json={"name": "bob"}, headers=auth(ADMIN)),
        ]
    assert [r.status_code for r in calls] == [200, 200, 200, 401, 401, 404, 201]
    assert seen[-len(calls) :] == [0] * len(calls), seen


@pytest.mark.pg_slow  # a training and a traversal: PostgreSQL in the slow tier
def test_a_file_read_from_the_artifact_store_is_read_on_the_requests_own_connection(client):
    """A replica without a local copy reads a checkpoint or a probe file from the store. It must do so on the
    connection its request already holds: with a second one, enough such requests at once hold every pooled
    connection and each waits for another until the pool's timeout (the whole service stalls, then 503s)."""
    from sqlalchemy import event
    from sqlmodel import Session, col, select

    from app.models import Checkpoint, Segment
    from app.store import local

    uid, tok = make_user(client)
    label(client, uid, tok, 12, 1.0)
    tid = train_and_traverse(client)
    engine, st = client.app.state.engine, client.app.state.settings
    with Session(engine) as s:
        ck_id = client.get(f"/users/{uid}/policy", headers=auth(tok)).json()["checkpoint_id"]
        ck = s.get(Checkpoint, ck_id)
        assert ck is not None
        seg = s.exec(select(Segment).where(col(Segment.checkpoint_id) == ck_id)).first()
        assert seg is not None
        d = st.traversal_dir(tid)
    # per thread: the request's (a worker thread of the server's); the health snapshot's refresher holds its own
    held_by: dict[int, int] = {}
    held = {"peak": 0}

    def out(*_):
        me = threading.get_ident()
        held_by[me] = held_by.get(me, 0) + 1
        held["peak"] = max(held["peak"], held_by[me])

    def back(*_):
        me = threading.get_ident()
        held_by[me] = held_by.get(me, 0) - 1

    event.listen(engine, "checkout", out)
    event.listen(engine, "checkin", back)
    try:
        calls = {
            "weights": lambda: client.get(f"/checkpoints/{ck_id}/weights", headers=auth(tok)),
            "onnx": lambda: client.get(f"/checkpoints/{ck_id}/onnx", headers=auth(tok)),
            "probe segment": lambda: client.get(f"/segments/{seg.id}", headers=auth(tok)),
        }
        for name, call in calls.items():
            local(st, ck.path).unlink(missing_ok=True)  # this replica has no copy: the store has
            for f in (d / "probes").glob("*.npz"):
                f.unlink()
            held["peak"] = 0
            held_by.clear()
            r = call()
            assert r.status_code == 200, (name, r.text)
            assert held["peak"] == 1, (name, held)
            assert local(st, ck.path).is_file() or name == "probe segment"  # fetched from the store
        held["peak"] = 0
        held_by.clear()
        r = client.post("/traversals", json={"continue": tid}, headers=auth(ADMIN))  # reads the store's probe keys
        assert r.status_code == 202, r.text
        assert held["peak"] == 1, held
    finally:
        event.remove(engine, "checkout", out)
        event.remove(engine, "checkin", back)


@pytest.mark.slow
@pytest.mark.parametrize("db", ["sqlite", "postgresql"])
def test_mixed_clients_with_real_and_bogus_tokens_get_no_5xx_and_no_hang(db):
    """24 readers, 4 actors, 3 labellers (real and bogus tokens) for 20 s against `curripo serve`: every
    request answered within 10 s, none 5xx, and /health answers after. The freeze this pins down stopped
    SQLite for good within a second (every request hung, /health too)."""
    if db == "sqlite":
        res = bench_mixed(None, seconds=20, timeout_s=10, log=lambda m: None)
    else:
        with pg_database() as url:
            res = bench_mixed(url, seconds=20, timeout_s=10, log=lambda m: None)
    clients = res["clients"]
    assert all(c["hung"] == 0 and c["5xx"] == 0 for c in clients.values()), clients
    assert res["threads_still_running"] == 0
    assert res["health_after"]["status"] == 200, res["health_after"]
    # each kind was really served: the real token's answers, the bogus token's refusals
    assert set(clients["reader/token"]["statuses"]) == {"200"} and clients["reader/token"]["requests"] > 10
    assert set(clients["actor/token"]["statuses"]) == {"200"} and clients["actor/token"]["requests"] > 10
    assert set(clients["labeller/token"]["statuses"]) == {"201"}
    assert all(set(clients[f"{k}/bogus"]["statuses"]) == {"401"} for k in ("reader", "actor", "labeller"))


class DroppingProxy:
    """A TCP proxy to the PostgreSQL server that can go away as a restarting server does: ``down()``
    resets every open connection and refuses new ones until ``up()``."""

    def __init__(self, target: tuple[str, int]):
        self.target = target
        self.port = 0
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self._listener: socket.socket | None = None
        self.up()

    def up(self) -> None:
        ls = socket.socket()
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        ls.bind(("127.0.0.1", self.port))
        ls.listen(64)
        self.port = ls.getsockname()[1]
        self._listener = ls
        threading.Thread(target=self._accept, args=(ls,), daemon=True).start()

    def down(self) -> None:
        if self._listener is not None:
            try:
                self._listener.shutdown(socket.SHUT_RDWR)  # wakes the accept thread (Linux); then no listener
            except OSError:
                pass
            self._listener.close()
            self._listener = None
        with self._lock:
            for s in self._conns:
                try:
                    s.shutdown(socket.SHUT_RDWR)  # wakes the pipe blocked in recv; the peer sees it closed
                    s.close()
                except OSError:
                    pass
            self._conns.clear()

    def _accept(self, ls: socket.socket) -> None:
        while True:
            try:
                client, _ = ls.accept()
            except OSError:
                return
            server = socket.create_connection(self.target)
            with self._lock:
                self._conns += [client, server]
            for a, b in ((client, server), (server, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(a: socket.socket, b: socket.socket) -> None:
        try:
            while data := a.recv(65536):
                b.sendall(data)
        except OSError:
            pass
        for s in (a, b):
            try:
                s.close()
            except OSError:
                pass


def test_while_postgresql_is_away_requests_get_503_with_retry_after_then_recover(data_dir, tmp_path):
    with pg_database() as url:
        head, name = url.rsplit("/", 1)
        host, port = head.rsplit("@", 1)[1].rsplit(":", 1)
        proxy = DroppingProxy((host, int(port)))
        via = f"{head.rsplit(':', 1)[0]}:{proxy.port}/{name}"
        with TestClient(create_app(make_settings(via, data_dir, tmp_path / "artifacts"))) as c:
            uid, tok = make_user(c)
            assert c.get("/users", headers=auth(ADMIN)).status_code == 200
            proxy.down()
            away = [
                c.get("/users", headers=auth(ADMIN)),
                c.get(f"/users/{uid}/preferences", headers=auth(tok)),
                c.post("/users", json={"name": "bob"}, headers=auth(ADMIN)),
                c.post(f"/users/{uid}/act", json={"observation": [0.0] * 17}, headers=auth("unknown-token")),
            ]
            for r in away:
                assert r.status_code == 503, r.text
                assert r.headers["retry-after"] == str(DB_RETRY_AFTER_S)
                assert "database" in r.json()["detail"]
            proxy.up()
            deadline = time.monotonic() + 10
            while (r := c.get("/users", headers=auth(ADMIN))).status_code != 200 and time.monotonic() < deadline:
                time.sleep(0.2)
            assert r.status_code == 200 and [u["name"] for u in r.json()] == ["ann"]  # bob's create was refused
        proxy.down()


def test_a_broken_statement_is_a_500_and_only_an_unavailable_database_a_503(client, tmp_path):
    """503 says "the database is away, retry"; a table gone (a defect, e.g. a migration not run) must
    not hide behind it. And the predicate itself on real SQLite errors: locked past the busy timeout
    is away, a statement on a table that does not exist is not."""
    import sqlite3

    import sqlalchemy as sa

    from app.db import db_unavailable

    uid, tok = make_user(client)
    with client.app.state.engine.begin() as c:
        c.execute(sa.text("ALTER TABLE preference RENAME TO preference_gone"))
    r = client.get(f"/users/{uid}/preferences", headers=auth(tok))
    assert r.status_code == 500 and "retry-after" not in r.headers, r.text

    path = tmp_path / "locked.db"
    eng = sa.create_engine(f"sqlite:///{path}", connect_args={"timeout": 0})
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")
    with pytest.raises(sa.exc.OperationalError) as locked, eng.connect() as c:
        c.execute(sa.text("CREATE TABLE t (x INTEGER)"))
    holder.execute("ROLLBACK")
    holder.close()
    with pytest.raises(sa.exc.OperationalError) as missing, eng.connect() as c:
        c.execute(sa.text("SELECT * FROM no_such_table"))
    eng.dispose()
    assert db_unavailable(locked.value) and not db_unavailable(missing.value)
