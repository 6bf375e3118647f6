"""Reward models: training the bank in the worker, for whom, and what it refuses."""

from __future__ import annotations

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
