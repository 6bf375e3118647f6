"""The service through real HTTP handling (TestClient), on a SQLite file and on PostgreSQL."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ADMIN, auth
from sqlmodel import Session, func, select

from app.executors import Executors
from app.jobs import work_loop
from app.models import Job, Preference, Query, User
from app.pool_state import PoolState

TINY = {"stage_steps": 2048, "budget_steps": 4096, "probe_episodes": 2, "probe_steps": 100, "c_lo": 0.0}


def run_worker(client) -> None:
    app = client.app
    st = app.state.settings
    work_loop(app.state.engine, Executors(st, app.state.engine, PoolState(st)).table(), once=True)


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


def test_whole_flow(client):
    h = client.get("/health").json()
    assert h["db"] == "ok" and h["pool"]["ready"] is True and h["version"]
    users = [make_user(client, n) for n in ("ann", "bob")]
    for (uid, tok), target in zip(users, (0.0, 1.0)):
        label(client, uid, tok, 12, target)
    uid, tok = users[0]
    me = client.get(f"/users/{uid}", headers=auth(tok)).json()
    assert me["label_count"] == 12 and me["reward_model"] is None and me["policy"] is None

    r = client.post("/reward-models/train", json={}, headers=auth(ADMIN))
    assert r.status_code == 202, r.text
    job = r.json()["job_id"]
    assert client.get(f"/jobs/{job}", headers=auth(ADMIN)).json()["status"] == "queued"
    run_worker(client)
    j = client.get(f"/jobs/{job}", headers=auth(ADMIN)).json()
    assert j["status"] == "succeeded" and j["progress"] == 1.0, j
    me = client.get(f"/users/{uid}", headers=auth(tok)).json()
    assert me["reward_model"]["version"] == 1 and 0 <= me["reward_model"]["accuracy"] <= 1

    r = client.post("/traversals", json={"params": TINY}, headers=auth(ADMIN))
    assert r.status_code == 202, r.text
    tid, job = r.json()["traversal_id"], r.json()["job_id"]
    run_worker(client)
    assert client.get(f"/jobs/{job}", headers=auth(ADMIN)).json()["status"] == "succeeded"
    t = client.get(f"/traversals/{tid}", headers=auth(ADMIN)).json()
    assert t["stop_reason"] == "budget" and t["stage_count"] == 2 and len(t["wake"]) == 3
    assert t["wake"][0]["parent_id"] is None
    seen = set()
    for node in t["wake"]:  # a tree in creation order
        assert node["parent_id"] is None or node["parent_id"] in seen
        seen.add(node["checkpoint_id"])
    assert set(t["coverage"]) == {str(u) for u, _ in users}

    pol = client.get(f"/users/{uid}/policy", headers=auth(tok)).json()
    assert pol["traversal_id"] == tid and pol["obs_dim"] == 17 and pol["act_dim"] == 6
    # served = the argmax of this user's competence over the wake (Eq. serve)
    assert pol["competence"] == pytest.approx(t["coverage"][str(uid)])
    obs = np.zeros(17).tolist()
    a = client.post(f"/users/{uid}/act", json={"observation": obs}, headers=auth(tok))
    assert a.status_code == 200 and len(a.json()["action"]) == 6
    b = client.post(f"/users/{uid}/act", json={"observations": [obs, obs]}, headers=auth(tok)).json()
    assert b["actions"][0] == pytest.approx(a.json()["action"], abs=1e-5)  # deterministic by default
    w = client.get(f"/checkpoints/{pol['checkpoint_id']}/weights", headers=auth(tok))
    assert w.status_code == 200 and len(w.content) > 1000
    m = client.get("/metrics", headers=auth(ADMIN)).text
    assert "curripo_requests_total" in m and 'curripo_jobs{status="succeeded"} 2.0' in m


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


def test_auth(client):
    (a, ta), (b, tb) = make_user(client, "a"), make_user(client, "b")
    assert client.post("/users", json={"name": "x"}).status_code == 401
    assert client.post("/users", json={"name": "x"}, headers=auth("nope")).status_code == 401
    assert client.post("/users", json={"name": "x"}, headers=auth(ta)).status_code == 403
    assert client.get(f"/users/{a}", headers=auth(ta)).status_code == 200
    assert client.get(f"/users/{a}", headers=auth(ADMIN)).status_code == 200
    # another user's resources answer exactly like unknown ids
    other = client.get(f"/users/{a}", headers=auth(tb))
    unknown = client.get("/users/999999", headers=auth(tb))
    assert other.status_code == unknown.status_code == 404
    for path in (f"/users/{a}/queries/next", f"/users/{a}/policy", f"/users/{a}/preferences"):
        assert client.get(path, headers=auth(tb)).status_code == 404
        assert client.get(path).status_code == 401
    q = client.get(f"/users/{a}/queries/next", headers=auth(ta)).json()
    r = client.post(f"/users/{a}/preferences", json={"query_id": q["query_id"], "choice": "a"}, headers=auth(tb))
    assert r.status_code == 404
    r = client.post(f"/users/{b}/preferences", json={"query_id": q["query_id"], "choice": "a"}, headers=auth(tb))
    assert r.status_code == 404  # b cannot answer a's query
    for path, body in (("/reward-models/train", {}), ("/traversals", {}), ("/jobs/1/cancel", None)):
        assert client.post(path, json=body, headers=auth(ta)).status_code == 403
    assert client.get("/jobs/1", headers=auth(ta)).status_code == 403
    for path in ("/users", "/jobs", "/traversals", "/traversals/1"):  # the dashboard's lists: admin only
        assert client.get(path, headers=auth(ta)).status_code == 403
        assert client.get(path).status_code == 401
    listed = client.get("/users", headers=auth(ADMIN)).json()
    assert [u["id"] for u in listed] == [a, b] and listed[0]["label_count"] == 0
    for bad in (
        "/jobs?limit=0",
        "/traversals?limit=x",
        f"/users/{a}/preferences?limit=0",
        f"/users/{a}/preferences?offset=-1",
    ):
        r = client.get(bad, headers=auth(ADMIN))
        assert r.status_code == 422 and "detail" in r.json(), (bad, r.text)
    assert client.get(f"/users/{a}/label-link", headers=auth(ta)).status_code == 403
    assert "/label#code=" in client.get(f"/users/{a}/label-link", headers=auth(ADMIN)).json()["url"]
    assert client.post(f"/users/{a}/act", json={"observation": [0.0] * 17}, headers=auth(tb)).status_code == 404
    assert client.get("/health").status_code == 200  # no auth


def test_preferences_idempotent_conflict_and_bad_input(client):
    uid, tok = make_user(client)
    q1 = client.get(f"/users/{uid}/queries/next", headers=auth(tok)).json()
    q2 = client.get(f"/users/{uid}/queries/next", headers=auth(tok)).json()
    url = f"/users/{uid}/preferences"
    assert client.post(url, json={"query_id": q1["query_id"], "choice": "equal"}, headers=auth(tok)).status_code == 201
    again = client.post(url, json={"query_id": q1["query_id"], "choice": "equal"}, headers=auth(tok))
    assert again.status_code == 200 and again.json()["stored"] == 0
    clash = client.post(url, json={"query_id": q1["query_id"], "choice": "b"}, headers=auth(tok))
    assert clash.status_code == 409 and "already answered" in clash.json()["detail"]
    before = count(client, Preference)
    bad = [
        {"query_id": q2["query_id"], "choice": "maybe"},
        {"query_id": "x", "choice": "a"},
        {"query_id": q2["query_id"]},
        {"query_id": 999999, "choice": "a"},
        {"items": []},
        {"items": [{"query_id": q2["query_id"], "choice": "a"}, {"query_id": 999999, "choice": "a"}]},
        {"items": [{"query_id": q2["query_id"], "choice": "a"}] * 2},
        {"items": [{"query_id": q2["query_id"], "choice": "a"}], "query_id": q2["query_id"], "choice": "a"},
        {"query_id": q2["query_id"], "choice": "a", "extra": 1},
        {"items": [{"query_id": i, "choice": "a"} for i in range(1, 70)]},
    ]
    for body in bad:
        r = client.post(url, json=body, headers=auth(tok))
        assert 400 <= r.status_code < 500 and "detail" in r.json(), (body, r.status_code, r.text)
    r = client.post(url, content=b"{not json", headers={**auth(tok), "Content-Type": "application/json"})
    assert r.status_code == 422
    assert count(client, Preference) == before  # nothing written by a rejected request
    ok = client.post(url, json={"items": [{"query_id": q2["query_id"], "choice": "skip"}]}, headers=auth(tok))
    assert ok.status_code == 201
    assert client.get(f"/users/{uid}", headers=auth(tok)).json()["label_count"] == 1  # skip trains on nothing
    listed = client.get(url, headers=auth(tok)).json()  # the user's own answers, oldest first
    assert [(p["query_id"], p["choice"]) for p in listed] == [(q1["query_id"], "equal"), (q2["query_id"], "skip")]
    assert listed[0]["segments"] == q1["segments"]
    assert [p["query_id"] for p in client.get(url + "?offset=1&limit=5", headers=auth(ADMIN)).json()] == [
        q2["query_id"]
    ]
    # bad training / traversal requests
    assert client.post("/reward-models/train", json={"user_ids": [999]}, headers=auth(ADMIN)).status_code == 404
    assert client.post("/reward-models/train", json={"user_ids": "all"}, headers=auth(ADMIN)).status_code == 422
    r = client.post("/traversals", json={"params": {"c_low": 0.5}}, headers=auth(ADMIN))
    assert r.status_code == 422
    r = client.post("/traversals", json={"params": {"q": -1}}, headers=auth(ADMIN))
    assert r.status_code == 422
    for huge in ("Infinity", "1e999", "NaN", "101.0"):  # a KL weight the maths cannot hold: 422, no job
        r = client.post(
            "/traversals",
            content=f'{{"params": {{"beta": {huge}}}}}',
            headers={**auth(ADMIN), "Content-Type": "application/json"},
        )
        assert r.status_code == 422, (huge, r.text)
    assert client.post("/traversals", json={}, headers=auth(ADMIN)).status_code == 409  # no bank yet
    assert count(client, Job) == 0
    assert client.get("/segments/999999", headers=auth(tok)).status_code == 404
    seg = client.get(f"/segments/{q1['segments'][0]}", headers=auth(tok)).json()
    assert seg["feature_names"] == ["velocity"] and len(seg["features"]) == seg["length"] == 25
    assert len(seg["qpos"][0]) == 9


def test_act_rejects_bad_observations(client):
    """Act validation on a real assigned checkpoint (tiny traversal)."""
    uid, tok = make_user(client)
    label(client, uid, tok, 6, 0.5)
    client.post("/reward-models/train", json={}, headers=auth(ADMIN))
    run_worker(client)
    client.post("/traversals", json={"params": {**TINY, "budget_steps": 2048}}, headers=auth(ADMIN))
    run_worker(client)
    url = f"/users/{uid}/act"
    state = client.app.state

    # warm calls are answered by the ASGI fast path, with exactly the route's answer
    obs = np.random.default_rng(0).standard_normal(17).round(3).tolist()
    for body in ({"observation": obs}, {"observations": [obs, [0] * 17]}, {"observation": [1] * 17}):
        state.assignment_cache.clear()  # cold: the route answers (and fills the cache)
        n0 = state.metrics.act_fast
        ref = client.post(url, json=body, headers=auth(tok))
        assert ref.status_code == 200 and state.metrics.act_fast == n0
        warm = client.post(url, json=body, headers=auth(tok))
        assert state.metrics.act_fast == n0 + 1, "the warm call did not take the fast path"
        assert warm.status_code == 200 and warm.content == ref.content
        assert warm.headers["content-type"] == ref.headers["content-type"] == "application/json"
    noisy = client.post(url, json={"observation": obs, "deterministic": False}, headers=auth(tok)).json()
    assert len(noisy["action"]) == 6 and noisy["action"] != ref.json()["action"]
    n_fast = state.metrics.act_fast
    assert f"curripo_act_fast_path_total {float(n_fast)}" in client.get("/metrics", headers=auth(ADMIN)).text

    # every bad input, on warm caches, is still answered by the route (the fast path declines)
    for body in (
        {"observation": [0.0] * 16},
        {"observation": [0.0] * 18},
        {"observation": ["a"] * 17},
        {"observations": [[0.0] * 17, [0.0] * 3]},
        {},
        {"observation": [0.0] * 17, "observations": []},
        {"observations": [[0.0] * 17] * 65},
        {"observation": [0.0] * 17, "deterministic": "yes"},
    ):
        r = client.post(url, json=body, headers=auth(tok))
        assert 400 <= r.status_code < 500 and "detail" in r.json(), (body, r.text)
    for bad in (b"NaN", b"Infinity", b"-Infinity"):
        raw = b'{"observation": [' + b", ".join([b"0.0"] * 16 + [bad]) + b"]}"
        r = client.post(url, content=raw, headers={**auth(tok), "Content-Type": "application/json"})
        assert r.status_code == 422 and "NaN or infinity" in r.json()["detail"], r.text
    for raw, ctype in (
        (b'{"observation": [0.0', "application/json"),
        (b"[1, 2]", "application/json"),
        (json.dumps({"observation": [0.0] * 17}).encode(), "text/plain"),
        (json.dumps({"observation": [True] * 17}).encode(), "application/json"),
        (json.dumps({"observation": [0.0] * 17, "extra": 1}).encode(), "application/json"),
    ):
        r = client.post(url, content=raw, headers={**auth(tok), "Content-Type": ctype})
        assert 400 <= r.status_code < 500 and "detail" in r.json(), (raw, r.text)
    # what the route would refuse, the fast path must not answer: it declines and the route refuses
    good = json.dumps({"observation": obs}).encode()
    r = client.post(
        url,
        content=good,
        headers=[
            ("Authorization", "Bearer not-a-token"),
            ("Authorization", f"Bearer {tok}"),
            ("Content-Type", "application/json"),
        ],
    )
    assert r.status_code == 401  # the first Authorization header counts, as in Starlette
    r = client.post(url, content=good, headers={**auth(tok), "Content-Type": "application/jsonx"})
    assert r.status_code == 422
    arabic = "".join(chr(0x0660 + int(d)) for d in str(uid))  # Unicode digits: int() takes them, the route does not
    r = client.post(f"/users/{arabic}/act", content=good, headers={**auth(tok), "Content-Type": "application/json"})
    assert r.status_code == 422
    assert state.metrics.act_fast == n_fast


def test_before_the_pool_is_built_queries_answer_503_and_jobs_cancel(db_url, tmp_path):
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import Settings

    st = Settings(data_dir=tmp_path / "empty", database_url=db_url, pool_profile="tiny", admin_token=ADMIN)
    with TestClient(create_app(st)) as client:
        h = client.get("/health").json()
        assert h["pool"]["ready"] is False and h["worker"]["queued_jobs"] == 1
        uid, tok = make_user(client)
        r = client.get(f"/users/{uid}/queries/next", headers=auth(tok))
        assert r.status_code == 503 and "still being built" in r.json()["detail"]
        assert client.post("/reward-models/train", json={}, headers=auth(ADMIN)).status_code == 503
        with Session(client.app.state.engine) as s:
            job = s.exec(select(Job).where(Job.kind == "pool_build")).one()
        c = client.post(f"/jobs/{job.id}/cancel", headers=auth(ADMIN))
        assert c.status_code == 200 and c.json()["status"] == "cancelled"
        assert client.post(f"/jobs/{job.id}/cancel", headers=auth(ADMIN)).status_code == 409
        assert client.post("/jobs/999999/cancel", headers=auth(ADMIN)).status_code == 404
        assert count(client, Query) == 0 and count(client, User) == 1


PROFILE = {"target": [1.0], "eta": [0.5], "bandwidth": 1.0}  # hc-1d: one feature (velocity)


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
    assert "1 value(s) each" in r.json()["detail"] and "velocity" in r.json()["detail"], r.text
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
        assert s.exec(select(User.id).where(User.scripted.is_(None))).all() == [person]


def stored_tables(client, tid: int) -> tuple[list[int], list[int], np.ndarray, np.ndarray]:
    """(checkpoint ids in wake order, user ids, comp, g) as the competence table stores them (NaN: no g)."""
    from app.models import Checkpoint, Competence, Traversal

    with Session(client.app.state.engine) as s:
        users = list(s.get(Traversal, tid).user_ids)
        cks = [
            c.id
            for c in s.exec(
                select(Checkpoint).where(Checkpoint.traversal_id == tid).order_by(Checkpoint.wake_index)
            ).all()
        ]
        comp, g = np.full((len(cks), len(users)), np.nan), np.full((len(cks), len(users)), np.nan)
        for row in s.exec(select(Competence).where(Competence.checkpoint_id.in_(cks))).all():
            w, u = cks.index(row.checkpoint_id), users.index(row.user_id)
            comp[w, u], g[w, u] = row.value, np.nan if row.g is None else row.g
    return cks, users, comp, g


def test_traversal_over_scripted_users_stores_g_of_every_checkpoint_and_reports_their_agreement(client):
    from app.ground_truth import checkpoint_g
    from app.models import Checkpoint
    from curripo_core.metrics import policy_agreement
    from curripo_core.policy import load_checkpoint
    from curripo_core.tasks import get_task
    from curripo_core.users import Population

    bots = []
    for name, target in (("bot0", 0.0), ("bot1", 1.0)):
        uid, tok = make_user(client, name, {"target": [target], "eta": [0.5], "bandwidth": 1.0})
        bots.append((uid, tok, target))
    person, ptok = make_user(client, "ann")
    for uid, tok, target in bots + [(person, ptok, 0.5)]:
        label(client, uid, tok, 6, target)
    client.post("/reward-models/train", json={}, headers=auth(ADMIN))
    run_worker(client)
    tid = client.post("/traversals", json={"params": TINY}, headers=auth(ADMIN)).json()["traversal_id"]
    run_worker(client)
    t = client.get(f"/traversals/{tid}", headers=auth(ADMIN)).json()
    assert t["status"] == "succeeded" and len(t["wake"]) >= 2

    cks, users, comp, g = stored_tables(client, tid)
    cols = [users.index(b[0]) for b in bots]
    assert np.isfinite(g[:, cols]).all() and ((g[:, cols] >= 0) & (g[:, cols] <= 1)).all()  # every checkpoint
    assert np.isnan(g[:, users.index(person)]).all()  # a person has no ground truth
    for w, ck in enumerate(cks):  # the API's cells are the stored rows
        for u, uid in enumerate(users):
            cell = t["competence"][str(ck)][str(uid)]
            assert cell["c"] == comp[w, u] and (cell["g"] is None if np.isnan(g[w, u]) else cell["g"] == g[w, u])
    want = policy_agreement(comp[:, cols], g[:, cols])
    ag = t["agreement"]
    assert ag["user_ids"] == [b[0] for b in bots] and ag["checkpoint_ids"] == cks and ag["checkpoints"] == len(cks)
    assert ag["per_user"] == {str(b[0]): r for b, r in zip(bots, want["per_user"])}
    assert ag["serve_regret"] == {str(b[0]): r for b, r in zip(bots, want["serve_regret"])}
    assert (ag["mean"], ag["worst"], ag["defined"]) == (want["mean"], want["worst"], want["defined"])
    assert ag["worst_user"] == (None if want["worst_user"] is None else bots[want["worst_user"]][0])

    # G is the served file's, from a seed fixed by the traversal and the checkpoint: measured again, the same
    with Session(client.app.state.engine) as s:
        last = s.get(Checkpoint, cks[-1])
    policy, _ = load_checkpoint(last.path)
    pop = Population(targets=[[0.0], [1.0]], eta=[[0.5], [0.5]], b=[1.0, 1.0], task="hc-1d")
    again = checkpoint_g(get_task("hc-1d"), policy, pop, TINY["probe_steps"], tid, last.wake_index)
    np.testing.assert_array_equal(again, g[cks.index(last.id), cols])


def test_traversal_of_people_only_reports_no_agreement_and_no_g(client):
    uid, tok = make_user(client)
    label(client, uid, tok, 6, 0.5)
    client.post("/reward-models/train", json={}, headers=auth(ADMIN))
    run_worker(client)
    r = client.post("/traversals", json={"params": {**TINY, "budget_steps": 2048}}, headers=auth(ADMIN))
    tid = r.json()["traversal_id"]
    run_worker(client)
    t = client.get(f"/traversals/{tid}", headers=auth(ADMIN)).json()
    assert t["status"] == "succeeded" and t["agreement"] is None
    cells = [cell for per in t["competence"].values() for cell in per.values()]
    assert len(cells) == len(t["wake"]) >= 1 and all(cell["g"] is None and 0 <= cell["c"] <= 1 for cell in cells)
