"""Users: who may create and read them, their names, scripted users' profiles, the labelling link."""

from __future__ import annotations

import threading

import pytest
from conftest import ADMIN, PROFILE, auth, count, detail, make_user
from sqlmodel import Session, col, select

from app.api.routes.health import THREAD_NAME
from app.models import User


def test_creating_a_user_needs_the_admin_token(client):
    assert client.post("/users", json={"name": "x"}).status_code == 401
    assert client.post("/users", json={"name": "x"}, headers=auth("nope")).status_code == 401
    _, tok = make_user(client, "a")
    assert client.post("/users", json={"name": "x"}, headers=auth(tok)).status_code == 403
    assert count(client, User) == 1


def test_a_user_reads_itself_the_admin_reads_anyone_and_another_users_id_reads_like_an_unknown_one(client):
    (a, ta), (_, tb) = make_user(client, "a"), make_user(client, "b")
    assert client.get(f"/users/{a}", headers=auth(ta)).status_code == 200
    assert client.get(f"/users/{a}", headers=auth(ADMIN)).status_code == 200
    other = client.get(f"/users/{a}", headers=auth(tb))
    unknown = client.get("/users/999999", headers=auth(tb))
    assert other.status_code == unknown.status_code == 404


def test_the_user_list_is_the_admins_with_every_users_label_count(client):
    (a, ta), (b, _) = make_user(client, "a"), make_user(client, "b")
    assert client.get("/users", headers=auth(ta)).status_code == 403
    assert client.get("/users").status_code == 401
    listed = client.get("/users", headers=auth(ADMIN)).json()
    assert [u["id"] for u in listed] == [a, b] and listed[0]["label_count"] == 0


def test_a_label_link_is_made_by_the_admin_only(client):
    a, ta = make_user(client, "a")
    assert client.get(f"/users/{a}/label-link", headers=auth(ta)).status_code == 403
    link = client.get(f"/users/{a}/label-link", headers=auth(ADMIN)).json()
    assert "/label#code=" in link["url"]
    assert link["expires_at"].endswith(("Z", "+00:00"))  # an explicit UTC offset
    assert client.get("/users/999999/label-link", headers=auth(ADMIN)).status_code == 404


def test_a_non_ascii_bearer_token_is_refused_with_401_not_500(client):
    for token in ("é", "tök€n", "\u00ff" * 40):
        for path in ("/users", "/jobs"):
            r = client.get(path, headers={"Authorization": f"Bearer {token}".encode()})
            assert r.status_code == 401, (token, path, r.text)
    uid, _ = make_user(client)
    r = client.post(
        f"/users/{uid}/act", json={"observation": [0.0] * 17}, headers={"Authorization": "Bearer é".encode()}
    )
    assert r.status_code == 401


CONTROL_NAMES = ["a\u0000b", "\u0000", "tab\there", "new\nline", "cr\r", "bell\u0007", "\u007f", "c1\u0085", "\u001b"]


def test_a_name_with_a_control_character_is_refused_with_422_on_both_databases(client):
    for name in CONTROL_NAMES:  # PostgreSQL refuses NUL in text (it was a 500 there); none is a name
        r = client.post("/users", json={"name": name}, headers=auth(ADMIN))
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "name"], (name, r.text)
    assert count(client, User) == 0


def test_a_name_with_a_lone_surrogate_is_refused_with_422(client):
    r = client.post(
        "/users", content=b'{"name": "a\\ud800b"}', headers={**auth(ADMIN), "Content-Type": "application/json"}
    )
    assert r.status_code == 422, r.text
    assert count(client, User) == 0


def test_a_name_in_any_script_with_emoji_and_spaces_is_stored_as_given(client):
    name = "Zoë 李 مريم 🤖 ann-marie o'neil"
    uid, tok = make_user(client, name)
    assert client.get(f"/users/{uid}", headers=auth(tok)).json()["name"] == name
    assert client.post("/users", json={"name": ""}, headers=auth(ADMIN)).status_code == 422
    assert client.post("/users", json={"name": "x" * 201}, headers=auth(ADMIN)).status_code == 422


def test_scripted_user_with_a_bad_profile_answers_422_and_writes_nothing(client):
    bad = [
        {"target": [1.0, 2.0], "eta": [0.5, 0.5], "bandwidth": 1.0},  # hc-1d has one feature
        {"target": [1.0], "eta": [0.5, 0.5], "bandwidth": 1.0},
        {"target": [], "eta": [], "bandwidth": 1.0},
        {"target": [101.0], "eta": [0.5], "bandwidth": 1.0},
        {"target": [-101.0], "eta": [0.5], "bandwidth": 1.0},
        {"target": [1.0], "eta": [0.0], "bandwidth": 1.0},
        {"target": [1.0], "eta": [-0.5], "bandwidth": 1.0},
        {"target": [1.0], "eta": [101.0], "bandwidth": 1.0},
        {"target": [1.0], "eta": [0.5], "bandwidth": 0.0},
        {"target": [1.0], "eta": [0.5], "bandwidth": 101.0},
        {"target": ["1.0"], "eta": [0.5], "bandwidth": 1.0},
        {"target": [True], "eta": [0.5], "bandwidth": 1.0},
        {"target": [1.0], "eta": [0.5], "bandwidth": "1"},
        {"target": 1.0, "eta": [0.5], "bandwidth": 1.0},
        {"target": [1.0], "eta": [0.5]},
        {"target": [1.0], "eta": [0.5], "bandwidth": 1.0, "extra": 1},
        {"target": [1.0] * 17, "eta": [0.5] * 17, "bandwidth": 1.0},
        "oracle",
        [1.0],
    ]
    for prof in bad:
        r = client.post("/users", json={"name": "bot", "scripted": prof}, headers=auth(ADMIN))
        assert r.status_code == 422 and "detail" in r.json(), (prof, r.text)
    for x in ("NaN", "Infinity", "-Infinity"):  # JSON's extensions that Python's parser accepts
        for t, e, b in ((x, "0.5", "1.0"), ("1.0", x, "1.0"), ("1.0", "0.5", x)):
            raw = f'{{"name": "bot", "scripted": {{"target": [{t}], "eta": [{e}], "bandwidth": {b}}}}}'
            r = client.post("/users", content=raw.encode(), headers={**auth(ADMIN), "Content-Type": "application/json"})
            assert r.status_code == 422, (raw, r.text)
    r = client.post(
        "/users",
        json={"name": "bot", "scripted": {**PROFILE, "target": [1.0, 2.0], "eta": [0.5, 1]}},
        headers=auth(ADMIN),
    )
    assert "1 value(s) each" in detail(r) and "velocity" in detail(r), r.text
    assert r.json()["detail"][0]["loc"] == ["body", "scripted"]  # the service's own 422, in the documented shape
    assert count(client, User) == 0  # nothing written by a rejected request
    _, tok = make_user(client, "ann")  # a user may not create users, scripted or not
    assert client.post("/users", json={"name": "x", "scripted": PROFILE}, headers=auth(tok)).status_code == 403
    assert count(client, User) == 1


def test_a_scripted_user_shows_as_scripted_and_its_profile_only_to_the_admin(client):
    bot, tok = make_user(client, "bot", {"target": [2], "eta": [0.5], "bandwidth": 1})  # JSON integers are numbers too
    person, _ = make_user(client, "ann")
    admin_view = client.get(f"/users/{bot}", headers=auth(ADMIN)).json()
    assert admin_view["scripted"] is True
    assert admin_view["profile"] == {"target": [2.0], "eta": [0.5], "bandwidth": 1.0}
    own = client.get(f"/users/{bot}", headers=auth(tok)).json()
    assert own["scripted"] is True and own["profile"] is None
    listed = {u["id"]: u for u in client.get("/users", headers=auth(ADMIN)).json()}
    assert listed[bot]["profile"] == admin_view["profile"]
    assert listed[person]["scripted"] is False and listed[person]["profile"] is None
    with Session(client.app.state.engine) as s:  # a person's profile is SQL NULL, not a JSON null
        assert s.exec(select(User.id).where(col(User.scripted).is_(None))).all() == [person]


@pytest.mark.pg_slow  # a training and a traversal: PostgreSQL in the slow tier
def test_the_users_list_is_paged_read_in_a_fixed_number_of_queries_and_says_what_each_user_page_says(client):
    """GET /users answers each user as GET /users/{id} does (labels, latest model, policy), in pages (limit,
    offset; out-of-range ones refused) that say the total, and its query count does not grow with the users it
    lists (it made three per user)."""
    from conftest import label, train_and_traverse
    from sqlalchemy import event

    first = [make_user(client, f"u{i}") for i in range(3)]
    for uid, tok in first[:2]:
        label(client, uid, tok, 6, 1.0)
    train_and_traverse(client)  # two with a model and a policy, one with neither
    statements: list[str] = []

    def seen(conn, cursor, statement, *rest):
        # the request's statements only: the health monitor's thread reads the job table on its own beat, and one
        # of its reads landing inside a listing made the counts differ by one (CI, PostgreSQL: 6 against 5)
        if threading.current_thread().name != THREAD_NAME:
            statements.append(statement)

    engine = client.app.state.engine

    def queries_of_list() -> tuple[int, list[dict]]:
        statements.clear()
        event.listen(engine, "before_cursor_execute", seen)
        try:
            r = client.get("/users", headers=auth(ADMIN))
        finally:
            event.remove(engine, "before_cursor_execute", seen)
        assert r.status_code == 200, r.text
        return len(statements), r.json()

    few, listed = queries_of_list()
    for u in listed:
        assert u == client.get(f"/users/{u['id']}", headers=auth(ADMIN)).json()
    assert [u["reward_model"] is not None for u in listed] == [True, True, False]
    assert [u["policy"] is not None for u in listed] == [True, True, False]
    for i in range(9):
        make_user(client, f"v{i}")
    many, listed = queries_of_list()
    assert len(listed) == 12 and many == few, (few, many)
    ids = [u["id"] for u in listed]
    r = client.get("/users", params={"limit": 2, "offset": 1}, headers=auth(ADMIN))
    assert [u["id"] for u in r.json()] == ids[1:3]
    assert r.headers["X-Total-Count"] == "12"  # a page says how many there are in all (the dashboard shows it)
    assert client.get("/users", params={"offset": 20}, headers=auth(ADMIN)).headers["X-Total-Count"] == "12"
    for bad in ({"limit": 0}, {"limit": 1001}, {"offset": -1}, {"offset": 2**31}):
        assert client.get("/users", params=bad, headers=auth(ADMIN)).status_code == 422, bad
