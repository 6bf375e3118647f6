"""Queries (pairs of pool segments put to a user), the segments themselves, and the user's answers."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from conftest import ADMIN, auth, count, make_user
from sqlmodel import Session, select

from app.crud import store_answers
from app.executors import Executors
from app.models import PairQuery, Preference, PreferenceItem, Segment, User


def next_query(client, uid, tok) -> dict:
    r = client.get(f"/users/{uid}/queries/next", headers=auth(tok))
    assert r.status_code == 200, r.text
    return r.json()


def test_a_query_is_a_pair_of_pool_segments_each_replayable_by_its_features_and_qpos(client):
    uid, tok = make_user(client)
    q = next_query(client, uid, tok)
    assert len(q["segments"]) == 2 and q["segments"][0] != q["segments"][1]
    seg = client.get(f"/segments/{q['segments'][0]}", headers=auth(tok)).json()
    assert seg["feature_names"] == ["velocity"] and len(seg["features"]) == seg["length"] == 25
    assert len(seg["qpos"][0]) == 9
    assert client.get("/segments/999999", headers=auth(tok)).status_code == 404
    with Session(client.app.state.engine) as s:  # a segment of an earlier pool (the service's pool was changed)
        old = Segment(task="hc-1d", pool_key="an-earlier-pool", pool_index=0)
        s.add(old)
        s.commit()
        s.refresh(old)
    r = client.get(f"/segments/{old.id}", headers=auth(tok))  # it exists: gone, as its pair page says (it said 404)
    assert r.status_code == 410 and "another behaviour pool" in r.json()["detail"], r.text


def test_queries_and_answers_are_the_users_own_another_user_reads_them_as_unknown(client):
    (a, ta), (b, tb) = make_user(client, "a"), make_user(client, "b")
    for path in (f"/users/{a}/queries/next", f"/users/{a}/preferences"):
        assert client.get(path, headers=auth(tb)).status_code == 404
        assert client.get(path).status_code == 401
    q = next_query(client, a, ta)
    r = client.post(f"/users/{a}/preferences", json={"query_id": q["query_id"], "choice": "a"}, headers=auth(tb))
    assert r.status_code == 404
    r = client.post(f"/users/{b}/preferences", json={"query_id": q["query_id"], "choice": "a"}, headers=auth(tb))
    assert r.status_code == 404  # b cannot answer a's query
    assert count(client, Preference) == 0


def test_the_same_answer_again_is_idempotent_and_a_different_one_is_409(client):
    uid, tok = make_user(client)
    q1 = next_query(client, uid, tok)
    url = f"/users/{uid}/preferences"
    assert client.post(url, json={"query_id": q1["query_id"], "choice": "equal"}, headers=auth(tok)).status_code == 201
    again = client.post(url, json={"query_id": q1["query_id"], "choice": "equal"}, headers=auth(tok))
    assert again.status_code == 200 and again.json()["stored"] == 0
    clash = client.post(url, json={"query_id": q1["query_id"], "choice": "b"}, headers=auth(tok))
    assert clash.status_code == 409 and "already answered" in clash.json()["detail"]


def test_a_refused_preference_request_writes_nothing(client):
    uid, tok = make_user(client)
    q1, q2 = next_query(client, uid, tok), next_query(client, uid, tok)
    url = f"/users/{uid}/preferences"
    assert client.post(url, json={"query_id": q1["query_id"], "choice": "equal"}, headers=auth(tok)).status_code == 201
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
        {"items": [{"query_id": q2["query_id"], "choice": "a"}, {"query_id": q1["query_id"], "choice": "b"}]},
    ]
    for body in bad:
        r = client.post(url, json=body, headers=auth(tok))
        assert 400 <= r.status_code < 500 and "detail" in r.json(), (body, r.status_code, r.text)
    r = client.post(url, content=b"{not json", headers={**auth(tok), "Content-Type": "application/json"})
    assert r.status_code == 422
    assert count(client, Preference) == before  # nothing written by a rejected request


def test_a_skip_is_stored_but_trains_on_nothing(client):
    uid, tok = make_user(client)
    q1, q2 = next_query(client, uid, tok), next_query(client, uid, tok)
    url = f"/users/{uid}/preferences"
    assert client.post(url, json={"query_id": q1["query_id"], "choice": "equal"}, headers=auth(tok)).status_code == 201
    ok = client.post(url, json={"items": [{"query_id": q2["query_id"], "choice": "skip"}]}, headers=auth(tok))
    assert ok.status_code == 201 and ok.json() == {"stored": 1, "already": 0, "label_count": 1}
    assert client.get(f"/users/{uid}", headers=auth(tok)).json()["label_count"] == 1  # skip trains on nothing


def test_a_users_answers_list_oldest_first_with_their_pairs_a_utc_time_offset_and_limit(client):
    uid, tok = make_user(client)
    q1, q2 = next_query(client, uid, tok), next_query(client, uid, tok)
    url = f"/users/{uid}/preferences"
    client.post(url, json={"query_id": q1["query_id"], "choice": "equal"}, headers=auth(tok))
    client.post(url, json={"items": [{"query_id": q2["query_id"], "choice": "skip"}]}, headers=auth(tok))
    listed = client.get(url, headers=auth(tok)).json()  # the user's own answers, oldest first
    assert [(p["query_id"], p["choice"]) for p in listed] == [(q1["query_id"], "equal"), (q2["query_id"], "skip")]
    assert listed[0]["segments"] == q1["segments"]
    assert all(p["created_at"].endswith(("Z", "+00:00")) for p in listed)  # explicit UTC, on SQLite too
    assert [p["query_id"] for p in client.get(url + "?offset=1&limit=5", headers=auth(ADMIN)).json()] == [
        q2["query_id"]
    ]
    for bad in (f"{url}?limit=0", f"{url}?offset=-1"):
        r = client.get(bad, headers=auth(ADMIN))
        assert r.status_code == 422 and "detail" in r.json(), (bad, r.text)


def test_before_the_pool_is_built_a_query_answers_503_and_draws_nothing(unbuilt_client):
    client = unbuilt_client
    uid, tok = make_user(client)
    r = client.get(f"/users/{uid}/queries/next", headers=auth(tok))
    assert r.status_code == 503 and "still being built" in r.json()["detail"]
    assert r.headers["retry-after"] == "30"
    assert count(client, PairQuery) == 0 and count(client, User) == 1


def race(client, url: str, token: str, body: dict, n: int) -> list[tuple[int, dict]]:
    """``n`` threads post the same body at once (a barrier lines them up); their (status, json)."""
    barrier = threading.Barrier(n)
    out: list[tuple[int, dict]] = [(0, {})] * n

    def post(i: int) -> None:
        barrier.wait()
        r = client.post(url, json=body, headers=auth(token))
        out[i] = (r.status_code, r.json())

    threads = [threading.Thread(target=post, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def test_identical_answers_racing_each_other_are_all_stored_once_and_answer_201_or_200(client):
    """16 clients post the same answers at once (each round a new batch of queries): one stores them (201),
    the others find them stored (200, idempotent); none answers 409."""
    uid, tok = make_user(client)
    url = f"/users/{uid}/preferences"
    for _ in range(5):
        qs = [next_query(client, uid, tok)["query_id"] for _ in range(4)]
        body = {"items": [{"query_id": q, "choice": c} for q, c in zip(qs, ("a", "b", "equal", "skip"))]}
        answers = race(client, url, tok, body, 16)
        codes = sorted(code for code, _ in answers)
        assert set(codes) <= {200, 201}, answers
        assert sum(body["stored"] for _, body in answers) == 4
    assert count(client, Preference) == 20


def test_a_different_answer_racing_an_identical_one_is_409_and_the_first_stored_stays(client):
    uid, tok = make_user(client)
    url = f"/users/{uid}/preferences"
    q = next_query(client, uid, tok)["query_id"]
    barrier = threading.Barrier(2)
    codes: dict[str, int] = {}

    def post(choice: str) -> None:
        barrier.wait()
        codes[choice] = client.post(url, json={"query_id": q, "choice": choice}, headers=auth(tok)).status_code

    threads = [threading.Thread(target=post, args=(c,)) for c in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(codes.values()) == [201, 409], codes
    stored = client.get(url, headers=auth(tok)).json()
    assert [p["choice"] for p in stored] == [c for c, code in codes.items() if code == 201]


def test_an_answer_stored_concurrently_between_the_read_and_the_write_is_read_back(client):
    """The race made certain: another session stores the query's answer after store_answers read the
    stored ones and before it commits; the unique query_id refuses the second row and store_answers
    reads it back: the same answer counts as already stored, a different one is 409."""
    uid, tok = make_user(client)
    engine = client.app.state.engine
    for theirs, mine, want in (("a", "a", (0, 1)), ("a", "b", 409)):
        q = next_query(client, uid, tok)["query_id"]
        with Session(engine, expire_on_commit=False) as s:
            real_add_all = s.add_all

            def add_all_after_a_rival(rows, q=q, theirs=theirs, real_add_all=real_add_all):
                with Session(engine) as rival:
                    rival.add(Preference(query_id=q, user_id=uid, choice=theirs))
                    rival.commit()
                real_add_all(rows)

            s.add_all = add_all_after_a_rival  # type: ignore[method-assign]
            try:
                got = store_answers(s, uid, [PreferenceItem(query_id=q, choice=mine)])
            except Exception as e:
                got = getattr(e, "status_code", e)
            assert got == want, (theirs, mine, got)


def test_answer_a_means_the_pairs_first_segment_for_the_api_the_stored_row_and_the_training_labels(client):
    """'a' is segments[0] of the query (seg_a): stored as it was sent, and trained as 'the first segment
    preferred' (idx1 = seg_a's pool index, y = 1: curripo_core.data.Preferences prefers idx1 at y = 1)."""
    uid, tok = make_user(client)
    q = next_query(client, uid, tok)
    url = f"/users/{uid}/preferences"
    assert client.post(url, json={"query_id": q["query_id"], "choice": "a"}, headers=auth(tok)).status_code == 201
    st = client.app.state
    with Session(st.engine) as s:
        row = s.exec(select(Preference).where(Preference.query_id == q["query_id"])).one()
        pair = s.get(PairQuery, q["query_id"])
        index_a = s.get(Segment, q["segments"][0]).pool_index
        index_b = s.get(Segment, q["segments"][1]).pool_index
        assert row.choice == "a" and [pair.seg_a, pair.seg_b] == q["segments"]
        lab = Executors(st.settings, st.engine, st.pool)._labels(s, [uid])
    prefs, j = lab.prefs, int(lab.held_out[0].sum())  # the first training column (a first-set pair trains)
    assert lab.counts == [1] and q["purpose"] == "first"
    assert (int(prefs.idx1[0, j]), int(prefs.idx0[0, j]), float(prefs.y[0, j])) == (index_a, index_b, 1.0)
    doc = client.get("/openapi.json").json()["components"]["schemas"]
    assert "first segment" in doc["PreferenceItem"]["properties"]["choice"]["description"]
    assert "segments[0]" in doc["QueryPublic"]["properties"]["segments"]["description"]


def test_the_scripted_labeller_answers_a_when_the_first_segment_is_better():
    """``curripo simulate`` maps label_pair's y (1.0: xi^1 better) to 'a' and passes (b, a): so xi^1 is a."""
    from app.simulate import CHOICE
    from curripo_core.users import Population, label_pair

    pop = Population(targets=[[1.0]], eta=[[0.5]], b=[1.0], task="hc-1d")
    near, far = np.full((25, 1), 1.0), np.full((25, 1), 3.0)  # segment a at the target, b far from it
    y = label_pair(pop, 0, far, near, "oracle")  # (b, a), as simulate calls it
    assert CHOICE[y] == "a"


def test_the_labelling_page_shares_the_apis_data_logic_and_imports_no_route_module():
    import ast
    import inspect

    import app.ui.routes as page

    assert page.store_answers is store_answers and page.draw_query.__module__ == "app.crud"
    tree = ast.parse(inspect.getsource(page))
    imported = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert not [m for m in imported if "routes" in m], imported


def test_the_label_page_asks_the_operators_question_and_names_the_next_pair_ahead(settings):
    """What a person judges is the operator's setting (else the task's own words), and every pair comes
    with the one after it, so the page can load that one's scene while the person watches; answering
    the first makes the second the pair shown. A question with control characters is refused."""
    import pydantic
    from fastapi.testclient import TestClient

    from app.main import create_app

    st = settings.model_copy(update={"label_instruction": "Which one trots more gently?"})
    with TestClient(create_app(st)) as c:
        uid, _ = make_user(c)
        url = c.get(f"/users/{uid}/label-link", headers=auth(ADMIN)).json()["url"]
        assert c.post("/label/session", json={"code": url.split("#code=")[1]}).status_code == 200
        first = c.get("/label/api/next").json()
        assert first["instruction"] == "Which one trots more gently?"
        up = first["upcoming"]
        assert up["query_id"] != first["query_id"] and up["scene_url"] == f"/label/scenes/{up['query_id']}.viser"
        assert c.get("/label/api/next").json()["upcoming"]["query_id"] == up["query_id"]  # asking again draws none
        r = c.post("/label/api/answer", json={"query_id": first["query_id"], "choice": "a"})
        assert r.status_code == 201
        second = c.get("/label/api/next").json()
        assert second["query_id"] == up["query_id"] and second["upcoming"]["query_id"] not in (
            first["query_id"],
            up["query_id"],
        )
    with pytest.raises(pydantic.ValidationError):
        type(settings)(**{**settings.model_dump(), "label_instruction": "two\nlines"})


def _answer(client, uid, tok, choice="a") -> dict:
    q = next_query(client, uid, tok)
    r = client.post(f"/users/{uid}/preferences", json={"query_id": q["query_id"], "choice": choice}, headers=auth(tok))
    assert r.status_code == 201, r.text
    return q


def test_undo_removes_the_latest_answer_only_and_its_pair_can_be_answered_again(client):
    uid, tok = make_user(client)
    first, last = _answer(client, uid, tok, "a"), _answer(client, uid, tok, "b")
    r = client.delete(f"/users/{uid}/preferences/last", headers=auth(tok))
    assert r.status_code == 200, r.text
    u = r.json()
    assert u["query_id"] == last["query_id"] and u["choice"] == "b" and u["segments"] == last["segments"]
    assert u["label_count"] == 1 and u["trained_on"] is False
    left = client.get(f"/users/{uid}/preferences", headers=auth(tok)).json()
    assert [p["query_id"] for p in left] == [first["query_id"]]
    # the undone query is unanswered again: a different answer now stores (it was a 409 before the undo)
    r = client.post(f"/users/{uid}/preferences", json={"query_id": last["query_id"], "choice": "a"}, headers=auth(tok))
    assert r.status_code == 201 and r.json()["label_count"] == 2


def test_undo_with_nothing_to_undo_or_by_anyone_else_is_refused_and_removes_nothing(client):
    (a, ta), (_, tb) = make_user(client, "a"), make_user(client, "b")
    assert client.delete(f"/users/{a}/preferences/last", headers=auth(ta)).status_code == 409  # nothing yet
    _answer(client, a, ta)
    before = count(client, Preference)
    for headers, status in ((auth(tb), 404), (auth(ADMIN), 403), (auth("not-a-real-token"), 401), ({}, 401)):
        assert client.delete(f"/users/{a}/preferences/last", headers=headers).status_code == status
    assert client.delete("/users/0/preferences/last", headers=auth(ta)).status_code == 422
    assert client.delete(f"/users/{a}/preferences/last", headers=auth(ta)).status_code == 200
    assert count(client, Preference) == before - 1
    r = client.delete(f"/users/{a}/preferences/last", headers=auth(ta))
    assert r.status_code == 409 and "no answer to undo" in r.json()["detail"]


def test_undo_says_whether_the_newest_model_was_trained_with_the_answer(client):
    from conftest import label, run_worker

    uid, tok = make_user(client)
    label(client, uid, tok, 8, 1.0)
    assert client.post("/reward-models/train", json={"user_ids": [uid]}, headers=auth(ADMIN)).status_code == 202
    run_worker(client)
    _answer(client, uid, tok)  # after the training
    assert client.delete(f"/users/{uid}/preferences/last", headers=auth(tok)).json()["trained_on"] is False
    assert client.delete(f"/users/{uid}/preferences/last", headers=auth(tok)).json()["trained_on"] is True


def test_the_jsonl_export_holds_every_answer_with_its_segments_pool_key_and_indices(client):
    import json

    uid, tok = make_user(client)
    asked = [_answer(client, uid, tok, c) for c in ("a", "b", "equal", "skip")] + [_answer(client, uid, tok)]
    r = client.get(f"/users/{uid}/preferences?format=jsonl&limit=2", headers=auth(tok))  # limit: json pages only
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/x-ndjson")
    rows = [json.loads(line) for line in r.text.splitlines()]
    assert [x["query_id"] for x in rows] == [q["query_id"] for q in asked]
    assert [x["choice"] for x in rows] == ["a", "b", "equal", "skip", "a"]
    key = client.app.state.pool.key
    with Session(client.app.state.engine) as s:
        for x in rows:
            segs = [s.get(Segment, i) for i in x["segments"]]
            assert x["pool_key"] == [key, key] and x["pool_index"] == [g.pool_index for g in segs if g is not None]
            assert x["task"] == "hc-1d" and x["created_at"].endswith("+00:00")
    assert client.get(f"/users/{uid}/preferences?format=jsonl", headers=auth(ADMIN)).text == r.text
    assert client.get(f"/users/{uid}/preferences?format=csv", headers=auth(tok)).status_code == 422
    _, otok = make_user(client, "other")
    assert client.get(f"/users/{uid}/preferences?format=jsonl", headers=auth(otok)).status_code == 404
