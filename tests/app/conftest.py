"""Real parts: a SQLite file per test, or a fresh database on the PostgreSQL server at 127.0.0.1:5432
per test session (dropped after); the tiny pool built once by the core; the app through TestClient."""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings
from curripo_core.pool import build_pool

PG_ADMIN = os.environ.get("CURRIPO_TEST_PG", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
ADMIN = "admin-test-token"


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("svc-data")
    build_pool("hc-1d", "tiny", d)
    return d


@pytest.fixture(scope="session")
def pg_url():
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
    yield PG_ADMIN.rsplit("/", 1)[0] + f"/{name}"
    with admin.connect() as c:
        c.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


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


@pytest.fixture
def settings(db_url, data_dir, tmp_path) -> Settings:
    return Settings(
        data_dir=data_dir,
        artifact_dir=tmp_path / "artifacts",
        database_url=db_url,
        task="hc-1d",
        pool_profile="tiny",
        admin_token=ADMIN,
        max_batch=64,
    )


@pytest.fixture
def client(settings):
    app = create_app(settings)
    with TestClient(app) as c:
        yield c


def auth(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}
