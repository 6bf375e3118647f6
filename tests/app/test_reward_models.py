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
