"""Traversals: starting one (its parameters are the core's TraversalConfig), the wake it grows, C and G
of every checkpoint, coverage and agreement; who may see them."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
from conftest import ADMIN, TINY, auth, count, detail, forget_artifact, label, make_user, run_worker, train_and_traverse
from sqlalchemy import event
from sqlmodel import Session, col, select

from app.models import (
    SERVICE_HIDDEN_FIELDS,
    SERVICE_TRAVERSAL_DEFAULTS,
    Checkpoint,
    Competence,
    Job,
    TraversalParams,
    TraversalRun,
    attribute_docs,
)
from app.store import local
from curripo_core.traversal import TraversalConfig


def test_a_traversal_grows_a_wake_tree_from_pi0_and_covers_every_user(served):
    client = served.client
    t = client.get(f"/traversals/{served.traversal_id}", headers=auth(ADMIN)).json()
    assert t["status"] == "succeeded"
    assert t["stop_reason"] == "budget" and t["stage_count"] == 2 and len(t["wake"]) == 3
    assert t["wake"][0]["parent_id"] is None
    seen = set()
    for node in t["wake"]:  # a tree in creation order
        assert node["parent_id"] is None or node["parent_id"] in seen
        seen.add(node["checkpoint_id"])
    assert set(t["coverage"]) == {str(u) for u, _ in served.users}
    assert t["params"] == dataclasses.asdict(TraversalParams(**TINY).config())  # every field, as it ran
    listed = client.get("/traversals", headers=auth(ADMIN)).json()
    assert listed[0]["id"] == served.traversal_id and listed[0]["stage_count"] == 2


def test_a_traversal_of_people_only_reports_no_agreement_and_no_g(served):
    t = served.client.get(f"/traversals/{served.traversal_id}", headers=auth(ADMIN)).json()
    assert t["status"] == "succeeded" and t["agreement"] is None
    cells = [cell for per in t["competence"].values() for cell in per.values()]
    assert len(cells) == len(t["wake"]) * len(served.users) >= 1
    assert all(cell["g"] is None and 0 <= cell["c"] <= 1 for cell in cells)


def test_traversals_are_the_admins(served):
    client, (_, tok) = served.client, served.users[0]
    assert client.post("/traversals", json={}, headers=auth(tok)).status_code == 403
    for path in ("/traversals", f"/traversals/{served.traversal_id}"):
        assert client.get(path, headers=auth(tok)).status_code == 403
        assert client.get(path).status_code == 401
    assert client.get("/traversals/999999", headers=auth(ADMIN)).status_code == 404
    r = client.get("/traversals?limit=x", headers=auth(ADMIN))
    assert r.status_code == 422 and "detail" in r.json()


def test_traversal_params_the_core_refuses_answer_422_and_queue_nothing(client):
    bad = [{"c_low": 0.5}, {"q": -1}, {"q": 101}, {"c_lo": 1.5}, {"on_empty": "wait"}, {"branch": "no"}, {"q": 2.5}]
    for params in bad:
        r = client.post("/traversals", json={"params": params}, headers=auth(ADMIN))
        assert r.status_code == 422, (params, r.text)
    for huge in ("Infinity", "1e999", "NaN", "101.0"):  # a KL weight the maths cannot hold: 422, no job
        r = client.post(
            "/traversals",
            content=f'{{"params": {{"beta": {huge}}}}}',
            headers={**auth(ADMIN), "Content-Type": "application/json"},
        )
        assert r.status_code == 422, (huge, r.text)
    r = client.post("/traversals", json={"params": {"beta": 101.0}}, headers=auth(ADMIN))
    # the core's bound, stated in the schema (TRAVERSAL_BOUNDS), names the field itself
    assert r.json()["detail"][0]["loc"] == ["body", "params", "beta"] and "100" in r.json()["detail"][0]["msg"]
    # shorter than a segment: valid for the schema, but its first probe failed in the worker, the job written
    for steps in (1, 24):
        r = client.post("/traversals", json={"params": {"probe_steps": steps}}, headers=auth(ADMIN))
        assert r.status_code == 422, r.text
        err = r.json()["detail"][0]
        assert err["loc"] == ["body", "params", "probe_steps"] and "segments (25 steps)" in err["msg"]
    assert client.post("/traversals", json={}, headers=auth(ADMIN)).status_code == 409  # no bank yet
    assert count(client, Job) == 0


def test_traversal_params_are_every_field_of_the_core_config_with_its_default_and_docstring():
    """Derived, not re-declared: a field added to TraversalConfig is a field of the API (branch too), with
    the core's default except where the service departs from it (on_empty, named in one place), and
    but for the ensemble's fields, which the service's one-model banks cannot read."""
    props = TraversalParams.model_json_schema()["properties"]
    docs = attribute_docs(TraversalConfig)
    fields = [f for f in dataclasses.fields(TraversalConfig) if f.name not in SERVICE_HIDDEN_FIELDS]
    assert list(props) == [f.name for f in fields] and "branch" in props and "start_rule" in props
    assert SERVICE_HIDDEN_FIELDS == {"reward_kappa"} and not SERVICE_HIDDEN_FIELDS & set(props)
    with pytest.raises(ValueError, match="reward_kappa"):
        TraversalParams.model_validate({"reward_kappa": 1.0})  # extra fields are refused: 422 over HTTP
    assert SERVICE_TRAVERSAL_DEFAULTS == {
        "on_empty": "closest",
        "start_rule": "race",
        "lcb_kappa": 1.0,
        "pick": "uncovered",
    }
    core = TraversalConfig()
    assert (core.on_empty, core.start_rule, core.lcb_kappa, core.pick) == ("stop", "best", 0, "paper")
    for f in fields:
        default = SERVICE_TRAVERSAL_DEFAULTS.get(f.name, f.default)
        assert props[f.name]["default"] == default and props[f.name]["description"] == docs[f.name], f.name
    assert TraversalParams().config() == TraversalConfig(**SERVICE_TRAVERSAL_DEFAULTS)
    got = TraversalParams.model_validate({"branch": False, "q": 0}).config()
    assert got == TraversalConfig(branch=False, q=0, **SERVICE_TRAVERSAL_DEFAULTS)


OUT_OF_RANGE = (
    '{"budget_steps": 2147483648}',
    '{"stage_steps": 9223372036854775808}',
    '{"probe_steps": 1000000}',
    '{"reuse_margin": 1e999}',
    '{"c_stop": NaN}',
    '{"on_empty": "stop\\u0000"}',
)


def test_traversal_params_stay_finite_and_inside_an_integer_column(client):
    for raw in OUT_OF_RANGE:
        r = client.post(
            "/traversals", content=f'{{"params": {raw}}}', headers={**auth(ADMIN), "Content-Type": "application/json"}
        )
        assert r.status_code == 422, (raw, r.text)


def stored_tables(client, tid: int) -> tuple[list[int], list[int], np.ndarray, np.ndarray]:
    """(checkpoint ids in wake order, user ids, comp, g) as the competence table stores them (NaN: no g)."""
    with Session(client.app.state.engine) as s:
        users = list(s.get(TraversalRun, tid).user_ids)
        cks = [
            c.id
            for c in s.exec(
                select(Checkpoint).where(Checkpoint.traversal_id == tid).order_by(col(Checkpoint.wake_index))
            ).all()
        ]
        comp, g = np.full((len(cks), len(users)), np.nan), np.full((len(cks), len(users)), np.nan)
        for row in s.exec(select(Competence).where(col(Competence.checkpoint_id).in_(cks))).all():
            w, u = cks.index(row.checkpoint_id), users.index(row.user_id)
            comp[w, u], g[w, u] = row.value, np.nan if row.g is None else row.g
    return cks, users, comp, g


@pytest.mark.pg_slow
def test_traversal_over_scripted_users_stores_g_of_every_checkpoint_and_reports_their_agreement(client):
    from app.ground_truth import checkpoint_g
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
    tid = train_and_traverse(client)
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
    policy, _ = load_checkpoint(local(client.app.state.settings, last.path))
    pop = Population(targets=[[0.0], [1.0]], eta=[[0.5], [0.5]], b=[1.0, 1.0], task="hc-1d")
    again = checkpoint_g(get_task("hc-1d"), policy, pop, TINY["probe_steps"], tid, last.wake_index)
    np.testing.assert_array_equal(again, g[cks.index(last.id), cols])


def test_a_traversal_that_runs_no_stage_says_so_in_its_answer_and_the_service_default_starts_it(client):
    """Nobody admissible (c_lo = 1): the paper's rule (on_empty = "stop") stops at pi_0 and its answer says,
    in words, that no stage ran and why; the service's default (on_empty = "closest") starts it anyway."""
    uid, tok = make_user(client, "far")
    label(client, uid, tok, 6, 4.0)
    tid = train_and_traverse(client, {**TINY, "c_lo": 1.0, "c_stop": 1.0, "on_empty": "stop"})
    t = client.get(f"/traversals/{tid}", headers=auth(ADMIN)).json()
    assert t["status"] == "succeeded" and t["stage_count"] == 0 and t["stop_reason"] == "no_candidate"
    assert t["stop_detail"].startswith("no stage ran: ") and "below c_lo 1" in t["stop_detail"]
    listed = client.get("/traversals", headers=auth(ADMIN)).json()
    assert listed[0]["id"] == tid and listed[0]["stop_detail"] == t["stop_detail"]
    r = client.post("/traversals", json={"params": {**TINY, "c_lo": 1.0, "c_stop": 1.0}}, headers=auth(ADMIN))
    assert r.status_code == 202, r.text
    run_worker(client)
    t2 = client.get(f"/traversals/{r.json()['traversal_id']}", headers=auth(ADMIN)).json()
    assert t2["stage_count"] >= 1 and not t2["stop_detail"].startswith("no stage ran")


def test_a_traversal_asked_for_without_params_runs_with_the_service_defaults(client):
    uid, tok = make_user(client, "bare")
    label(client, uid, tok, 6, 1.0)
    assert client.post("/reward-models/train", json={}, headers=auth(ADMIN)).status_code == 202
    run_worker(client)
    for body in ({}, {"params": None}):
        r = client.post("/traversals", json=body, headers=auth(ADMIN))
        assert r.status_code == 202, r.text
        with Session(client.app.state.engine) as s:
            stored = s.get(TraversalRun, r.json()["traversal_id"]).params
        assert stored == dataclasses.asdict(TraversalConfig(**SERVICE_TRAVERSAL_DEFAULTS))


@pytest.mark.pg_slow
def test_a_traversal_covers_every_trained_user_by_its_latest_model_whichever_job_trained_it(client):
    """ann is trained in one job, bob in a later one of his own: the next traversal covers both (it used to
    take only the latest job's users), says so, and serves both; asked for bob alone it covers bob."""
    from app.models import Assignment

    ann, bob, cid = make_user(client, "ann"), make_user(client, "bob"), make_user(client, "cid")
    for (uid, tok), target in ((ann, 0.0), (bob, 1.0), (cid, 0.5)):
        label(client, uid, tok, 8, target)
    for uid in (ann[0], bob[0]):
        r = client.post("/reward-models/train", json={"user_ids": [uid]}, headers=auth(ADMIN))
        assert r.status_code == 202, r.text
        run_worker(client)
    r = client.post("/traversals", json={"params": TINY}, headers=auth(ADMIN))
    assert r.status_code == 202 and r.json()["user_ids"] == [ann[0], bob[0]], r.text  # not cid: no model
    run_worker(client)
    tid = r.json()["traversal_id"]
    t = client.get(f"/traversals/{tid}", headers=auth(ADMIN)).json()
    assert (
        t["status"] == "succeeded"
        and t["user_ids"] == [ann[0], bob[0]]
        and set(t["coverage"])
        == {
            str(ann[0]),
            str(bob[0]),
        }
    )
    with Session(client.app.state.engine) as s:
        trav = s.get(TraversalRun, tid)
        assert trav is not None and trav.bank_members is not None
        assert len({m[0] for m in trav.bank_members}) == 2  # two training jobs, two bank files
        assert {a.user_id for a in s.exec(select(Assignment).where(Assignment.traversal_id == tid))} == {ann[0], bob[0]}
    r = client.post("/traversals", json={"params": TINY, "user_ids": [bob[0]]}, headers=auth(ADMIN))
    assert r.status_code == 202 and r.json()["user_ids"] == [bob[0]]
    jobs_before = count(client, Job)
    r = client.post("/traversals", json={"params": TINY, "user_ids": [cid[0]]}, headers=auth(ADMIN))
    assert r.status_code == 409 and str(cid[0]) in r.json()["detail"]  # labelled, never trained
    r = client.post("/traversals", json={"params": TINY, "user_ids": [999]}, headers=auth(ADMIN))
    assert r.status_code == 404 and "999" in r.text  # as /reward-models/train answers it
    assert count(client, Job) == jobs_before  # nothing queued by a refusal


@pytest.mark.pg_slow
def test_a_traversals_progress_moves_within_its_first_stage(client):
    """Progress used to count finished stages only, so a one-stage traversal said 0.0 until it ended;
    each PPO rollout now moves it. Every progress write the worker makes to the job row is read off the
    real database connection (SQLAlchemy's cursor event), so nothing depends on polling in time."""
    from sqlalchemy import event

    uid, tok = make_user(client)
    label(client, uid, tok, 8, 1.0)
    assert client.post("/reward-models/train", json={}, headers=auth(ADMIN)).status_code == 202
    run_worker(client)
    # one stage of eight PPO rollouts; c_stop 1: a model that rates pi_0 covered cannot stop it before it starts
    params = {**TINY, "stage_steps": 16384, "budget_steps": 16384, "c_stop": 1.0}
    job = client.post("/traversals", json={"params": params}, headers=auth(ADMIN)).json()["job_id"]
    writes: list[tuple[float, str]] = []

    def grab(conn, cursor, statement, parameters, context, executemany) -> None:
        if statement.lstrip().upper().startswith("UPDATE JOB") and context.compiled is not None:
            p = context.compiled_parameters[0]
            if "progress" in p and "message" in p:
                writes.append((p["progress"], p["message"]))

    engine = client.app.state.engine
    event.listen(engine, "after_cursor_execute", grab)
    try:
        run_worker(client)
    finally:
        event.remove(engine, "after_cursor_execute", grab)
    final = client.get(f"/jobs/{job}", headers=auth(ADMIN)).json()
    assert final["status"] == "succeeded", final  # and run here, by this worker
    within = [p for p, m in writes if "in this stage" in m]
    assert any(0 < p < 1 for p in within), (writes, final)


@pytest.mark.pg_slow
def test_a_user_who_joins_after_a_traversal_is_served_from_its_wake_by_its_own_model(client):
    """Onboarding: dan labels after the traversal over ann and bob finished; his first training serves him
    at once (``how`` = onboarding) the checkpoint his own model rates best over the wake's stored probes,
    recomputed here outside the service; ann's traversal assignment survives her retraining."""
    from app.models import Assignment, RewardModel
    from curripo_core.probes import stored_indices, wake_competence
    from curripo_core.reward_bank import assemble_bank

    ann, bob, dan = make_user(client, "ann"), make_user(client, "bob"), make_user(client, "dan")
    label(client, dan[0], dan[1], 6, 2.0)  # labelled early, trained only after the traversal
    for (uid, tok), target in ((ann, 0.0), (bob, 1.0)):
        label(client, uid, tok, 8, target)
    r = client.post("/reward-models/train", json={"user_ids": [ann[0], bob[0]]}, headers=auth(ADMIN))
    assert r.status_code == 202
    run_worker(client)
    assert client.get(f"/users/{ann[0]}/policy", headers=auth(ann[1])).status_code == 404  # no traversal yet
    r = client.post("/traversals", json={"params": TINY, "user_ids": [ann[0], bob[0]]}, headers=auth(ADMIN))
    run_worker(client)
    tid = r.json()["traversal_id"]
    assert client.get(f"/users/{ann[0]}/policy", headers=auth(ann[1])).json()["how"] == "traversal"

    label(client, dan[0], dan[1], 6, 2.0)
    r = client.post("/reward-models/train", json={"user_ids": [dan[0], ann[0]]}, headers=auth(ADMIN))
    run_worker(client)
    job = client.get(f"/jobs/{r.json()['job_id']}", headers=auth(ADMIN)).json()
    assert job["status"] == "succeeded" and set(job["result"]["onboarded"]) == {str(dan[0])}
    pol = client.get(f"/users/{dan[0]}/policy", headers=auth(dan[1])).json()
    assert pol["how"] == "onboarding" and pol["traversal_id"] == tid
    with Session(client.app.state.engine) as s:
        rm = s.exec(select(RewardModel).where(RewardModel.user_id == dan[0])).one()
        cks = s.exec(
            select(Checkpoint).where(Checkpoint.traversal_id == tid).order_by(col(Checkpoint.wake_index))
        ).all()
        ann_row = s.get(Assignment, ann[0])
        assert ann_row is not None and ann_row.how == "traversal" and ann_row.traversal_id == tid
    work = client.app.state.settings.artifacts / "traversals" / f"t{tid}"
    assert stored_indices(work) == [c.wake_index for c in cks]
    K = rm.members  # the service's ensemble: dan's K models, read as their mean
    bank, stats = assemble_bank(
        [(local(client.app.state.settings, rm.bank_path), rm.bank_index * K + k) for k in range(K)]
    )
    comp = wake_competence(bank, stats, work, [c.wake_index for c in cks], K)[0][:, 0]
    assert pol["checkpoint_id"] == cks[int(np.argmax(comp))].id and pol["competence"] == pytest.approx(comp.max())
    r = client.post(f"/users/{dan[0]}/act", json={"observation": [0.0] * pol["obs_dim"]}, headers=auth(dan[1]))
    assert r.status_code == 200 and len(r.json()["action"]) == pol["act_dim"]

    label(client, dan[0], dan[1], 4, 2.0)  # a later training re-onboards dan, still from the newest wake
    client.post("/reward-models/train", json={"user_ids": [dan[0]]}, headers=auth(ADMIN))
    run_worker(client)
    again = client.get(f"/users/{dan[0]}/policy", headers=auth(dan[1])).json()
    assert again["how"] == "onboarding" and again["traversal_id"] == tid


@pytest.mark.pg_slow
def test_a_continued_traversal_rereads_the_wake_and_grows_stages_only_for_the_user_it_does_not_cover(client):
    """A wake that grows: ann and bob's finished traversal, continued after dan (who wants to run far faster)
    joined: the inherited checkpoints keep their tree and users, are read again by the current models (ann and
    bob's unchanged, so their competences are exactly the parent's), the one stage it grows is for dan, its
    steps are its own, and dan is served from the grown wake."""
    from app.models import Competence

    ann, bob, dan = (make_user(client, n) for n in ("ann", "bob", "dan"))
    for (uid, tok), target in ((ann, 0.0), (bob, 0.5)):
        label(client, uid, tok, 8, target)
    tid = train_and_traverse(client, {**TINY, "c_stop": 1.0, "q": 0})  # one stage each, no reuse: both spent
    parent = client.get(f"/traversals/{tid}", headers=auth(ADMIN)).json()
    label(client, dan[0], dan[1], 8, 3.0)
    r = client.post("/reward-models/train", json={"user_ids": [dan[0]]}, headers=auth(ADMIN))
    run_worker(client)
    assert client.get(f"/users/{dan[0]}/policy", headers=auth(dan[1])).json()["how"] == "onboarding"

    body = {"continue": tid, "params": {"budget_steps": 2048}}  # the parent's settings, this one replaced
    r = client.post("/traversals", json=body, headers=auth(ADMIN))
    assert r.status_code == 202, r.text
    assert r.json()["user_ids"] == sorted([ann[0], bob[0], dan[0]])
    run_worker(client)
    grown = client.get(f"/traversals/{r.json()['traversal_id']}", headers=auth(ADMIN)).json()
    assert grown["status"] == "succeeded" and grown["continued_from"] == tid
    assert grown["params"] == {**parent["params"], "budget_steps": 2048}
    W0 = len(parent["wake"])
    assert grown["inherited"] == W0 and [n["inherited"] for n in grown["wake"]] == [True] * W0 + [False]
    assert [(n["user_id"], n["stage"]) for n in grown["wake"][:W0]] == [
        (n["user_id"], n["stage"]) for n in parent["wake"]
    ]
    new = grown["wake"][W0]
    assert new["user_id"] == dan[0] and new["parent_id"] in [n["checkpoint_id"] for n in grown["wake"][:W0]]
    assert grown["stage_count"] == 1 and 2048 <= grown["env_steps"] < 2048 + TINY["stage_steps"]
    job = client.get(f"/jobs/{grown['job_id']}", headers=auth(ADMIN)).json()  # its job says the same (it said
    assert (job["result"]["stages"], job["result"]["env_steps"]) == (1, grown["env_steps"])  # 1 + the parent's)
    # the inherited checkpoints read again by ann's and bob's unchanged models: the parent's competences
    for old, again in zip(parent["wake"], grown["wake"]):
        for u in (ann[0], bob[0]):
            assert grown["competence"][str(again["checkpoint_id"])][str(u)]["c"] == pytest.approx(
                parent["competence"][str(old["checkpoint_id"])][str(u)]["c"], abs=1e-12
            )
    pol = client.get(f"/users/{dan[0]}/policy", headers=auth(dan[1])).json()
    assert pol["how"] == "traversal" and pol["traversal_id"] == grown["id"]
    with Session(client.app.state.engine) as s:  # one competence per checkpoint and user of the grown wake
        ids = [n["checkpoint_id"] for n in grown["wake"]]
        assert len(s.exec(select(Competence).where(col(Competence.checkpoint_id).in_(ids))).all()) == 3 * len(ids)
    # and a continuation of the continuation reads the probes it copied
    r = client.post("/traversals", json={"continue": grown["id"]}, headers=auth(ADMIN))  # everyone spent: no stage
    assert r.status_code == 202, r.text
    run_worker(client)
    again = client.get(f"/traversals/{r.json()['traversal_id']}", headers=auth(ADMIN)).json()
    assert again["status"] == "succeeded" and again["inherited"] == W0 + 1 and again["stage_count"] == 0
    assert again["stop_reason"] == "no_candidate" and again["env_steps"] == 0
    assert client.get(f"/jobs/{again['job_id']}", headers=auth(ADMIN)).json()["result"]["stages"] == 0


def test_continuing_a_traversal_unknown_unfinished_of_another_task_or_without_probes_is_refused_and_writes_nothing(
    client,
):
    from app.models import TraversalRun

    uid, tok = make_user(client, "ann")
    label(client, uid, tok, 6, 0.0)
    tid = train_and_traverse(client, {**TINY, "c_stop": 0.0})
    before = (count(client, TraversalRun), count(client, Job))
    r = client.post("/traversals", json={"continue": 999_999}, headers=auth(ADMIN))
    assert r.status_code == 404 and "999999" in detail(r)
    for bad in (0, -1, "1", 2**63):
        r = client.post("/traversals", json={"continue": bad}, headers=auth(ADMIN))
        assert r.status_code == 422, (bad, r.text)
    r = client.post("/traversals", json={"continue": tid, "params": {"beta": -1.0}}, headers=auth(ADMIN))
    assert r.status_code == 422 and "beta" in r.text
    with Session(client.app.state.engine) as s:  # a parent stored with a setting today's rules refuse
        row = s.get(TraversalRun, tid)
        row.params = {**row.params, "probe_steps": 0}
        s.add(row)
        s.commit()
    r = client.post("/traversals", json={"continue": tid, "params": {"beta": 0.5}}, headers=auth(ADMIN))
    assert r.status_code == 422 and "break the traversal's rules" in detail(r) and "probe_steps" in detail(r), r.text
    r = client.post("/traversals", json={"continue": tid, "params": {"probe_steps": 100}}, headers=auth(ADMIN))
    assert r.status_code == 202  # the field given replaces the parent's
    client.post(f"/jobs/{r.json()['job_id']}/cancel", headers=auth(ADMIN))
    before = (before[0] + 1, before[1] + 1)
    r = client.post("/traversals", json={"continue": tid, "parms": {}}, headers=auth(ADMIN))
    assert r.status_code == 422
    r = client.post("/traversals", json={"continue": tid}, headers=auth(tok))
    assert r.status_code == 403
    queued = client.post("/traversals", json={"params": TINY}, headers=auth(ADMIN)).json()["traversal_id"]
    r = client.post("/traversals", json={"continue": queued}, headers=auth(ADMIN))
    assert r.status_code == 409 and "queued" in detail(r)
    client.post(
        f"/jobs/{client.get(f'/traversals/{queued}', headers=auth(ADMIN)).json()['job_id']}/cancel", headers=auth(ADMIN)
    )
    r = client.post("/traversals", json={"continue": queued}, headers=auth(ADMIN))
    assert r.status_code == 409 and "cancelled" in detail(r)
    with Session(client.app.state.engine) as s:  # a traversal whose job failed
        job = s.get(Job, s.get(TraversalRun, queued).job_id)
        job.status = "failed"
        s.add(job)
        s.commit()
    r = client.post("/traversals", json={"continue": queued}, headers=auth(ADMIN))
    assert r.status_code == 409 and "failed" in detail(r)
    with Session(client.app.state.engine) as s:  # a wake of another task: Hopper's 11 observations
        for ck in s.exec(select(Checkpoint).where(Checkpoint.traversal_id == tid)).all():
            ck.obs_dim = 11
            s.add(ck)
        s.commit()
    r = client.post("/traversals", json={"continue": tid}, headers=auth(ADMIN))
    assert r.status_code == 409 and "another task" in detail(r) and "[11]" in detail(r), r.text
    with Session(client.app.state.engine) as s:
        for ck in s.exec(select(Checkpoint).where(Checkpoint.traversal_id == tid)).all():
            ck.obs_dim = 17
            s.add(ck)
        s.commit()
    probes = client.app.state.settings.traversal_dir(tid) / "probes"
    forget_artifact(client, probes / "probe_0000.npz")  # here and in the artifact store: as a wake from before it
    r = client.post("/traversals", json={"continue": tid}, headers=auth(ADMIN))
    assert r.status_code == 409 and "no stored probe segments of checkpoints [0]" in detail(r)
    assert (count(client, TraversalRun), count(client, Job)) == (before[0] + 1, before[1] + 1)  # the queued one only


def test_every_transaction_that_writes_a_job_and_its_traversal_row_locks_the_job_row_first(client):
    """One lock order for the two rows (the stale sweep, a cancel and a run's end write the job, then the traversal):
    a transaction taking them the other way round deadlocks against the sweep on PostgreSQL. Read from the SQL the
    engine sends, over a whole traversal run by the worker and a cancelled one."""
    eng = client.app.state.engine
    writes: list[list[str]] = []

    def begin(conn):
        conn.info["rows"] = []

    def sent(conn, cursor, statement, parameters, context, executemany):
        m = re.match(r"\s*UPDATE (job|traversal)\b", statement, re.IGNORECASE)
        if m is not None:
            conn.info.setdefault("rows", []).append(m.group(1).lower())

    def commit(conn):
        writes.append(conn.info.pop("rows", []))

    for name, fn in (("begin", begin), ("before_cursor_execute", sent), ("commit", commit)):
        event.listen(eng, name, fn)
    try:
        users = [make_user(client, n) for n in ("ann", "bob")]
        for (uid, tok), target in zip(users, (0.0, 1.0)):
            label(client, uid, tok, 8, target)
        tid = train_and_traverse(client)
        r = client.post("/traversals", json={"params": TINY}, headers=auth(ADMIN))
        assert r.status_code == 202, r.text
        assert client.post(f"/jobs/{r.json()['job_id']}/cancel", headers=auth(ADMIN)).status_code == 200
    finally:
        for name, fn in (("begin", begin), ("before_cursor_execute", sent), ("commit", commit)):
            event.remove(eng, name, fn)
    assert client.get(f"/traversals/{tid}", headers=auth(ADMIN)).json()["status"] == "succeeded"
    both = [w for w in writes if "job" in w and "traversal" in w]
    assert len(both) >= 3  # the traversal's start, each stage's rows, its end; the cancel
    assert all(w.index("job") < w.index("traversal") for w in both), both


@pytest.mark.slow  # two trainings and a traversal, handed back and resumed, on each database (~40 s each)
def test_a_model_trained_while_a_traversal_runs_rereads_its_wake_from_the_next_round_on(client):
    """The service's models follow the policies through its people. ann's traversal runs with her first model
    until it has recorded a stage, and its worker is stopped (a restart: the job is handed back); ann changes her
    mind (8 more labels, to run fast) and is trained again; the resumed traversal reads her first model again
    (its saved round) and her new one from its next round's end. Every competence it then reports, those it had
    recorded under her first model included, is the new models' reading of the stored probes, and she is
    served its argmax."""
    import json
    import threading
    import time

    from app.executors import Executors
    from app.jobs import work_loop
    from app.models import Assignment, RewardModel
    from app.pool_state import PoolState
    from curripo_core.probes import wake_competence
    from curripo_core.reward_bank import assemble_bank, member_rows

    app = client.app
    st, engine = app.state.settings, app.state.engine
    table = Executors(st, engine, PoolState(st, engine)).table()
    ann, bob = make_user(client, "ann"), make_user(client, "bob")
    for (uid, tok), target in ((ann, 0.0), (bob, 1.0)):
        label(client, uid, tok, 8, target)
    assert client.post("/reward-models/train", json={}, headers=auth(ADMIN)).status_code == 202
    run_worker(client)
    params = {**TINY, "c_stop": 1.0, "budget_steps": 4 * TINY["stage_steps"]}
    r = client.post("/traversals", json={"params": params}, headers=auth(ADMIN))
    assert r.status_code == 202, r.text
    tid, jid = r.json()["traversal_id"], r.json()["job_id"]

    stop = threading.Event()
    worker = threading.Thread(target=work_loop, args=(engine, table, stop, 0.02), daemon=True)
    worker.start()
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        with Session(engine) as s:
            trav = s.get(TraversalRun, tid)
            if trav is not None and trav.stage_count >= 1:
                break
        time.sleep(0.02)
    stop.set()  # handed back at its next report, in its second stage
    worker.join(120)
    with Session(engine) as s:
        job = s.get(Job, jid)
        assert job is not None and job.status == "queued", (job.status, job.message)
        before_ids = {c.wake_index: c.id for c in s.exec(select(Checkpoint).where(Checkpoint.traversal_id == tid))}
    assert len(before_ids) >= 2  # pi_0 and the first stage, recorded under ann's first model

    label(client, ann[0], ann[1], 8, 3.0)
    assert client.post("/reward-models/train", json={"user_ids": [ann[0]]}, headers=auth(ADMIN)).status_code == 202
    work_loop(engine, table, once=True, lane="short")
    run_worker(client)  # the traversal resumed

    t = client.get(f"/traversals/{tid}", headers=auth(ADMIN)).json()
    assert t["status"] == "succeeded" and t["stage_count"] > len(before_ids) - 1, t
    with Session(engine) as s:
        rms = s.exec(select(RewardModel)).all()
        trav = s.get(TraversalRun, tid)
        served = s.get(Assignment, ann[0])
    assert trav is not None and trav.bank_members is not None
    now = {m.user_id: m for m in rms if m.version == (2 if m.user_id == ann[0] else 1)}
    first = {m.user_id: m for m in rms if m.version == 1}
    K = now[ann[0]].members

    def rows(models) -> list:
        return [[models[u].bank_path, r] for u in (ann[0], bob[0]) for r in member_rows(models[u].bank_index, K)]

    work = st.artifacts / "traversals" / f"t{tid}"
    keys = [json.loads(f.read_text())["key"] for f in sorted(work.glob("models_*.json"))]
    assert keys[0] == rows(first) and keys[-1] == rows(now)  # her first model's rounds, then her new one's

    def reading(models) -> np.ndarray:
        bank, stats = assemble_bank([(local(st, p), r) for p, r in rows(models)])
        return wake_competence(bank, stats, work, list(range(len(t["wake"]))), K)[0]

    want, old = reading(now), reading(first)
    assert np.abs(old[:, 0] - want[:, 0]).max() > 1e-3  # her first model reads the wake otherwise
    assert [n["checkpoint_id"] for n in t["wake"][: len(before_ids)]] == [before_ids[w] for w in sorted(before_ids)]
    for w, node in enumerate(t["wake"]):  # the checkpoints recorded before the change included
        for i, u in enumerate((ann[0], bob[0])):
            assert t["competence"][str(node["checkpoint_id"])][str(u)]["c"] == pytest.approx(want[w, i], abs=1e-9)
    assert served is not None and served.traversal_id == tid
    assert served.checkpoint_id == t["wake"][int(np.argmax(want[:, 0]))]["checkpoint_id"]
