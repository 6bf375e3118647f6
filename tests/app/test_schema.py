"""The OpenAPI document against the service itself: schemathesis generates requests from every operation
(as the admin and as a user) and checks that none answers 5xx, that every answer's status code is
declared, and that every JSON answer conforms to its declared schema (issue 12, defect 7).

In-process (ASGI) on a SQLite file with the tiny pool, seeded with a labelled, trained and served user so
that the reads have rows to answer with. Bounded: ``MAX_EXAMPLES`` generated cases per operation (plus
schemathesis's examples and boundary-value coverage cases), derandomised, no example database."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
import schemathesis
from conftest import ADMIN, TINY, auth, label, make_settings, make_user, run_worker
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error, response_schema_conformance, status_code_conformance

from app.main import create_app
from app.settings import Settings

MAX_EXAMPLES = 40
CHECKS = [not_a_server_error, status_code_conformance, response_schema_conformance]


class Deferred:
    """The ASGI app schemathesis calls: it forwards to the seeded service a fixture builds (schemathesis's
    pytest integration wants its schema at import; its lazy ``from_fixture`` fails on pytest 9)."""

    app = None

    async def __call__(self, scope, receive, send):
        assert self.app is not None, "the seeded fixture sets the service before a request is made"
        await self.app(scope, receive, send)


def openapi_document() -> dict:
    """The service's own OpenAPI document (from an app that is never started: no database, no pool)."""
    with tempfile.TemporaryDirectory() as d:
        st = Settings(data_dir=Path(d), database_url=f"sqlite:///{d}/doc.db", pool_profile="tiny", admin_token=ADMIN)
        return create_app(st, migrate=False).openapi()


SERVICE = Deferred()
schema = schemathesis.openapi.from_dict(openapi_document())
schema.app = SERVICE


@pytest.fixture(scope="module")
def user_token(data_dir, tmp_path_factory) -> str:
    """Seeds the service (a labelled, trained and served user) and hands it to SERVICE; that user's token.
    Its lifespan is left to schemathesis, which starts the app it calls."""
    tmp = tmp_path_factory.mktemp("schemathesis")
    app = create_app(make_settings(f"sqlite:///{tmp / 'curripo.db'}", data_dir, tmp / "artifacts"))
    seed = TestClient(app)  # no `with`: no lifespan here
    uid, tok = make_user(seed, "ann")
    label(seed, uid, tok, 6, 0.5)
    assert seed.post("/reward-models/train", json={}, headers=auth(ADMIN)).status_code == 202
    run_worker(seed)
    r = seed.post("/traversals", json={"params": {**TINY, "budget_steps": 2048}}, headers=auth(ADMIN))
    assert r.status_code == 202, r.text
    run_worker(seed)
    SERVICE.app = app
    return tok


@schema.parametrize()
@settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=list(HealthCheck),
)
def test_every_operation_answers_as_its_openapi_document_declares(case, user_token):
    for token in (ADMIN, user_token):
        case.call_and_validate(headers={"Authorization": f"Bearer {token}"}, checks=CHECKS)
