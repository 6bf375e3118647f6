"""Queries that teach (issue 19 part 1) through the real app on SQLite and PostgreSQL: a new person's first
pairs, every fifth pair from their fixed held-out set, and after training the pairs their ensemble disagrees
on most, recomputed here outside the service from the stored bank and the same seed."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ADMIN, auth, label, make_user, run_worker
from fastapi.testclient import TestClient
from sqlmodel import Session, select

from app.main import create_app
from app.models import PairQuery, Preference, RewardModel
from app.store import local
from curripo_core.queries import (
    FIRST_SET,
    HELDOUT_EVERY,
    HELDOUT_SIZE,
    PLAN_CANDIDATES,
    PLAN_SIZE,
    first_set,
    held_out_pairs,
    most_disagreed,
    plan_seed,
)
from curripo_core.reward_bank import assemble_bank


def _ids(client) -> list[int]:
    with Session(client.app.state.engine) as s:
        return client.app.state.pool.segment_ids(s)


def _next(client, uid, tok, **params) -> dict:
    r = client.get(f"/users/{uid}/queries/next", params=params, headers=auth(tok))
    assert r.status_code == 200, r.text
    return r.json()


def test_a_new_persons_pairs_are_the_pools_first_set_with_every_fifth_from_their_own_held_out_set(client):
    uid, tok = make_user(client, "ann")
    other, _ = make_user(client, "bob")
    ids, pool = _ids(client), client.app.state.pool.get()
    first = [[ids[a], ids[b]] for a, b in first_set(pool.segments.features, FIRST_SET)]
    held = [[ids[a], ids[b]] for a, b in held_out_pairs(len(ids), HELDOUT_SIZE, uid)]
    got = [_next(client, uid, tok) for _ in range(2 * HELDOUT_EVERY)]
    want = first[:4] + held[:1] + first[4:8] + held[1:2]
    assert [q["segments"] for q in got] == want
    assert [q["purpose"] for q in got] == ["first"] * 4 + ["heldout"] + ["first"] * 4 + ["heldout"]
    # the first set is every new person's; the held-out set is each person's own (seeded by the user's id)
    assert (
        held_out_pairs(len(ids), HELDOUT_SIZE, other)[0].tolist()
        != held_out_pairs(len(ids), HELDOUT_SIZE, uid)[0].tolist()
    )
    nxt = _next(client, uid, tok)  # the first set used up, no model yet: uniform, never a pair asked before
    assert nxt["purpose"] == "uniform" and {frozenset(nxt["segments"])} - {frozenset(p) for p in want}
    uni = _next(client, uid, tok, strategy="uniform")
    assert uni["purpose"] == "uniform"
    for bad in ("ACTIVE", "random", ""):
        r = client.get(f"/users/{uid}/queries/next", params={"strategy": bad}, headers=auth(tok))
        assert r.status_code == 422, (bad, r.text)
    r = client.get(f"/users/{other}/queries/next", headers=auth(tok))  # another user's: unknown to ann
    assert r.status_code == 404


def test_after_training_the_next_pairs_are_the_prepared_list_its_ensemble_disagrees_on_most(client):
    """The plan recomputed outside the service from the stored members and the same seed, excluding what was
    asked; the reported accuracy is the members' mean on the held-out answers alone (never trained on)."""
    uid, tok = make_user(client, "ann")
    label(client, uid, tok, 3 * HELDOUT_EVERY, 1.0)
    assert client.post("/reward-models/train", json={"user_ids": [uid]}, headers=auth(ADMIN)).status_code == 202
    run_worker(client)
    ids = _ids(client)
    pool = client.app.state.pool.get()
    index = {sid: i for i, sid in enumerate(ids)}
    with Session(client.app.state.engine) as s:
        rm = s.exec(select(RewardModel).where(RewardModel.user_id == uid)).one()
        asked = s.exec(select(PairQuery).where(PairQuery.user_id == uid).order_by(PairQuery.id)).all()
        answers = {p.query_id: p.choice for p in s.exec(select(Preference).where(Preference.user_id == uid)).all()}
    K = client.app.state.settings.reward_ensemble
    assert rm.members == K >= 2 and len(rm.query_plan) == PLAN_SIZE
    bank, _ = assemble_bank([(local(client.app.state.settings, rm.bank_path), rm.bank_index * K + k) for k in range(K)])
    segs = pool.segments
    exclude = {(index[q.seg_a], index[q.seg_b]) for q in asked}
    plan = most_disagreed(bank, K, segs.obs, segs.act, 0, PLAN_SIZE, plan_seed(uid, 1), PLAN_CANDIDATES, exclude)
    assert rm.query_plan == [[ids[a], ids[b]] for a, b in plan]
    # held-out answers: the members' mean accuracy on them is the accuracy on record
    held = [q for q in asked if q.purpose == "heldout" and answers.get(q.id) in ("a", "b")]
    assert len(held) == 3
    sc = bank.segment_scores(segs.obs, segs.act)  # (K, S)
    acc = [
        np.mean([(sc[k, index[q.seg_a]] > sc[k, index[q.seg_b]]) == (answers[q.id] == "a") for q in held])
        for k in range(K)
    ]
    assert rm.accuracy == pytest.approx(float(np.mean(acc)))
    # the next pairs: the plan in order, every fifth the next held-out pair
    n = len(asked)
    got = [_next(client, uid, tok) for _ in range(2 * HELDOUT_EVERY)]
    want, p = [], 0
    for j in range(n + 1, n + 1 + len(got)):
        if j % HELDOUT_EVERY == 0:
            want.append("heldout")
        else:
            want.append(rm.query_plan[p])
            p += 1
    assert [q["segments"] if q["purpose"] == "active" else q["purpose"] for q in got] == want


def test_a_service_set_to_uniform_draws_at_random_but_keeps_the_held_out_slots(settings):
    with TestClient(create_app(settings.model_copy(update={"query_strategy": "uniform"}))) as c:
        uid, tok = make_user(c, "ann")
        got = [_next(c, uid, tok)["purpose"] for _ in range(HELDOUT_EVERY)]
        assert got == ["uniform"] * (HELDOUT_EVERY - 1) + ["heldout"]
        assert _next(c, uid, tok, strategy="active")["purpose"] == "first"  # the parameter overrides the setting
