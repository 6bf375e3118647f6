"""Reward models: training the bank in the worker, for whom, and what it refuses."""

from __future__ import annotations

import pytest
from conftest import ADMIN, auth, count, detail, label, make_user, run_worker

from app.models import Job


def test_training_runs_in_the_worker_and_gives_each_labelled_user_its_first_reward_model(client):
    users = [make_user(client, n) for n in ("ann", "bob")]
    for (uid, tok), target in zip(users, (0.0, 1.0)):
        label(client, uid, tok, 12, target)
    uid, tok = users[0]
    me = client.get(f"/users/{uid}", headers=auth(tok)).json()
    assert me["label_count"] == 12 and me["reward_model"] is None and me["policy"] is None

    r = client.post("/reward-models/train", json={}, headers=auth(ADMIN))
    assert r.status_code == 202, r.text
    assert sorted(r.json()["user_ids"]) == sorted(u for u, _ in users)
    job = r.json()["job_id"]
    queued = client.get(f"/jobs/{job}", headers=auth(ADMIN)).json()
    assert queued["status"] == "queued" and queued["kind"] == "train_reward_models"
    run_worker(client)
    j = client.get(f"/jobs/{job}", headers=auth(ADMIN)).json()
    assert j["status"] == "succeeded" and j["progress"] == 1.0, j
    assert all(j[k].endswith(("Z", "+00:00")) for k in ("created_at", "started_at", "finished_at"))
    me = client.get(f"/users/{uid}", headers=auth(tok)).json()
    assert me["reward_model"]["version"] == 1 and 0 <= me["reward_model"]["accuracy"] <= 1


def test_training_needs_the_admin_token(client):
    _, tok = make_user(client)
    assert client.post("/reward-models/train", json={}, headers=auth(tok)).status_code == 403
    assert client.post("/reward-models/train", json={}).status_code == 401


def test_training_unknown_users_is_404_unlabelled_ones_or_a_bad_list_422_and_queues_nothing(client):
    uid, _ = make_user(client)
    assert client.post("/reward-models/train", json={"user_ids": [999]}, headers=auth(ADMIN)).status_code == 404
    assert client.post("/reward-models/train", json={"user_ids": "all"}, headers=auth(ADMIN)).status_code == 422
    r = client.post("/reward-models/train", json={"user_ids": [uid]}, headers=auth(ADMIN))
    assert r.status_code == 422 and "no labels yet" in detail(r)
    assert r.json()["detail"][0]["loc"] == ["body", "user_ids"]
    r = client.post("/reward-models/train", json={}, headers=auth(ADMIN))
    assert r.status_code == 422 and "no user has labels" in detail(r)
    assert count(client, Job) == 0


def test_before_the_pool_is_built_training_answers_503(unbuilt_client):
    r = unbuilt_client.post("/reward-models/train", json={}, headers=auth(ADMIN))
    assert r.status_code == 503 and r.headers["retry-after"] == "30"


def test_labels_left_on_an_earlier_pool_are_skipped_and_counted_not_a_crash(client):
    """A pool shipped with a new key leaves a user's earlier labels on segments of the old one: the
    bank trains on the labels of the current pool and says how many it skipped."""
    from sqlmodel import Session

    from app.models import PairQuery, Preference, Segment, pk

    uid, tok = make_user(client, "kept")
    label(client, uid, tok, 12, 1.0)
    with Session(client.app.state.engine) as s:
        old = [Segment(task="hc-1d", pool_key="an-earlier-pool", pool_index=i) for i in (0, 1)]
        s.add_all(old)
        s.flush()
        q = PairQuery(user_id=uid, seg_a=pk(old[0]), seg_b=pk(old[1]))
        s.add(q)
        s.flush()
        s.add(Preference(query_id=pk(q), user_id=uid, choice="a"))
        s.commit()
    r = client.post("/reward-models/train", json={"user_ids": [uid]}, headers=auth(ADMIN))
    assert r.status_code == 202, r.text
    run_worker(client)
    j = client.get(f"/jobs/{r.json()['job_id']}", headers=auth(ADMIN)).json()
    assert j["status"] == "succeeded", j
    assert j["result"]["labels_on_other_pools"] == 1
    assert client.get(f"/users/{uid}", headers=auth(tok)).json()["reward_model"]["version"] == 1


def _decided_heldout_answers(client, uid: int) -> int:
    """Counted from the database, apart from the service's code: the user's a/b answers to held-out queries."""
    from sqlmodel import Session, col, select

    from app.models import PairQuery, Preference, QueryPurpose

    with Session(client.app.state.engine) as s:
        rows = s.exec(
            select(Preference.choice)
            .join(PairQuery, col(PairQuery.id) == Preference.query_id)
            .where(Preference.user_id == uid, PairQuery.purpose == QueryPurpose.heldout)
        ).all()
    return sum(1 for c in rows if c in ("a", "b"))


@pytest.mark.pg_slow  # a training and a traversal: PostgreSQL in the slow tier
def test_the_accuracy_a_person_is_shown_waits_for_enough_held_out_answers_and_says_how_many(client):
    """The API reports every model's accuracy with the number of decided held-out answers it rests on (an
    "equal" answer decides nothing); the label page shows it only once that number reaches HELDOUT_SHOWN."""
    from curripo_core.queries import HELDOUT_EVERY, HELDOUT_SHOWN

    few, many = make_user(client, "few"), make_user(client, "many")
    label(client, *few, 2 * HELDOUT_EVERY + 2, 0.0)  # 2 held-out answers
    label(client, *many, HELDOUT_SHOWN * HELDOUT_EVERY + 3, 1.0)  # HELDOUT_SHOWN of them
    # an "equal" on a held-out query of "many": answered, counted as a label, not a decided held-out pair
    while True:
        q = client.get(f"/users/{many[0]}/queries/next", headers=auth(many[1])).json()
        r = client.post(
            f"/users/{many[0]}/preferences", json={"query_id": q["query_id"], "choice": "equal"}, headers=auth(many[1])
        )
        assert r.status_code == 201, r.text
        if q["purpose"] == "heldout":
            break
    assert client.post("/reward-models/train", json={}, headers=auth(ADMIN)).status_code == 202
    run_worker(client)

    shown = {}
    for uid, tok in (few, many):
        rm = client.get(f"/users/{uid}", headers=auth(tok)).json()["reward_model"]
        assert rm["heldout_pairs"] == _decided_heldout_answers(client, uid)
        assert 0 <= rm["accuracy"] <= 1  # the API always reports it, with its count
        code = client.get(f"/users/{uid}/label-link", headers=auth(ADMIN)).json()["url"].split("#code=")[1]
        assert client.post("/label/session", json={"code": code}).status_code == 200
        page = client.get("/label/api/next").json()["reward_model"]
        assert page["heldout_pairs"] == rm["heldout_pairs"] and page["heldout_needed"] == HELDOUT_SHOWN
        shown[uid] = page["accuracy"]
        if rm["heldout_pairs"] >= HELDOUT_SHOWN:
            assert page["accuracy"] == rm["accuracy"]
    assert client.get(f"/users/{few[0]}", headers=auth(few[1])).json()["reward_model"]["heldout_pairs"] == 2
    assert shown[few[0]] is None and shown[many[0]] is not None
