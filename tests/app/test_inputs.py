"""What every route takes: integers the database's columns hold, text without control characters, and
the service's own 422 answers in the one documented shape (issue 12, defects 1, 3 and 7)."""

from __future__ import annotations

from conftest import ADMIN, auth, count, make_user

from app.models import DB_INT_MAX, Job, Preference, TraversalParams, TraversalRun, User

HUGE = (DB_INT_MAX + 1, 2**63, 2**64, 10**30)
"""Beyond PostgreSQL's integer (2**31 - 1), beyond SQLite's (2**63 - 1), and beyond any."""


def test_ids_beyond_an_integer_column_answer_422_never_500_on_both_databases(client):
    """Path ids, offsets, a preference's query_id and training's user_ids: the example of the issue is
    GET /jobs/2147483648 with the admin token on PostgreSQL, a 500 before."""
    uid, tok = make_user(client)
    admin, user = auth(ADMIN), auth(tok)
    for n in HUGE:
        for method, path, headers in (
            ("GET", f"/users/{n}", admin),
            ("GET", f"/jobs/{n}", admin),
            ("POST", f"/jobs/{n}/cancel", admin),
            ("GET", f"/traversals/{n}", admin),
            ("GET", f"/segments/{n}", user),
            ("GET", f"/checkpoints/{n}/weights", user),
            ("GET", f"/users/{n}/label-link", admin),
            ("GET", f"/users/{n}/policy", admin),
            ("GET", f"/users/{n}/preferences", admin),
            ("GET", f"/users/{n}/queries/next", user),
            ("GET", f"/users/{uid}/preferences?offset={n}", admin),
        ):
            r = client.request(method, path, headers=headers)
            assert r.status_code == 422, (method, path, r.status_code, r.text)
        for path, body in (
            (f"/users/{uid}/preferences", {"query_id": n, "choice": "a"}),
            (f"/users/{uid}/preferences", {"items": [{"query_id": n, "choice": "a"}]}),
            (f"/users/{n}/preferences", {"query_id": 1, "choice": "a"}),
            (f"/users/{n}/act", {"observation": [0.0] * 17}),
            ("/reward-models/train", {"user_ids": [n]}),
            ("/reward-models/train", {"user_ids": [uid, n]}),
        ):
            r = client.post(path, json=body, headers=user if path.startswith("/users") else admin)
            assert r.status_code == 422, (path, body, r.status_code, r.text)
    for path in ("/users/0", "/jobs/-1", "/traversals/0"):  # no row has such an id either
        assert client.get(path, headers=admin).status_code == 422, path
    assert client.get(f"/jobs/{DB_INT_MAX}", headers=admin).status_code == 404  # the largest id is just unknown
    assert client.get(f"/users/{DB_INT_MAX}", headers=admin).status_code == 404
    assert count(client, Preference) == 0 and count(client, Job) == 0


def test_every_id_input_of_the_openapi_document_declares_the_integer_columns_bounds(client):
    doc = client.get("/openapi.json").json()
    ids = []
    for path, ops in doc["paths"].items():
        for op in ops.values():
            for p in op.get("parameters", []):
                if p["name"].endswith("_id") or p["name"] == "offset":
                    ids.append((path, p["name"], p["schema"]))
    assert len(ids) >= 14, ids
    for path, name, schema in ids:
        assert schema["type"] == "integer" and schema["maximum"] == DB_INT_MAX, (path, name, schema)
        assert schema["minimum"] == (0 if name == "offset" else 1), (path, name, schema)
    schemas = doc["components"]["schemas"]
    assert schemas["PreferenceItem"]["properties"]["query_id"]["maximum"] == DB_INT_MAX
    assert schemas["TrainBody"]["properties"]["user_ids"]["anyOf"][0]["items"]["maximum"] == DB_INT_MAX


def test_a_labelling_code_that_is_not_url_safe_base64_is_refused_with_422(client):
    for code in ("\u0000" * 10, "abcdefgh\n", "é" * 10, "a b c d e f", "<script>x"):
        r = client.post("/label/session", json={"code": code})
        assert r.status_code == 422, (code, r.text)
    r = client.post(
        "/label/session", content=b'{"code": "\\ud800abcdefgh"}', headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 422, r.text  # a lone surrogate (unhashable): 422, not 500
    assert client.post("/label/session", json={"code": "a" * 20}).status_code == 401  # well-formed, unknown


def test_the_services_own_422s_take_the_shape_of_fastapis_validation_errors(client):
    """One documented shape for every 422: {"detail": [{"loc": [...], "msg": "...", "type": "..."}]}, also
    where the check needs the task, the policy or the database (not a model)."""
    uid, tok = make_user(client)
    answers = [
        client.post(
            "/users",
            json={"name": "bot", "scripted": {"target": [1.0, 2.0], "eta": [0.5, 1.0], "bandwidth": 1.0}},
            headers=auth(ADMIN),
        ),
        client.post("/reward-models/train", json={"user_ids": [uid]}, headers=auth(ADMIN)),
        client.post("/reward-models/train", json={}, headers=auth(ADMIN)),
        client.post("/traversals", json={"params": {"beta": 101.0}}, headers=auth(ADMIN)),
        client.post(f"/users/{uid}/preferences", json={"items": []}, headers=auth(tok)),
        client.post(f"/users/{uid}/preferences", json={"query_id": 1}, headers=auth(tok)),
        client.post("/users", json={"name": "a\u0000b"}, headers=auth(ADMIN)),
    ]
    for r in answers:
        assert r.status_code == 422, r.text
        errors = r.json()["detail"]
        assert isinstance(errors, list) and errors, r.text
        for e in errors:
            assert isinstance(e["loc"], list) and e["loc"][0] in ("body", "query", "path"), r.text
            assert isinstance(e["msg"], str) and isinstance(e["type"], str), r.text
    assert count(client, User) == 1


def _body_schema(doc: dict, path: str) -> dict:
    """The request body's schema of POST ``path``, as a document of its own (its $refs resolve)."""
    body = doc["paths"][path]["post"]["requestBody"]["content"]["application/json"]["schema"]
    return {**body, "components": doc["components"]}


def test_the_openapi_document_refuses_every_body_the_service_refuses(client):
    """A client generated from the schema must refuse what the service answers 422: each body below was
    accepted by the schema once (issue 18) and refused by the service."""
    import jsonschema_rs

    doc = client.get("/openapi.json").json()
    uid, tok = make_user(client)
    one = [0.0] * 17
    cases = [
        ("/reward-models/train", "/reward-models/train", ADMIN, {"user_ids": []}),
        ("/users/{user_id}/preferences", f"/users/{uid}/preferences", tok, {}),
        ("/users/{user_id}/preferences", f"/users/{uid}/preferences", tok, {"query_id": 1, "items": []}),
        ("/users/{user_id}/act", f"/users/{uid}/act", tok, {"observation": [], "observations": []}),
        ("/users/{user_id}/act", f"/users/{uid}/act", tok, {}),
        ("/users/{user_id}/act", f"/users/{uid}/act", tok, {"observation": one, "observations": [one]}),
        ("/traversals", "/traversals", ADMIN, {"params": {"c_lo": 5.0}}),
        ("/traversals", "/traversals", ADMIN, {"params": {"on_empty": "wait"}}),
        ("/traversals", "/traversals", ADMIN, {"params": {"stage_steps": 0}}),
        ("/users", "/users", ADMIN, {"name": "x", "scripted": {"target": [1.0, 2.0], "eta": [0.5], "bandwidth": 1.0}}),
        ("/users", "/users", ADMIN, {"name": "x", "scripted": {"target": [1.0], "eta": [5e-324], "bandwidth": 1.0}}),
        ("/users", "/users", ADMIN, {"name": "x", "scripted": {"target": [1.0], "eta": [0.5], "bandwidth": 5e-324}}),
    ]
    for template, path, token, body in cases:
        assert not jsonschema_rs.is_valid(_body_schema(doc, template), body), (template, body)
        r = client.post(path, json=body, headers=auth(token))
        assert r.status_code == 422, (template, body, r.status_code, r.text)
    # an observation of the wrong length (the service answers 422 once the user is served: test_act.py)
    assert not jsonschema_rs.is_valid(_body_schema(doc, "/users/{user_id}/act"), {"observation": [0.0] * 16})
    # and what it states as valid, it takes (the /act user has no policy yet: 404, not 422)
    ok = [
        ("/users", "/users", ADMIN, {"name": "y", "scripted": {"target": [1.0], "eta": [0.5], "bandwidth": 1.0}}, 201),
        ("/users/{user_id}/act", f"/users/{uid}/act", tok, {"observation": one}, 404),
    ]
    for template, path, token, body, code in ok:
        assert jsonschema_rs.is_valid(_body_schema(doc, template), body), (template, body)
        assert client.post(path, json=body, headers=auth(token)).status_code == code, (template, body)
    assert count(client, User) == 2  # the refused creates wrote nothing


def test_an_integral_float_is_taken_as_the_integer_json_schema_says_it_is(client):
    """JSON Schema's ``integer`` holds 7.0, so a generated client may send it; a fraction stays refused."""
    uid, tok = make_user(client)
    q = client.get(f"/users/{uid}/queries/next", headers=auth(tok)).json()["query_id"]
    r = client.post(f"/users/{uid}/preferences", json={"query_id": float(q), "choice": "a"}, headers=auth(tok))
    assert r.status_code == 201, r.text
    r = client.post(f"/users/{uid}/preferences", json={"query_id": q + 0.5, "choice": "a"}, headers=auth(tok))
    assert r.status_code == 422
    r = client.post(f"/users/{uid}/preferences", json={"query_id": str(q), "choice": "a"}, headers=auth(tok))
    assert r.status_code == 422  # strict still: a string is not a number


def test_a_405_names_every_method_its_path_serves(client):
    """Starlette's 405 named the first route's methods only (OPTIONS /users -> allow: POST, though GET
    /users exists too)."""
    for method, path, allow in (
        ("OPTIONS", "/users", "GET, POST"),
        ("DELETE", "/users/1/preferences", "GET, POST"),
        ("PUT", "/traversals", "GET, POST"),
        ("PATCH", "/users/1", "GET"),
        ("GET", "/users/1/act", "POST"),
    ):
        r = client.request(method, path, headers=auth(ADMIN))
        assert r.status_code == 405 and r.headers["allow"] == allow, (method, path, r.headers.get("allow"))


def test_a_traversal_that_could_run_more_env_steps_than_its_column_holds_is_refused_and_writes_nothing(client):
    """Each field in range, together past it: a traversal stops once past its budget, by up to a round of
    stages, and its env_steps is an integer column (PostgreSQL's UPDATE overflowed after the stages ran)."""
    before = count(client, TraversalRun), count(client, Job)
    big = {"budget_steps": DB_INT_MAX, "stage_steps": 2**30, "parallel": 2}
    r = client.post("/traversals", json={"params": big}, headers=auth(ADMIN))
    assert r.status_code == 422 and "env steps must stay within" in r.text, r.text
    edge = {"budget_steps": DB_INT_MAX - 3 * 1000, "stage_steps": 1000, "parallel": 2}  # exactly the most it holds
    assert TraversalParams.model_validate(edge).config().budget_steps == DB_INT_MAX - 3000
    assert (count(client, TraversalRun), count(client, Job)) == before
