"""A person is asked about the gaits the traversal produced (issue 19 part 1), through the real app on SQLite and
PostgreSQL with a real tiny traversal: every checkpoint's alive probe segments become segments that can be read,
replayed on the label page, exported and trained on, and after each stage each user's prepared list is drawn
again over the pool's segments and the wake's, recomputed here outside the service."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ADMIN, TINY, auth, forget_artifact, make_user, run_worker
from sqlmodel import Session, col, select

from app.models import Checkpoint, PairQuery, RewardModel, Segment
from app.store import local
from curripo_core.data import Segments
from curripo_core.probes import load_probe, probe_path
from curripo_core.queries import HELDOUT_EVERY, PLAN_CANDIDATES, PLAN_SIZE, most_disagreed, plan_seed
from curripo_core.reward_bank import assemble_bank

PROBED = {**TINY, "probe_episodes": 4, "probe_steps": 200}
"""a tiny traversal whose checkpoints' probe segments are many beside the tiny pool's: a list names some"""


def _answer(client, uid, tok, target) -> dict:
    """One query, answered by a velocity oracle from GET /segments alone (as a scripted client would)."""
    q = client.get(f"/users/{uid}/queries/next", headers=auth(tok)).json()
    v = [
        np.mean([f[0] for f in client.get(f"/segments/{s}", headers=auth(tok)).json()["features"]])
        for s in q["segments"]
    ]
    choice = "a" if abs(v[0] - target) < abs(v[1] - target) else "b"
    r = client.post(f"/users/{uid}/preferences", json={"query_id": q["query_id"], "choice": choice}, headers=auth(tok))
    assert r.status_code == 201, r.text
    return q


def _train(client, uid) -> dict:
    r = client.post("/reward-models/train", json={"user_ids": [uid]}, headers=auth(ADMIN))
    assert r.status_code == 202
    run_worker(client)
    return client.get(f"/jobs/{r.json()['job_id']}", headers=auth(ADMIN)).json()


@pytest.mark.pg_slow
def test_a_traversals_probe_segments_are_asked_replayed_exported_and_trained_on(client):
    engine, st = client.app.state.engine, client.app.state.settings
    pool = client.app.state.pool.get()
    ann, bob = make_user(client, "ann"), make_user(client, "bob")
    for (uid, tok), target in ((ann, 0.0), (bob, 1.5)):
        for _ in range(3 * HELDOUT_EVERY):
            _answer(client, uid, tok, target)
    assert client.post("/reward-models/train", json={}, headers=auth(ADMIN)).status_code == 202
    run_worker(client)
    r = client.post("/traversals", json={"params": PROBED}, headers=auth(ADMIN))
    run_worker(client)
    tid = r.json()["traversal_id"]
    work = st.traversal_dir(tid)

    # every checkpoint's alive probe segments have rows, read against the loaded pool
    with Session(engine) as s:
        cks = s.exec(
            select(Checkpoint).where(Checkpoint.traversal_id == tid).order_by(col(Checkpoint.wake_index))
        ).all()
        rows = s.exec(select(Segment).where(col(Segment.checkpoint_id).is_not(None)).order_by(col(Segment.id))).all()
        pool_ids = client.app.state.pool.segment_ids(s)
    assert len(cks) >= 2 and len(pool_ids) == len(pool.segments)  # the pool's ids: its rows alone
    stored = {c.id: load_probe(work, c.wake_index) for c in cks}
    assert sorted((r.checkpoint_id, r.probe_index) for r in rows) == sorted(
        (c.id, int(i)) for c in cks for i in np.flatnonzero(stored[c.id][1])
    )
    assert {r.pool_key for r in rows} == {client.app.state.pool.key} and all(r.pool_index is None for r in rows)
    one = rows[len(rows) // 2]
    got = client.get(f"/segments/{one.id}", headers=auth(ann[1])).json()
    seg, _ = stored[one.checkpoint_id]
    assert got["checkpoint_id"] == one.checkpoint_id
    assert np.array_equal(np.asarray(got["features"], np.float32), seg.features[one.probe_index])
    assert np.array_equal(np.asarray(got["qpos"], np.float32), seg.qpos[one.probe_index])

    # after the stages, ann's list is drawn again over the pool's segments, then the wake's (recomputed here)
    with Session(engine) as s:
        rm = s.exec(select(RewardModel).where(RewardModel.user_id == ann[0])).one()
        asked = s.exec(select(PairQuery).where(PairQuery.user_id == ann[0])).all()
    ids = pool_ids + [r.id for r in rows]
    probe = [stored[r.checkpoint_id][0].take(np.array([r.probe_index])) for r in rows]
    every = Segments(
        np.concatenate([pool.segments.obs, *(p.obs for p in probe)]),
        np.concatenate([pool.segments.act, *(p.act for p in probe)]),
        np.concatenate([pool.segments.features, *(p.features for p in probe)]),
    )
    where = {sid: i for i, sid in enumerate(ids)}
    K = rm.members
    bank, _ = assemble_bank([(local(client.app.state.settings, rm.bank_path), rm.bank_index * K + k) for k in range(K)])
    exclude = {(where[q.seg_a], where[q.seg_b]) for q in asked}
    plan = most_disagreed(bank, K, every.obs, every.act, 0, PLAN_SIZE, plan_seed(ann[0], 1), PLAN_CANDIDATES, exclude)
    assert rm.query_plan == [[ids[a], ids[b]] for a, b in plan]
    probe_ids = {r.id for r in rows}
    assert any(a in probe_ids or b in probe_ids for a, b in rm.query_plan)  # the wake's gaits are asked about

    # ann answers her list until she has judged a gait of the wake; it replays on her label page
    answered = []
    for _ in range(3 * HELDOUT_EVERY):
        answered.append(_answer(client, ann[0], ann[1], 0.0))
        if probe_ids & set(answered[-1]["segments"]):
            break
    q = answered[-1]
    assert q["purpose"] == "active" and probe_ids & set(q["segments"])
    link = client.get(f"/users/{ann[0]}/label-link", headers=auth(ADMIN)).json()["url"]
    assert client.post("/label/session", json={"code": link.split("#code=")[1]}).status_code == 200
    scene = client.get(f"/label/scenes/{q['query_id']}.viser")
    assert scene.status_code == 200 and len(scene.content) > 1000
    lines = [
        json.loads(x)
        for x in client.get(f"/users/{ann[0]}/preferences?format=jsonl", headers=auth(ann[1])).text.splitlines()
    ]
    mine = next(x for x in lines if x["query_id"] == q["query_id"])
    for sid, pidx, probe_ref in zip(mine["segments"], mine["pool_index"], mine["probe"]):
        row = next((r for r in rows if r.id == sid), None)
        assert (pidx is None) == (row is not None)
        assert probe_ref == (None if row is None else [row.checkpoint_id, row.probe_index])

    # her next training reads every answer, the wake's segments' too
    job = _train(client, ann[0])
    n_answers = 3 * HELDOUT_EVERY + len(answered)
    assert job["status"] == "succeeded" and job["result"]["labels_on_other_pools"] == 0
    with Session(engine) as s:
        latest = s.exec(select(RewardModel).where(RewardModel.user_id == ann[0], RewardModel.version == 2)).one()
    assert latest.label_count == n_answers

    # a probe file removed by hand: its segments answer 410 and their labels are left out of training, loudly
    gone = next(r for r in rows if r.id in probe_ids & set(q["segments"]))
    ck = next(c for c in cks if c.id == gone.checkpoint_id)
    forget_artifact(client, probe_path(work, ck.wake_index))  # here and in the artifact store
    client.app.state.segments._probes.clear()  # this process's cache of loaded probe files
    r = client.get(f"/segments/{gone.id}", headers=auth(ann[1]))
    assert r.status_code == 410 and "gone" in r.json()["detail"]
    job = _train(client, ann[0])
    on_gone = sum(1 for x in lines if any(p is not None and p[0] == ck.id for p in x["probe"]))
    assert job["status"] == "succeeded" and job["result"]["labels_on_other_pools"] == on_gone >= 1
    assert client.get("/segments/999999", headers=auth(ann[1])).status_code == 404
