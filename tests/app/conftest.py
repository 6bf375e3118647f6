"""Real parts: a SQLite file per test, or a fresh database on the PostgreSQL server at 127.0.0.1:5432
per test session (dropped after); the tiny pool built once by the core; the app through TestClient.

Helpers the API tests share: users over HTTP, a scripted labeller, the worker run in-process, and
``served``: one service per database, trained and traversed once per session, for the tests that only
read what a finished traversal serves (wake, policies, actions, weights)."""

from __future__ import annotations

import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlmodel import Session, func, select

from app.executors import Executors
from app.jobs import work_loop
from app.main import create_app
from app.pool_state import PoolState
from app.settings import Settings
from curripo_core.pool import build_pool

PG_ADMIN = os.environ.get("CURRIPO_TEST_PG", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
ADMIN = "admin-test-token"
TINY = {"stage_steps": 2048, "budget_steps": 4096, "probe_episodes": 2, "probe_steps": 100, "c_lo": 0.0}
# (tests that count stages against budgets and read competence from a few labels keep the paper's start and a
# plain mean: a race costs two PPO rollouts at this size, and five models trained on 8 labels disagree widely;
# the service's own defaults, race and the lower bound, are tested where a traversal asks for none)
TINY.update(start_rule="best", lcb_kappa=0.0)
"""A traversal of two tiny stages (seconds)."""
PROFILE = {"target": [1.0], "eta": [0.5], "bandwidth": 1.0}  # hc-1d: one feature (velocity)


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("svc-data")
    build_pool("hc-1d", "tiny", d)
    return d


@contextmanager
def pg_database() -> Iterator[str]:
    """A fresh database on the PostgreSQL server (its URL), dropped after; skips (fails under CI) without one."""
    import sqlalchemy as sa

    name = f"curripo_test_{uuid.uuid4().hex[:10]}"
    admin = sa.create_engine(PG_ADMIN, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as c:
            c.execute(sa.text(f'CREATE DATABASE "{name}"'))
    except sa.exc.OperationalError as e:  # pragma: no cover - no server answers
        reason = f"no PostgreSQL server answers at {PG_ADMIN} ({type(e.orig).__name__})"
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(f"{reason}; CI runs the PostgreSQL half of the tests, so this is an error")
        pytest.skip(f"{reason}: the PostgreSQL half of the tests skips (set CURRIPO_TEST_PG, or CI=true to fail)")
    try:
        yield PG_ADMIN.rsplit("/", 1)[0] + f"/{name}"
    finally:
        with admin.connect() as c:
            c.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture(scope="session")
def pg_url():
    with pg_database() as url:
        yield url


def _reset_pg(url: str) -> None:
    import sqlalchemy as sa

    eng = sa.create_engine(url)
    with eng.begin() as c:
        c.execute(sa.text("DROP SCHEMA public CASCADE"))
        c.execute(sa.text("CREATE SCHEMA public"))
    eng.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'curripo.db'}"
    url = request.getfixturevalue("pg_url")
    _reset_pg(url)
    return url


def make_settings(db_url: str, data_dir: Path, artifacts: Path) -> Settings:
    return Settings(
        data_dir=data_dir,
        artifact_dir=artifacts,
        database_url=db_url,
        task="hc-1d",
        pool_profile="tiny",
        admin_token=ADMIN,
        max_batch=64,
        reward_ensemble=2,  # a real ensemble at the least cost (the service's 5 runs in the process tests)
    )


@pytest.fixture
def settings(db_url, data_dir, tmp_path) -> Settings:
    return make_settings(db_url, data_dir, tmp_path / "artifacts")


@pytest.fixture
def client(settings):
    app = create_app(settings)
    with TestClient(app) as c:
        yield c


@pytest.fixture
def unbuilt_client(db_url, tmp_path):
    """The service before its behaviour pool exists (an empty data directory: its build job is queued)."""
    st = Settings(data_dir=tmp_path / "empty", database_url=db_url, pool_profile="tiny", admin_token=ADMIN)
    with TestClient(create_app(st)) as c:
        yield c


@pytest.fixture(scope="session", params=["sqlite", "postgresql"])
def served(request, data_dir, tmp_path_factory):
    """One service per database, trained and traversed once (two people, ann wants velocity 0 and bob 1,
    12 labels each; the TINY traversal): SimpleNamespace(client, users=[(id, token), ...], traversal_id).
    Tests on it only read (and call /act): it is shared by every test of the session."""
    tmp = tmp_path_factory.mktemp(f"served-{request.param}")
    with pg_database() if request.param == "postgresql" else _sqlite_url(tmp / "curripo.db") as url:
        with TestClient(create_app(make_settings(url, data_dir, tmp / "artifacts"))) as c:
            users = [make_user(c, n) for n in ("ann", "bob")]
            for (uid, tok), target in zip(users, (0.0, 1.0)):
                label(c, uid, tok, 12, target)
            yield SimpleNamespace(client=c, users=users, traversal_id=train_and_traverse(c))


@contextmanager
def _sqlite_url(path: Path) -> Iterator[str]:
    yield f"sqlite:///{path}"


def auth(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def run_worker(client) -> None:
    """Run every queued job in this process, to the end."""
    app = client.app
    st = app.state.settings
    work_loop(app.state.engine, Executors(st, app.state.engine, PoolState(st, app.state.engine)).table(), once=True)


def forget_artifact(client, path) -> None:
    """Remove a file here and from the artifact store: what a file of a row from before the store, removed by
    hand, looks like to the service."""
    from app.models import Artifact
    from app.store import key_of

    key = key_of(client.app.state.settings, path)
    Path(path).unlink()
    with Session(client.app.state.engine) as s:
        row = s.get(Artifact, key)
        assert row is not None, key
        s.delete(row)
        s.commit()


def make_user(client, name="ann", scripted: dict | None = None) -> tuple[int, str]:
    r = client.post(
        "/users", json={"name": name} if scripted is None else {"name": name, "scripted": scripted}, headers=auth(ADMIN)
    )
    assert r.status_code == 201, r.text
    return r.json()["id"], r.json()["token"]


def label(client, uid, token, n, target):
    """A scripted oracle over HTTP: prefers the segment whose mean velocity is nearer its target."""
    for _ in range(n):
        q = client.get(f"/users/{uid}/queries/next", headers=auth(token))
        assert q.status_code == 200, q.text
        a, b = q.json()["segments"]
        va = np.mean([f[0] for f in client.get(f"/segments/{a}", headers=auth(token)).json()["features"]])
        vb = np.mean([f[0] for f in client.get(f"/segments/{b}", headers=auth(token)).json()["features"]])
        choice = "a" if abs(va - target) < abs(vb - target) else "b"
        r = client.post(
            f"/users/{uid}/preferences", json={"query_id": q.json()["query_id"], "choice": choice}, headers=auth(token)
        )
        assert r.status_code == 201, r.text


def count(client, model) -> int:
    with Session(client.app.state.engine) as s:
        return s.exec(select(func.count()).select_from(model)).one()


def train_and_traverse(client, params: dict | None = None) -> int:
    """Train every labelled user and run a traversal over their bank in this process; its id."""
    assert client.post("/reward-models/train", json={}, headers=auth(ADMIN)).status_code == 202
    run_worker(client)
    r = client.post("/traversals", json={"params": params or TINY}, headers=auth(ADMIN))
    assert r.status_code == 202, r.text
    run_worker(client)
    return r.json()["traversal_id"]


def detail(r) -> str:
    """A refusal's words: ``detail`` itself (4xx but 422), or the messages of a 422's errors, joined."""
    d = r.json()["detail"]
    return d if isinstance(d, str) else "; ".join(e["msg"] for e in d)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def threaded_server(config) -> Iterator:
    """A uvicorn server of this ``uvicorn.Config`` in a thread, yielded once it listens; stopped on exit."""
    import uvicorn

    server = uvicorn.Server(config)
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline and t.is_alive(), "uvicorn did not start"
        time.sleep(0.02)
    try:
        yield server
    finally:
        server.should_exit = True
        t.join(15)


@contextmanager
def live_server(app):
    """The app under a real uvicorn server in a thread (lifespan included), as ``serve`` configures it (the /act
    protocol included); yields its port."""
    from app.main import server_config

    port = free_port()
    with threaded_server(server_config(app, "127.0.0.1", port)):
        yield port


@pytest.hookimpl(tryfirst=True)  # before pytest's own -m selection reads the marks
def pytest_collection_modifyitems(config, items):
    """A test marked ``pg_slow`` runs on SQLite in the fast tier and on PostgreSQL in the slow tier (CI runs
    both): the long process flows (several trainings and traversals) whose database logic lighter tests pin
    on both databases."""
    for item in items:
        spec = getattr(item, "callspec", None)
        if item.get_closest_marker("pg_slow") and spec is not None and spec.params.get("db_url") == "postgresql":
            item.add_marker(pytest.mark.slow)
