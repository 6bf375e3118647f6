"""Migrations, the job queue's atomic claim, and a worker killed mid-traversal (real processes)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from conftest import ADMIN, TINY, auth, count, label, make_user, run_worker, train_and_traverse
from sqlalchemy import inspect
from sqlmodel import Session, SQLModel, select

from app.db import make_engine, upgrade
from app.jobs import Superseded, claim, end_traversal_row, enqueue, requeue_stale, requeue_stalled, run_one, work_loop
from app.models import (  # importing app.models registers every table for the drift check
    Checkpoint,
    Competence,
    Job,
    JobStatus,
    PairQuery,
    TraversalRun,
    pk,
)

TABLES = {
    "user",
    "segment",
    "query",
    "preference",
    "rewardmodel",
    "job",
    "traversal",
    "checkpoint",
    "competence",
    "assignment",
}


def test_migrations_from_empty_to_head_without_drift(db_url):
    from alembic import command

    from app.db import alembic_config

    upgrade(db_url)
    eng = make_engine(db_url)
    assert TABLES <= set(inspect(eng).get_table_names())
    with eng.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), SQLModel.metadata)
    assert diff == [], f"models and migrations disagree: {diff}"
    command.downgrade(alembic_config(db_url), "base")
    assert not (TABLES & set(inspect(eng).get_table_names()))
    upgrade(db_url)  # and back up again
    assert TABLES <= set(inspect(eng).get_table_names())
    eng.dispose()


def test_make_migration_writes_the_next_numbered_revision_and_no_ops_without_drift(tmp_path):
    """`make migration m=...` autogenerates against head: with models and schema in step, the new
    revision follows the last one and changes nothing; an empty message is refused."""
    import shutil

    import pytest

    from app.db import MIGRATIONS, make_revision

    scripts = tmp_path / "migrations"
    shutil.copytree(MIGRATIONS, scripts, ignore=shutil.ignore_patterns("__pycache__"))
    last = max(int(f.name[:4]) for f in (scripts / "versions").glob("[0-9][0-9][0-9][0-9]_*.py"))
    path = make_revision("nothing changes", scripts)
    text = path.read_text()
    assert path.name == f"{last + 1:04d}_nothing_changes.py"
    assert f"revision = '{last + 1:04d}'" in text and f"down_revision = '{last:04d}'" in text
    body = text.split("def upgrade() -> None:", 1)[1].split("def downgrade", 1)[0]
    assert "op." not in body, body
    with pytest.raises(ValueError, match="message"):
        make_revision("  ", scripts)
    assert len(list((scripts / "versions").glob("*.py"))) == last + 1  # the refused one wrote nothing


def columns(eng, table: str) -> set[str]:
    return {c["name"] for c in inspect(eng).get_columns(table)}


def test_migration_0003_adds_ground_truth_columns_keeps_rows_and_round_trips(db_url):
    """0002 -> head adds user.scripted and competence.g (nullable: existing rows are people, G unknown);
    head -> 0002 drops exactly those and keeps the rows; and up again."""
    import sqlalchemy as sa
    from alembic import command

    from app.db import alembic_config

    upgrade(db_url, "0002")
    eng = make_engine(db_url)
    assert "scripted" not in columns(eng, "user") and "g" not in columns(eng, "competence")
    with eng.begin() as c:
        c.execute(sa.text("INSERT INTO \"user\" (name, token_hash, created_at) VALUES ('ann', 'h', CURRENT_TIMESTAMP)"))
    upgrade(db_url)
    assert "scripted" in columns(eng, "user") and "g" in columns(eng, "competence")
    with eng.connect() as c:
        assert c.execute(sa.text('SELECT name, scripted FROM "user"')).all() == [("ann", None)]
    command.downgrade(alembic_config(db_url), "0002")
    assert "scripted" not in columns(eng, "user") and "g" not in columns(eng, "competence")
    with eng.connect() as c:
        assert c.execute(sa.text('SELECT name FROM "user"')).all() == [("ann",)]
    upgrade(db_url)
    assert "scripted" in columns(eng, "user") and "g" in columns(eng, "competence")
    eng.dispose()


def _raw_traversal_job(c) -> int:
    """A finished traversal job row written in SQL (an old revision's schema has no models); its id."""
    import sqlalchemy as sa

    c.execute(
        sa.text(
            "INSERT INTO job (kind, status, progress, message, params, attempts, cancel_requested, "
            "created_at) VALUES ('traversal', 'succeeded', 1, '', '{}', 1, false, CURRENT_TIMESTAMP)"
        )
    )
    return c.execute(sa.text("SELECT max(id) FROM job")).scalar_one()


def test_migration_0005_rewrites_q_to_count_reuses_and_round_trips(db_url):
    """q counted every stage (q = 2: one reuse) and now counts reuses: 0004 -> 0005 rewrites each stored
    traversal's q to q - 1 (a row without q gets the old default's meaning, 1); down adds 1 back."""
    import json

    import sqlalchemy as sa
    from alembic import command

    from app.db import alembic_config

    upgrade(db_url, "0004")
    eng = make_engine(db_url)
    with eng.begin() as c:
        jid = _raw_traversal_job(c)
        for params in ({"q": 2, "c_lo": 0.5}, {"q": 1}, {"c_lo": 0.6}):
            c.execute(
                sa.text(
                    "INSERT INTO traversal (job_id, status, params, user_ids, stage_count, env_steps, "
                    "created_at) VALUES (:j, 'succeeded', :p, '[]', 0, 0, CURRENT_TIMESTAMP)"
                ),
                {"j": jid, "p": json.dumps(params)},
            )

    def stored() -> list[dict]:
        with eng.connect() as c:
            rows = c.execute(sa.text("SELECT params FROM traversal ORDER BY id")).scalars().all()
        return [r if isinstance(r, dict) else json.loads(r) for r in rows]

    upgrade(db_url, "0005")
    assert stored() == [{"q": 1, "c_lo": 0.5}, {"q": 0}, {"c_lo": 0.6, "q": 1}]
    command.downgrade(alembic_config(db_url), "0004")
    assert stored() == [{"q": 2, "c_lo": 0.5}, {"q": 1}, {"c_lo": 0.6, "q": 2}]
    upgrade(db_url)
    eng.dispose()


def test_migration_0006_names_each_stored_traversals_members_in_its_banks_order_and_round_trips(db_url):
    """A traversal stored before 0006 ran over one bank file, its i-th user at index i: 0006 writes
    exactly that as its members; down gives such a traversal its bank_path back (and only such a one)."""
    import json

    import sqlalchemy as sa
    from alembic import command

    from app.db import alembic_config

    upgrade(db_url, "0005")
    eng = make_engine(db_url)
    with eng.begin() as c:
        jid = _raw_traversal_job(c)
        for users, path in (([4, 7, 9], "/a/bank-job3.safetensors"), ([], None)):
            c.execute(
                sa.text(
                    "INSERT INTO traversal (job_id, status, params, user_ids, bank_path, stage_count, env_steps, "
                    "created_at) VALUES (:j, 'succeeded', '{}', :u, :b, 0, 0, CURRENT_TIMESTAMP)"
                ),
                {"j": jid, "u": json.dumps(users), "b": path},
            )

    def stored(col: str) -> list:
        with eng.connect() as c:
            rows = c.execute(sa.text(f"SELECT {col} FROM traversal ORDER BY id")).scalars().all()
        return [json.loads(r) if isinstance(r, str) and col == "bank_members" else r for r in rows]

    upgrade(db_url, "0006")
    path = "/a/bank-job3.safetensors"
    assert stored("bank_members") == [[[path, 0], [path, 1], [path, 2]], None]
    with eng.begin() as c:  # a traversal of today's kind: members from two files, no bank_path
        c.execute(sa.text("UPDATE traversal SET bank_path = NULL"))
        c.execute(
            sa.text("UPDATE traversal SET bank_members = :m WHERE id = (SELECT max(id) FROM traversal)"),
            {"m": json.dumps([["/b", 0], ["/c", 0]])},
        )
    command.downgrade(alembic_config(db_url), "0005")
    assert stored("bank_path") == [path, None]  # the mixed one cannot be said by one file
    upgrade(db_url)
    eng.dispose()


def test_migration_0007_says_every_stored_assignment_was_a_traversals_and_round_trips(db_url):
    import sqlalchemy as sa
    from alembic import command

    from app.db import alembic_config

    upgrade(db_url, "0006")
    eng = make_engine(db_url)
    with eng.begin() as c:
        jid = _raw_traversal_job(c)
        c.execute(sa.text("INSERT INTO \"user\" (name, token_hash, created_at) VALUES ('u', 'h', CURRENT_TIMESTAMP)"))
        c.execute(
            sa.text(
                "INSERT INTO traversal (job_id, status, params, user_ids, stage_count, env_steps, created_at) "
                "VALUES (:j, 'succeeded', '{}', '[1]', 0, 0, CURRENT_TIMESTAMP)"
            ),
            {"j": jid},
        )
        tid = c.execute(sa.text("SELECT max(id) FROM traversal")).scalar()
        c.execute(
            sa.text(
                "INSERT INTO checkpoint (traversal_id, wake_index, stage, path, sha256, obs_dim, act_dim, created_at)"
                " VALUES (:t, 0, 0, 'p', 's', 17, 6, CURRENT_TIMESTAMP)"
            ),
            {"t": tid},
        )
        ck = c.execute(sa.text("SELECT max(id) FROM checkpoint")).scalar()
        uid = c.execute(sa.text('SELECT max(id) FROM "user"')).scalar()
        c.execute(
            sa.text(
                "INSERT INTO assignment (user_id, checkpoint_id, traversal_id, competence, updated_at) "
                "VALUES (:u, :c, :t, 0.5, CURRENT_TIMESTAMP)"
            ),
            {"u": uid, "c": ck, "t": tid},
        )
    upgrade(db_url, "0007")
    with eng.connect() as c:
        assert c.execute(sa.text("SELECT how, competence FROM assignment")).all() == [("traversal", 0.5)]
    command.downgrade(alembic_config(db_url), "0006")
    with eng.connect() as c:
        assert c.execute(sa.text("SELECT competence FROM assignment")).scalars().all() == [0.5]
        assert "how" not in {col["name"] for col in inspect(c).get_columns("assignment")}
    upgrade(db_url)
    eng.dispose()


def test_migration_0008_says_every_stored_traversal_grew_from_pi0_and_round_trips(db_url):
    import sqlalchemy as sa
    from alembic import command

    from app.db import alembic_config

    upgrade(db_url, "0007")
    eng = make_engine(db_url)
    with eng.begin() as c:
        jid = _raw_traversal_job(c)
        c.execute(
            sa.text(
                "INSERT INTO traversal (job_id, status, params, user_ids, stage_count, env_steps, created_at) "
                "VALUES (:j, 'succeeded', '{}', '[]', 3, 1200, CURRENT_TIMESTAMP)"
            ),
            {"j": jid},
        )
    upgrade(db_url, "0008")
    with eng.begin() as c:
        assert c.execute(sa.text("SELECT continued_from, inherited, stage_count FROM traversal")).all() == [
            (None, 0, 3)
        ]
        parent = c.execute(sa.text("SELECT max(id) FROM traversal")).scalar()
        c.execute(
            sa.text(
                "INSERT INTO traversal (job_id, status, params, user_ids, stage_count, env_steps, created_at, "
                "continued_from, inherited) VALUES (:j, 'queued', '{}', '[]', 0, 0, CURRENT_TIMESTAMP, :p, 4)"
            ),
            {"j": jid, "p": parent},
        )
    if db_url.startswith("postgresql"):  # the parent is a real traversal's (SQLite checks no foreign key here)
        with pytest.raises(sa.exc.IntegrityError), eng.begin() as c:
            c.execute(sa.text("UPDATE traversal SET continued_from = 999999 WHERE continued_from IS NOT NULL"))
    command.downgrade(alembic_config(db_url), "0007")
    with eng.connect() as c:
        assert c.execute(sa.text("SELECT stage_count FROM traversal ORDER BY id")).scalars().all() == [3, 0]
        assert "inherited" not in {col["name"] for col in inspect(c).get_columns("traversal")}
    upgrade(db_url)
    eng.dispose()


def test_migration_0009_says_every_stored_query_was_uniform_and_every_model_one_and_round_trips(db_url):
    import sqlalchemy as sa
    from alembic import command

    from app.db import alembic_config

    upgrade(db_url, "0008")
    eng = make_engine(db_url)
    with eng.begin() as c:
        jid = _raw_traversal_job(c)
        c.execute(sa.text("INSERT INTO \"user\" (name, token_hash, created_at) VALUES ('u', 'h', CURRENT_TIMESTAMP)"))
        uid = c.execute(sa.text('SELECT max(id) FROM "user"')).scalar()
        for i in (0, 1):
            c.execute(sa.text("INSERT INTO segment (task, pool_key, pool_index) VALUES ('hc-1d', 'k', :i)"), {"i": i})
        a, b = c.execute(sa.text("SELECT id FROM segment ORDER BY id")).scalars().all()
        c.execute(
            sa.text("INSERT INTO query (user_id, seg_a, seg_b, created_at) VALUES (:u, :a, :b, CURRENT_TIMESTAMP)"),
            {"u": uid, "a": a, "b": b},
        )
        c.execute(
            sa.text(
                "INSERT INTO rewardmodel (user_id, version, label_count, bank_path, bank_index, job_id, created_at) "
                "VALUES (:u, 1, 3, 'p', 0, :j, CURRENT_TIMESTAMP)"
            ),
            {"u": uid, "j": jid},
        )
    upgrade(db_url, "0009")
    with eng.connect() as c:
        assert c.execute(sa.text("SELECT purpose FROM query")).scalars().all() == ["uniform"]
        assert c.execute(sa.text("SELECT members, query_plan, label_count FROM rewardmodel")).all() == [(1, None, 3)]
    command.downgrade(alembic_config(db_url), "0008")
    with eng.connect() as c:
        assert "purpose" not in {col["name"] for col in inspect(c).get_columns("query")}
        assert c.execute(sa.text("SELECT label_count FROM rewardmodel")).scalars().all() == [3]
    upgrade(db_url)
    eng.dispose()


def test_migration_0010_keeps_pool_segments_and_down_removes_probe_segments_with_their_queries(db_url):
    """0010 lets a segment be a checkpoint's probe segment: stored pool segments keep their rows and queries
    (checkpoint_id NULL); the same probe segment twice is refused; the downgrade, whose schema cannot hold a
    probe segment, removes them with every query and answer that named one, and leaves the rest."""
    import sqlalchemy as sa
    from alembic import command
    from sqlalchemy.exc import IntegrityError

    from app.db import alembic_config

    upgrade(db_url, "0009")
    eng = make_engine(db_url)
    with eng.begin() as c:
        jid = _raw_traversal_job(c)
        c.execute(sa.text("INSERT INTO \"user\" (name, token_hash, created_at) VALUES ('u', 'h', CURRENT_TIMESTAMP)"))
        uid = c.execute(sa.text('SELECT max(id) FROM "user"')).scalar()
        for i in (0, 1):
            c.execute(sa.text("INSERT INTO segment (task, pool_key, pool_index) VALUES ('hc-1d', 'k', :i)"), {"i": i})
        a, b = c.execute(sa.text("SELECT id FROM segment ORDER BY id")).scalars().all()
        c.execute(
            sa.text("INSERT INTO query (user_id, seg_a, seg_b, created_at) VALUES (:u, :a, :b, CURRENT_TIMESTAMP)"),
            {"u": uid, "a": a, "b": b},
        )
        c.execute(
            sa.text(
                "INSERT INTO traversal (job_id, status, params, user_ids, stage_count, env_steps, created_at) "
                "VALUES (:j, 'succeeded', '{}', '[1]', 0, 0, CURRENT_TIMESTAMP)"
            ),
            {"j": jid},
        )
        tid = c.execute(sa.text("SELECT max(id) FROM traversal")).scalar()
        c.execute(
            sa.text(
                "INSERT INTO checkpoint (traversal_id, wake_index, stage, path, sha256, obs_dim, act_dim, created_at)"
                " VALUES (:t, 0, 0, 'p', 's', 17, 6, CURRENT_TIMESTAMP)"
            ),
            {"t": tid},
        )
        ck = c.execute(sa.text("SELECT max(id) FROM checkpoint")).scalar()
    upgrade(db_url, "0010")
    probe = sa.text("INSERT INTO segment (task, pool_key, checkpoint_id, probe_index) VALUES ('hc-1d', 'k', :c, 3)")
    with eng.begin() as c:
        assert c.execute(sa.text("SELECT pool_index, checkpoint_id FROM segment ORDER BY id")).all() == [
            (0, None),
            (1, None),
        ]
        c.execute(probe, {"c": ck})
        p = c.execute(sa.text("SELECT max(id) FROM segment")).scalar()
        c.execute(
            sa.text("INSERT INTO query (user_id, seg_a, seg_b, created_at) VALUES (:u, :a, :p, CURRENT_TIMESTAMP)"),
            {"u": uid, "a": a, "p": p},
        )
        pq = c.execute(sa.text("SELECT max(id) FROM query")).scalar()
        c.execute(
            sa.text(
                "INSERT INTO preference (query_id, user_id, choice, created_at) VALUES (:q, :u, 'a', CURRENT_TIMESTAMP)"
            ),
            {"q": pq, "u": uid},
        )
    with pytest.raises(IntegrityError), eng.begin() as c:
        c.execute(probe, {"c": ck})  # the same probe segment twice
    command.downgrade(alembic_config(db_url), "0009")
    with eng.connect() as c:
        assert c.execute(sa.text("SELECT pool_index FROM segment ORDER BY id")).scalars().all() == [0, 1]
        assert c.execute(sa.text("SELECT seg_a, seg_b FROM query")).all() == [(a, b)]
        assert c.execute(sa.text("SELECT count(*) FROM preference")).scalar() == 0
        assert "checkpoint_id" not in {col["name"] for col in inspect(c).get_columns("segment")}
    upgrade(db_url)
    eng.dispose()


def test_a_short_lane_worker_claims_training_before_an_older_traversal_and_nothing_else(db_url):
    """A person's own training never waits behind a traversal: a short-lane worker takes the training job
    queued after a traversal job, and leaves the traversal (and a pool build) to a worker of any kind."""
    from app.jobs import LANES
    from app.models import JobKind

    upgrade(db_url)
    eng = make_engine(db_url)
    with Session(eng) as s:
        trav = enqueue(s, JobKind.traversal).id
        build = enqueue(s, JobKind.pool_build).id
        train = enqueue(s, JobKind.train_reward_models).id
    assert claim(eng, "short-1", LANES["short"]) == train
    assert claim(eng, "short-1", LANES["short"]) is None  # the rest are not its kind
    assert claim(eng, "any-1", LANES["any"]) == trav
    assert claim(eng, "any-1") == build
    eng.dispose()


def test_training_runs_one_job_at_a_time_whichever_lane_asks(db_url):
    """Two lanes could train one user twice at once; a training job waits while another runs, and other
    kinds still go on meanwhile."""
    from app.jobs import LANES
    from app.models import JobKind

    upgrade(db_url)
    eng = make_engine(db_url)
    with Session(eng) as s:
        first = enqueue(s, JobKind.train_reward_models).id
        second = enqueue(s, JobKind.train_reward_models).id
        trav = enqueue(s, JobKind.traversal).id
    assert claim(eng, "short-1", LANES["short"]) == first
    assert claim(eng, "any-1") == trav  # the second training waits; the traversal does not
    assert claim(eng, "short-1", LANES["short"]) is None and claim(eng, "any-1") is None
    with Session(eng) as s:
        job = s.get(Job, first)
        job.status = "succeeded"
        s.add(job)
        s.commit()
    assert claim(eng, "any-1") == second
    eng.dispose()


def test_a_worker_of_an_unknown_lane_is_refused_before_it_starts(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "app.cli", "worker", "--lane", "fast"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "CURRIPO_DATA_DIR": str(tmp_path)},
    )
    assert r.returncode == 2 and "--lane" in r.stderr and "short" in r.stderr


def test_two_workers_never_claim_one_job(db_url):
    upgrade(db_url)
    eng = make_engine(db_url)
    with Session(eng) as s:
        ids = [enqueue(s, "noop", {"i": i}).id for i in range(60)]
    got: dict[str, list[int]] = {"w1": [], "w2": [], "w3": []}
    barrier = threading.Barrier(3)

    def work(name):
        barrier.wait()
        while (jid := claim(eng, name)) is not None:
            got[name].append(jid)

    threads = [threading.Thread(target=work, args=(n,)) for n in got]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    claimed = sum(got.values(), [])
    assert sorted(claimed) == ids  # every job once, none twice
    with Session(eng) as s:
        jobs = s.exec(select(Job)).all()
        assert all(j.status == "running" and j.attempts == 1 for j in jobs)
        assert {j.worker_id for j in jobs} <= set(got)
    eng.dispose()


def test_stale_job_requeued_then_failed_after_max_attempts(db_url):
    upgrade(db_url)
    eng = make_engine(db_url)
    with Session(eng) as s:
        jid = enqueue(s, "noop").id
    for attempt in (1, 2, 3):
        assert claim(eng, "w") == jid
        time.sleep(0.05)
        assert requeue_stale(eng, stale_s=0.0) == [jid]
        with Session(eng) as s:
            job = s.get(Job, jid)
            assert job.attempts == attempt
            assert job.status == ("failed" if attempt == 3 else "queued")
    assert "stopped heartbeating 3 times" in job.error
    eng.dispose()


def test_a_run_presumed_dead_stops_and_writes_nothing_once_its_job_was_taken(db_url):
    """Fencing: worker A stalls past the stale limit, its job is re-queued and claimed by B. A's next
    progress report stops it (Superseded) and A's end is never written over B's row."""
    upgrade(db_url)
    eng = make_engine(db_url)
    with Session(eng) as s:
        jid = enqueue(s, "slow").id
    seen = {}

    def slow(job, rep):
        rep(0.1, "A started", force=True)
        time.sleep(0.05)
        assert requeue_stale(eng, stale_s=0.0) == [jid]  # A looks dead ...
        assert claim(eng, "B") == jid  # ... and B takes the job (attempt 2)
        try:
            rep(0.9, "A again", force=True)
        except Superseded:
            seen["stopped"] = True
            raise
        return {"A": "finished"}

    assert claim(eng, "A") == jid
    assert run_one(eng, jid, {"slow": slow}) == "superseded" and seen == {"stopped": True}
    with Session(eng) as s:
        job = s.get(Job, jid)
        assert (job.status, job.worker_id, job.attempts) == ("running", "B", 2)
        assert job.result is None and job.progress == 0.1 and job.message != "A again"

    # an executor's own results are fenced too: its transaction is rolled back, nothing lands
    with Session(eng) as s:
        jid2 = enqueue(s, "results").id

    def results(job, rep):
        requeue_stale(eng, stale_s=-1.0)  # A looks dead while it computes ...
        with Session(eng) as s:
            s.add(Job(kind="side-effect"))  # ... and then writes its results
            rep.fence(s)
            s.commit()
        return {}

    assert claim(eng, "A") == jid2
    assert run_one(eng, jid2, {"results": results}) == "superseded"
    with Session(eng) as s:
        assert s.exec(select(Job).where(Job.kind == "side-effect")).first() is None
        assert s.get(Job, jid2).status == "queued"  # left for the next worker, untouched by A
    eng.dispose()


@pytest.mark.pg_slow
@pytest.mark.parametrize(
    "where",
    ["here", pytest.param("elsewhere", marks=pytest.mark.slow), pytest.param("ray", marks=pytest.mark.slow)],
)  # (elsewhere 15 s more; ray 80 s: it waits for Ray's node agents to notice the kill)
def test_worker_killed_mid_traversal_resumes_from_its_last_stage(client, settings, where, tmp_path):
    """SIGKILL the worker after its first stage; a new worker takes the job up again and runs only the stages left.
    ``elsewhere``: the killed worker had an artifact directory of its own (another machine): the new one has none
    of its files and resumes from what the artifact store holds. ``ray``: the killed worker ran its stages as
    tasks on the local Ray it started (the service's default): the Ray processes die with it, and the new worker
    (in-process stages) resumes from the last stage the Ray one finished."""
    scripted = {"target": [0.0], "eta": [0.5], "bandwidth": 1.0}  # "a" has a ground truth: G of every checkpoint
    ids = {}
    for name, target in (("a", 0.0), ("b", 0.7), ("c", 1.4)):  # three users: three stages (each used once)
        ids[name], tok = make_user(client, name, scripted if name == "a" else None)
        label(client, ids[name], tok, 8, target)
    a_id = ids["a"]
    client.post("/reward-models/train", json={}, headers=auth(ADMIN))
    run_worker(client)
    r = client.post("/traversals", json={"params": {**TINY, "budget_steps": 3 * 2048}}, headers=auth(ADMIN)).json()
    env = dict(
        os.environ,
        CURRIPO_DATA_DIR=str(settings.data_dir),
        CURRIPO_ARTIFACT_DIR=str(settings.artifact_dir if where == "here" else tmp_path / "elsewhere"),
        CURRIPO_DATABASE_URL=settings.db_url,
        CURRIPO_POOL_PROFILE="tiny",
        CURRIPO_ADMIN_TOKEN=ADMIN,
        CURRIPO_COMPUTE="ray" if where == "ray" else "local",
    )
    eng = client.app.state.engine
    work = settings.traversal_dir(r["traversal_id"])

    def stages() -> list[Checkpoint]:
        with Session(eng) as s:
            return s.exec(
                select(Checkpoint).where(Checkpoint.traversal_id == r["traversal_id"]).order_by(Checkpoint.wake_index)
            ).all()

    def g_of_a() -> dict[int, float | None]:
        with Session(eng) as s:
            return dict(s.exec(select(Competence.checkpoint_id, Competence.g).where(Competence.user_id == a_id)).all())

    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "worker"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.time() + 240
    while len(stages()) < 2 and time.time() < deadline:  # pi_0 and stage 1 recorded
        time.sleep(0.2)
    ray_procs = descendants(proc.pid)
    assert (len(ray_procs) > 0) == (where == "ray")  # the local Ray: its GCS, raylet and the task workers
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = time.time()
    agents = [p for p in ray_procs if "Agent" in _cmdline(p)]  # Ray's per-node agents notice it last (~40 s)
    core = [p for p in ray_procs if p not in agents]
    while (alive := [p for p in core if Path(f"/proc/{p}").exists()]) and time.time() < killed_at + 30:
        time.sleep(0.2)
    assert not alive, f"Ray processes {alive} ({[_cmdline(p) for p in alive]}) outlived the worker that started them"
    before, g_before = stages(), g_of_a()
    assert 2 <= len(before) < 4, "the worker finished before it was killed; the test needs a longer traversal"
    with Session(eng) as s:
        assert s.get(Job, r["job_id"]).status == "running"  # died holding the job
    assert (work / "state.json").exists() == (where == "here")  # elsewhere: nothing of it on this machine
    time.sleep(0.05)
    assert requeue_stale(eng, stale_s=0.0) == [r["job_id"]]
    run_worker(client)  # a new worker takes it up again
    job = client.get(f"/jobs/{r['job_id']}", headers=auth(ADMIN)).json()
    assert job["status"] == "succeeded", job
    t = client.get(f"/traversals/{r['traversal_id']}", headers=auth(ADMIN)).json()
    assert t["stage_count"] == 3 and t["stop_reason"] == "budget" and len(t["wake"]) == 4
    after = stages()
    # the stages finished before the kill were kept, not redone
    assert [(c.id, c.sha256) for c in after[: len(before)]] == [(c.id, c.sha256) for c in before]
    g_after = g_of_a()  # G of every checkpoint, each measured once: the ones before the kill kept as they were
    assert set(g_after) == {c.id for c in after} and all(g is not None for g in g_after.values())
    assert {c.id: g_after[c.id] for c in before} == {c.id: g_before[c.id] for c in before}
    assert t["agreement"]["user_ids"] == [a_id] and t["agreement"]["checkpoints"] == 4
    with Session(eng) as s:
        assert s.get(Job, r["job_id"]).attempts == 2
    while (alive := [p for p in agents if Path(f"/proc/{p}").exists()]) and time.time() < killed_at + 120:
        time.sleep(0.5)
    assert not alive, f"Ray's agents {alive} outlived their node by two minutes"


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def descendants(pid: int) -> list[int]:
    """Every live process below ``pid`` (children, their children, ...), read from /proc."""
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    out, frontier = [], [pid]
    while frontier:
        kids = [p for p, pp in parent.items() if pp in frontier]
        out += kids
        frontier = kids
    return out


@pytest.mark.slow  # real serve and worker processes, a SIGKILL and a restart (~40 s)
def test_serve_restarts_its_sigkilled_worker_and_the_job_finishes_without_a_hand_started_one(data_dir, tmp_path):
    """`curripo serve` (a real process, SQLite, the tiny pool): SIGKILL its worker while it trains. serve
    reaps it (no zombie), gives its job back to the queue, says degraded while no worker lives, restarts
    the worker after its backoff, and the job finishes there: succeeded, in its second attempt."""

    import httpx
    import sqlalchemy as sa

    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    db = tmp_path / "serve.db"
    env = dict(
        os.environ,
        OMP_NUM_THREADS="1",
        CURRIPO_DATA_DIR=str(data_dir),
        CURRIPO_ARTIFACT_DIR=str(tmp_path / "artifacts"),
        CURRIPO_DATABASE_URL=f"sqlite:///{db}",
        CURRIPO_POOL_PROFILE="tiny",
        CURRIPO_ADMIN_TOKEN=ADMIN,
        CURRIPO_PORT=str(port),
        CURRIPO_HEARTBEAT_S="0.2",
        CURRIPO_STALE_S="2",
        CURRIPO_WORKER_RESTART_S="3",  # long enough to see /health degraded while no worker lives
        CURRIPO_HEALTH_REFRESH_S="0.1",
    )
    deadline = time.monotonic() + 300  # the whole test; every wait below is bounded by it

    def until(what: str, cond, step: float = 0.05):
        while True:
            got = cond()
            if got:
                return got
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(step)

    serve = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # its own process group: the clean-up below reaches the workers too
    )
    eng = sa.create_engine(f"sqlite:///{db}")
    try:
        c = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30)

        def health() -> dict | None:
            try:
                return c.get("/health").json()
            except httpx.TransportError:
                assert serve.poll() is None, f"serve exited with {serve.returncode}"
                return None

        until("serve to answer", lambda: (h := health()) is not None and h["worker"]["embedded"] == "running")
        ids = {}
        # three users, so three stages run without needing a reuse to trigger (which depends on the drawn
        # pairs); labels over HTTP, as a person's client sends them
        for name, target in (("a", 0.0), ("b", 1.4), ("c", 0.7)):
            ids[name], tok = make_user(c, name)
            label(c, ids[name], tok, 8, target)
        job = c.post("/reward-models/train", json={}, headers=auth(ADMIN)).json()["job_id"]
        until("the reward models", lambda: c.get(f"/jobs/{job}", headers=auth(ADMIN)).json()["status"] == "succeeded")
        # stages of 4 rollouts, so the worker is reliably caught training; c_stop 1: only the budget stops it
        params = {**TINY, "stage_steps": 4 * 2048, "budget_steps": 3 * 4 * 2048, "c_stop": 1.0}
        r = c.post("/traversals", json={"params": params}, headers=auth(ADMIN))
        job = r.json()["job_id"]

        def holder() -> int | None:  # the worker holding the job, once it trains (progress reported)
            with eng.connect() as conn:
                row = conn.execute(sa.text("SELECT status, worker_id, progress FROM job WHERE id = :j"), {"j": job})
                status, wid, progress = row.one()
            return int(wid.split(":")[-2]) if status == "running" and progress > 0 else None  # host:pid:word

        pid = until("the traversal to train", holder)
        h = health()
        # serve's default: one general worker (it holds the traversal) and one of the short lane
        assert h is not None and h["status"] == "ok", h
        assert pid in h["worker"]["embedded_pids"] and len(h["worker"]["embedded_pids"]) == 2, h
        assert h["worker"]["embedded_alive"] == {"any": 1, "short": 1}, h
        with open(f"/proc/{pid}/stat") as f:
            assert int(f.read().rsplit(")", 1)[1].split()[1]) == serve.pid  # serve's own child
        os.kill(pid, signal.SIGKILL)

        degraded = until(
            "/health to say degraded", lambda: (h := health()) is not None and h["status"] == "degraded" and h
        )
        assert degraded["worker"]["embedded"] == "restarting", degraded
        assert degraded["worker"]["embedded_alive"] == {"any": 0, "short": 1}, degraded
        assert degraded["worker"]["queued_jobs"] == 1, degraded  # given back at once, not after stale_s
        # the short-lane worker lives, but it never runs a traversal: still degraded, and it says why
        assert "waiting for a general worker and none lives" in degraded["problems"][0], degraded
        try:  # reaped: gone, not a zombie
            with open(f"/proc/{pid}/stat") as f:
                assert f.read().rsplit(")", 1)[1].split()[0] != "Z", "the killed worker was left a zombie"
        except FileNotFoundError:
            pass
        back = until("/health ok again", lambda: (h := health()) is not None and h["status"] == "ok" and h)
        assert back["worker"]["restarts"] == 1 and pid not in back["worker"]["embedded_pids"], back
        assert back["worker"]["embedded_alive"] == {"any": 1, "short": 1}, back

        final = until(
            "the traversal to finish",
            lambda: (j := c.get(f"/jobs/{job}", headers=auth(ADMIN)).json())["status"] in ("succeeded", "failed") and j,
            step=0.25,
        )
        assert final["status"] == "succeeded", final
        with eng.connect() as conn:
            attempts = conn.execute(sa.text("SELECT attempts FROM job WHERE id = :j"), {"j": job}).scalar_one()
        assert attempts == 2
        t = c.get(f"/traversals/{r.json()['traversal_id']}", headers=auth(ADMIN)).json()
        assert t["stage_count"] == 3 and t["stop_reason"] == "budget"
        c.close()
    finally:
        eng.dispose()
        if serve.poll() is None:
            os.killpg(serve.pid, signal.SIGTERM)
            try:
                serve.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(serve.pid, signal.SIGKILL)
                serve.wait(timeout=10)


def test_the_service_commands_are_declared_where_the_cli_is_assembled_not_added_to_the_core_cli():
    import app.cli
    import curripo_core.cli as core

    def names(t) -> set[str]:
        return {ci.name for ci in t.registered_commands}

    def group(t, name):
        return next(g.typer_instance for g in t.registered_groups if g.name == name)

    service = {"serve", "worker", "simulate"}
    assert service <= names(app.cli.app) and not service & names(core.app)  # importing app.cli changed nothing
    assert names(core.app) <= names(app.cli.app)
    assert names(group(app.cli.app, "bench")) == names(core.bench_app) | {"serve", "mixed"}
    assert not {"serve", "mixed"} & names(core.bench_app)
    assert {g.name for g in app.cli.app.registered_groups} == {g.name for g in core.app.registered_groups}
    # the core's command line knows nothing of the service, and does not import it
    code = "import sys, curripo_core.cli; sys.exit(any(m == 'app' or m.startswith('app.') for m in sys.modules))"
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0
    out = subprocess.run(
        [sys.executable, "-m", "app.cli", "--help"], capture_output=True, text=True, timeout=120, env=os.environ
    ).stdout
    assert all(f" {cmd} " in out for cmd in ("serve", "worker", "simulate", "run", "pool", "bench"))


# -- the jobs API ----------------------------------------------------------------------------------
def test_jobs_are_the_admins_and_a_bad_list_limit_is_422(client):
    _, tok = make_user(client)
    with Session(client.app.state.engine) as s:
        jid = enqueue(s, "noop").id
    assert client.post(f"/jobs/{jid}/cancel", headers=auth(tok)).status_code == 403
    assert client.get(f"/jobs/{jid}", headers=auth(tok)).status_code == 403
    assert client.get("/jobs", headers=auth(tok)).status_code == 403
    assert client.get("/jobs").status_code == 401
    r = client.get("/jobs?limit=0", headers=auth(ADMIN))
    assert r.status_code == 422 and "detail" in r.json()
    assert [j["id"] for j in client.get("/jobs", headers=auth(ADMIN)).json()] == [jid]


def test_a_queued_job_cancels_at_once_and_a_cancelled_one_cannot_be_cancelled_again(client):
    uid, tok = make_user(client)
    label(client, uid, tok, 2, 1.0)
    jid = client.post("/reward-models/train", json={}, headers=auth(ADMIN)).json()["job_id"]  # no worker runs here
    c = client.post(f"/jobs/{jid}/cancel", headers=auth(ADMIN))
    assert c.status_code == 200 and c.json()["status"] == "cancelled"
    assert c.json()["finished_at"].endswith(("Z", "+00:00"))
    assert client.post(f"/jobs/{jid}/cancel", headers=auth(ADMIN)).status_code == 409
    assert client.post("/jobs/999999/cancel", headers=auth(ADMIN)).status_code == 404
    assert client.get("/jobs/999999", headers=auth(ADMIN)).status_code == 404


def test_a_running_job_asked_to_cancel_keeps_its_worker_and_stops_at_its_next_check(client):
    """A claimed job is not cancelled under its worker (the cancel wrote the whole row as it had read it, so a
    claim between the read and the commit was overwritten): it stays running, held by that worker, with the
    request recorded; the worker's next check stops it."""
    from app.jobs import Cancelled, Reporter

    uid, tok = make_user(client)
    label(client, uid, tok, 2, 1.0)
    jid = client.post("/reward-models/train", json={}, headers=auth(ADMIN)).json()["job_id"]
    eng = client.app.state.engine
    assert claim(eng, "w-9") == jid
    r = client.post(f"/jobs/{jid}/cancel", headers=auth(ADMIN))
    assert r.status_code == 200 and r.json()["status"] == "running", r.text
    with Session(eng) as s:
        row = s.get(Job, jid)
        assert row is not None and row.worker_id == "w-9" and row.cancel_requested and row.finished_at is None
    with pytest.raises(Cancelled):
        Reporter(eng, jid, attempt=1)(0.5, "a stage done", force=True)  # the worker's next report


@pytest.mark.pg_slow  # a training and a traversal: PostgreSQL in the slow tier
def test_a_jobs_results_and_its_end_commit_together_so_a_worker_killed_after_them_leaves_nothing_to_run(client):
    """The training's and the traversal's executors write the job's end in their results' own commit: killed
    right after it (before run_one's end write, where this gap was), the job is already succeeded, so the dead
    worker's clean-up re-queues nothing (a re-run had added a second model version, re-published the bank file
    under the same key, and re-written a traversal's assignments over a newer one's)."""
    from app.executors import Executors
    from app.jobs import Reporter, requeue_dead
    from app.pool_state import PoolState

    eng, st = client.app.state.engine, client.app.state.settings
    uid, tok = make_user(client)
    label(client, uid, tok, 12, 1.0)
    table = Executors(st, eng, PoolState(st, eng)).table()

    def run_then_die(job_id: int) -> dict:
        assert claim(eng, "doomed-1") == job_id
        with Session(eng) as s:
            job = s.get(Job, job_id)
            assert job is not None
            s.expunge(job)
        returned = table[job.kind](job, Reporter(eng, job_id, attempt=job.attempts))  # no run_one: it dies here
        assert requeue_dead(eng, ["doomed-1"]) == []
        with Session(eng) as s:
            row = s.get(Job, job_id)
            assert row is not None and row.status == "succeeded" and row.progress == 1.0 and row.finished_at
            assert row.result == returned
        return returned

    train = client.post("/reward-models/train", json={}, headers=auth(ADMIN)).json()["job_id"]
    assert run_then_die(train)["users"] == [uid]
    assert client.get(f"/users/{uid}", headers=auth(tok)).json()["reward_model"]["version"] == 1
    trav = client.post("/traversals", json={"params": TINY}, headers=auth(ADMIN)).json()
    assert run_then_die(trav["job_id"])["traversal_id"] == trav["traversal_id"]
    assert client.get(f"/users/{uid}/policy", headers=auth(tok)).json()["traversal_id"] == trav["traversal_id"]


@pytest.mark.pg_slow  # a training and a traversal: PostgreSQL in the slow tier
def test_a_traversal_that_ends_without_results_says_so_in_its_own_row_too(client):
    """Cancelled while queued, failed in its executor, and given up after its workers died: each traversal's row
    ends as its job does (it stayed "running" or "queued"), and a succeeded one is never overwritten."""
    from app.jobs import MAX_ATTEMPTS

    uid, tok = make_user(client)
    label(client, uid, tok, 12, 1.0)
    assert client.post("/reward-models/train", json={}, headers=auth(ADMIN)).status_code == 202
    run_worker(client)
    eng = client.app.state.engine

    def start() -> tuple[int, int]:
        r = client.post("/traversals", json={"params": TINY}, headers=auth(ADMIN))
        assert r.status_code == 202, r.text
        return r.json()["traversal_id"], r.json()["job_id"]

    def row(tid: int) -> str:
        with Session(eng) as s:
            t = s.get(TraversalRun, tid)
            assert t is not None
            return t.status

    cancelled, cjob = start()
    assert client.post(f"/jobs/{cjob}/cancel", headers=auth(ADMIN)).json()["status"] == "cancelled"
    assert row(cancelled) == "cancelled"

    failed, fjob = start()
    assert claim(eng, "w-1") == fjob

    def broken(job, rep):
        raise RuntimeError("a stage's PPO diverged")

    assert run_one(eng, fjob, {"traversal": broken}) == "failed"
    assert row(failed) == "failed"

    dead, djob = start()
    for attempt in range(MAX_ATTEMPTS):
        assert claim(eng, f"w-{attempt}") == djob
        requeue_stale(eng, stale_s=-1.0)  # its worker stopped heartbeating
    assert client.get(f"/jobs/{djob}", headers=auth(ADMIN)).json()["status"] == "failed"
    assert row(dead) == "failed"

    done = train_and_traverse(client)
    assert row(done) == "succeeded"
    with Session(eng) as s:
        job_id = s.get(TraversalRun, done).job_id
        end_traversal_row(s, job_id, JobStatus.failed)
        s.commit()
    assert row(done) == "succeeded"


def test_the_pool_build_cannot_be_cancelled_and_a_failed_one_is_named_in_every_503_without_retry_after(unbuilt_client):
    """Nothing queues the pool's build again while the service runs, so cancelling it is refused (it would leave
    a service that answers "still being built" for good); a build that failed is said to have, with its reason,
    by every route that needs the pool, and no Retry-After promises it will be there in 30 s."""
    client = unbuilt_client
    with Session(client.app.state.engine) as s:
        job = s.exec(select(Job).where(Job.kind == "pool_build")).one()
    r = client.post(f"/jobs/{job.id}/cancel", headers=auth(ADMIN))
    assert r.status_code == 409 and "behaviour pool" in r.json()["detail"]
    assert client.get(f"/jobs/{job.id}", headers=auth(ADMIN)).json()["status"] == "queued"
    uid, tok = make_user(client)
    before = client.get(f"/users/{uid}/queries/next", headers=auth(tok))
    assert before.status_code == 503 and before.headers["retry-after"] == "30"
    with Session(client.app.state.engine) as s:  # as the worker leaves a build that raised
        row = s.get(Job, job.id)
        assert row is not None
        row.status, row.error = JobStatus.failed, "OSError: no space left on device\ntraceback ..."
        s.add(row)
        s.commit()
    for r in (
        client.get(f"/users/{uid}/queries/next", headers=auth(tok)),
        client.post("/reward-models/train", json={}, headers=auth(ADMIN)),
    ):
        assert r.status_code == 503 and "retry-after" not in r.headers, r.text
        assert "not built" in r.json()["detail"] and "no space left on device" in r.json()["detail"]
        assert "restart" in r.json()["detail"]
    assert count(client, PairQuery) == 0


def test_a_worker_that_keeps_dying_is_reaped_and_restarted_after_a_doubling_backoff(tmp_path):
    """The supervisor serve runs, on a real process that exits at once: each death is reaped, and the
    next start waits 0.2, 0.4, 0.8, then 0.8 s (the cap); once stopped, nothing is restarted or left."""
    from app.settings import Settings
    from app.supervisor import WorkerSupervisor

    db_url = f"sqlite:///{tmp_path / 'sup.db'}"
    upgrade(db_url)
    eng = make_engine(db_url)
    st = Settings(data_dir=tmp_path, database_url=db_url, worker_restart_s=0.2, worker_restart_max_s=0.8)
    sup = WorkerSupervisor(1, eng, st, poll_s=0.02, cmd=[sys.executable, "-c", "import sys; sys.exit(3)"])
    sup.start()
    try:
        deadline = time.monotonic() + 60
        while sup.deaths < 5:
            assert time.monotonic() < deadline, f"only {sup.deaths} deaths seen: {list(sup.events)}"
            time.sleep(0.05)
    finally:
        sup.stop()
    events = list(sup.events)
    exits = [e for e in events if e[2] == "exited"]
    assert all(code == 3 for *_, code in exits)  # each one reaped, with its exit code
    gaps = [nxt[0] - ev[0] for ev, nxt in zip(events, events[1:]) if ev[2] == "exited"]
    for gap, want in zip(gaps, (0.2, 0.4, 0.8, 0.8)):
        assert want <= gap < want + 1.0, (gaps, events)
    assert sup.restarts == len([e for e in events if e[2] == "started"]) - 1 and sup.alive() == 0
    for *_, pid, _ in events:
        assert not os.path.exists(f"/proc/{pid}") or open(f"/proc/{pid}/stat").read().split(") ")[1][0] != "Z"
    eng.dispose()


def test_serve_names_a_dead_worker_as_it_named_itself_and_gives_back_its_job_at_once(tmp_path):
    """A worker's id is host, pid and a word serve hands it: serve's clean-up of a dead one re-queues exactly
    the jobs that process claimed, at once (not after stale_s); a live process of the same host and pid but
    another word (a container beside it) keeps its own."""
    from app.jobs import worker_id
    from app.settings import Settings
    from app.supervisor import WorkerSupervisor

    db_url = f"sqlite:///{tmp_path / 'ids.db'}"
    upgrade(db_url)
    eng = make_engine(db_url)
    with Session(eng) as s:
        mine, other = enqueue(s, "noop").id, enqueue(s, "noop").id
    # the worker claims the first job under the id it gives itself, then dies holding it once told to
    go = tmp_path / "go"
    child = (
        "import os, sys, time; from app.db import make_engine; from app.jobs import claim, worker_id; "
        f"assert claim(make_engine({db_url!r}), worker_id()) == {mine}\n"
        f"while not os.path.exists({str(go)!r}): time.sleep(0.02)\n"
        "sys.exit(9)"
    )
    st = Settings(data_dir=tmp_path, database_url=db_url, worker_restart_s=30, worker_restart_max_s=30, stale_s=3600)
    sup = WorkerSupervisor(1, eng, st, poll_s=0.02, cmd=[sys.executable, "-c", child])
    sup.start()
    deadline = time.monotonic() + 60

    def status(job_id: int) -> Job:
        with Session(eng) as s:
            job = s.get(Job, job_id)
            assert job is not None
            return job

    try:
        while status(mine).status != "running":
            assert time.monotonic() < deadline and sup.alive() == 1, list(sup.events)
            time.sleep(0.05)
        namesake = worker_id(sup.pids()[0], "not-its-word")  # the same host and pid, another process
        assert claim(eng, namesake) == other
        go.touch()
        while (job := status(mine)).status != "queued":
            assert time.monotonic() < deadline, (job, list(sup.events))
            time.sleep(0.05)
    finally:
        sup.stop()
    assert job.worker_id is None and "died" in (job.message or "")
    kept = status(other)
    assert kept.status == "running" and kept.worker_id == namesake
    eng.dispose()


def test_a_worker_waits_out_a_database_that_is_away_and_runs_the_job_once_it_is_back(tmp_path):
    """The worker's loop meets a database it cannot open (a restart, the network): it logs, waits with a
    doubling backoff and lives on (it died of the first OperationalError, and a standalone worker never came
    back); once the database answers, it claims and runs the queued job."""
    from app.jobs import DB_RETRY_S

    where = tmp_path / "not-yet"
    db_url = f"sqlite:///{where / 'w.db'}"
    eng = make_engine(db_url)
    where.rmdir()  # (make_engine made it) its directory gone: every connection fails, "unable to open"
    stop = threading.Event()
    ran: list[int] = []

    def noop(job, rep):
        ran.append(pk(job))
        return {"ok": True}

    t = threading.Thread(target=work_loop, args=(eng, {"noop": noop}, stop, 0.05), daemon=True)
    t.start()
    try:
        time.sleep(3 * DB_RETRY_S[0])  # a few failed tries
        assert t.is_alive(), "the worker died of the database being away"
        where.mkdir()
        upgrade(db_url)
        with Session(eng) as s:
            jid = enqueue(s, "noop").id
        deadline = time.monotonic() + 60
        while not ran:
            assert time.monotonic() < deadline and t.is_alive(), "the job was never run"
            time.sleep(0.05)
        assert ran == [jid]
        while True:
            with Session(eng) as s:
                job = s.get(Job, jid)
                assert job is not None
                if job.status == "succeeded":
                    break
            assert time.monotonic() < deadline, job
            time.sleep(0.05)
    finally:
        stop.set()
        t.join(30)
    assert not t.is_alive()
    eng.dispose()


def test_a_worker_asked_to_stop_hands_its_running_job_back_at_its_next_report_without_counting_the_attempt(db_url):
    """SIGTERM (a restart, a deploy) sets the worker's stop: its running job goes back to the queue at the next
    report, this attempt not counted, and the worker exits. It used to run on until serve's SIGKILL, then wait
    stale_s, each restart counting an attempt: a long traversal failed on the third deploy."""
    upgrade(db_url)
    eng = make_engine(db_url)
    with Session(eng) as s:
        jid = enqueue(s, "long").id
    started, reports = threading.Event(), []

    def long(job, rep):
        started.set()
        while True:  # a long job that reports its progress
            reports.append(1)
            rep(0.1, "working", force=True)
            time.sleep(0.02)

    stop = threading.Event()
    t = threading.Thread(target=work_loop, args=(eng, {"long": long}, stop, 0.05), daemon=True)
    t.start()
    assert started.wait(30)
    stop.set()
    t.join(30)
    assert not t.is_alive(), "the worker did not stop"
    with Session(eng) as s:
        job = s.get(Job, jid)
        assert job is not None
        assert (job.status, job.attempts, job.worker_id) == ("queued", 0, None), job
        assert "handed back" in (job.message or "")
    assert claim(eng, "next-worker") == jid  # another worker takes it, as its first attempt
    with Session(eng) as s:
        assert s.get(Job, jid).attempts == 1
    eng.dispose()


def test_a_run_that_handed_its_job_back_cannot_write_over_the_next_claim_of_the_same_attempt_number(db_url):
    """A hand-back takes its attempt back, so the next worker's claim runs under the same attempt number; the fence
    (and the stall watch's re-queue) read the attempt only, so a late write of the run that handed back (its
    heartbeat thread outlives run_one's 5 s join on a slow database) landed on the new run's row as its own. Now a
    run is its attempt and its worker: the first run's fence and stall re-queue match nothing."""
    upgrade(db_url)
    eng = make_engine(db_url)
    with Session(eng) as s:
        jid = enqueue(s, "long").id
    stopping, kept = threading.Event(), []

    def long(job, rep):
        kept.append(rep)
        stopping.set()  # the worker is asked to stop: the next report hands the job back
        rep(0.1, "working", force=True)
        return {}

    assert claim(eng, "A") == jid
    assert run_one(eng, jid, {"long": long}, stopping=stopping) == "queued"
    assert claim(eng, "B") == jid
    with Session(eng) as s:
        assert (s.get(Job, jid).attempts, s.get(Job, jid).worker_id) == (1, "B")  # A's attempt number, B's run
    (a,) = kept
    assert a.attempt == 1 and a.worker == "A"
    with Session(eng) as s:
        s.add(Job(kind="side-effect"))
        with pytest.raises(Superseded):
            a.fence(s)  # A's results would be committed in this transaction
    assert not requeue_stalled(eng, jid, 1, 60.0, "A")  # A's stall watch gives back nothing of B's
    with Session(eng) as s:
        job = s.get(Job, jid)
        assert (job.status, job.worker_id, job.attempts) == ("running", "B", 1)
        assert s.exec(select(Job).where(Job.kind == "side-effect")).first() is None
    eng.dispose()


def test_a_stop_or_an_absent_database_mid_job_queues_it_again_and_a_cancel_asked_meanwhile_wins(db_url):
    """Three ends besides success and failure: an executor whose database stops answering (OperationalError) is
    queued again with its attempt counted (it was failed for good); a worker stopping hands a job back only before
    its last tenth (after it, the job writes what it made); and a job handed back whose cancel was asked meanwhile
    ends cancelled, not queued again."""
    import sqlalchemy as sa
    from conftest import free_port

    from app.jobs import Reporter

    upgrade(db_url)
    eng = make_engine(db_url)

    def one(executor, stopping: threading.Event | None = None, cancel: bool = False) -> tuple[str, Job]:
        with Session(eng) as s:
            jid = enqueue(s, "x").id
        assert claim(eng, "w-1") == jid
        if cancel:
            with Session(eng) as s:
                row = s.get(Job, jid)
                row.cancel_requested = True
                s.add(row)
                s.commit()
        out = run_one(eng, jid, {"x": executor}, stopping=stopping)
        with Session(eng) as s:
            return out, s.get(Job, jid)

    def db_gone(job, rep):  # a PostgreSQL nobody answers for (a restart, the network): the driver's own error
        gone = sa.create_engine(f"postgresql+psycopg://postgres@127.0.0.1:{free_port()}/curripo")
        try:
            with gone.connect():
                pass
        finally:
            gone.dispose()
        raise AssertionError("connected to a port nobody listens on")

    out, job = one(db_gone)
    assert (out, job.status, job.attempts, job.worker_id) == ("queued", "queued", 1, None), job
    assert "database did not answer" in (job.message or "")
    with Session(eng) as s:  # out of the way of the next ones' claims
        row = s.get(Job, job.id)
        row.status = "cancelled"
        s.add(row)
        s.commit()

    stopping = threading.Event()
    stopping.set()

    def nearly_done(job, rep: Reporter):
        rep(0.95, "writing what it made", force=True)  # past HAND_BACK_BEFORE: it goes on to the end
        return {"made": True}

    out, job = one(nearly_done, stopping)
    assert (out, job.status, job.result) == ("succeeded", "succeeded", {"made": True})

    def working(job, rep: Reporter):
        rep(0.5, "halfway", force=True)
        return {"made": True}

    out, job = one(working, stopping, cancel=True)
    assert (out, job.status, job.error) == ("cancelled", "cancelled", "cancelled on request"), job
    out, job = one(db_gone, cancel=True)  # nor is a job re-queued for its database once its cancel was asked
    assert (out, job.status) == ("cancelled", "cancelled"), job
    eng.dispose()


def test_a_worker_runs_the_services_own_code_whatever_directory_it_starts_in(tmp_path):
    """supervisor.WORKER_CMD from a working directory that holds another `app` package (another checkout: an
    experiment's code snapshot on PYTHONPATH, run from the main checkout) still imports the service's own app;
    with `python -m` alone the directory's copy won (its workers wrote paths the API could not read)."""
    import subprocess
    import sys
    from pathlib import Path

    import app as ours
    from app.supervisor import WORKER_CMD

    other = tmp_path / "app"
    other.mkdir()
    (other / "__init__.py").write_text("")
    (other / "cli.py").write_text("print('THE OTHER CHECKOUT')\n")
    probe = [*WORKER_CMD[: WORKER_CMD.index("-m")], "-c", "import app; print(app.__file__)"]
    got = subprocess.run(probe, cwd=tmp_path, capture_output=True, text=True, check=True).stdout.strip()
    assert Path(got).resolve() == Path(ours.__file__).resolve()
    worker = subprocess.run([*WORKER_CMD[:-1], "--help"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert "THE OTHER CHECKOUT" not in worker.stdout and "worker" in worker.stdout, worker.stdout + worker.stderr
    assert sys.executable == WORKER_CMD[0]


@pytest.mark.pg_slow  # seconds of waiting for stalls: its PostgreSQL half in the slow tier
def test_a_job_that_heartbeats_but_reports_no_progress_is_given_back_then_failed_and_its_late_end_is_not_written(
    db_url,
):
    """A hung executor (its thread blocked, the heartbeat thread alive) kept its job "running" forever. With a stall
    limit, a watched kind reporting nothing for that long is queued again with the reason, its on_stall is called
    (a worker process exits there), and what the executor returns once it wakes is written nowhere; the third stall
    fails the job. A job that keeps reporting, and a pool build (its processes' PPO rollouts beat: compute.beat),
    outlive the limit untouched."""
    from app.jobs import MAX_ATTEMPTS

    upgrade(db_url)
    eng = make_engine(db_url)
    with Session(eng) as s:
        jid = enqueue(s, "traversal").id

    def stall_once() -> tuple[list[int], threading.Event, threading.Thread, list[str]]:
        """run_one of a hung executor in a thread, until its stall is noticed: (stalled ids, the release, the
        thread, run_one's status once released)."""
        release, stalled, ran = threading.Event(), [], []

        def hung(job, rep):
            rep(0.2, "started", force=True)
            release.wait(60)  # a deadlock, until the test lets go
            return {"late": True}

        def run() -> None:
            ran.append(run_one(eng, jid, {"traversal": hung}, heartbeat_s=0.05, stall_s=0.5, on_stall=stalled.append))

        t = threading.Thread(target=run, daemon=True)
        t.start()
        deadline = time.monotonic() + 30
        while not stalled:
            assert time.monotonic() < deadline, "the stall was never noticed"
            time.sleep(0.02)
        return stalled, release, t, ran

    for attempt in range(1, MAX_ATTEMPTS + 1):
        assert claim(eng, f"w-{attempt}") == jid
        stalled, release, t, ran = stall_once()
        with Session(eng) as s:
            job = s.get(Job, jid)
            assert job is not None and stalled == [jid] and job.attempts == attempt
            if attempt < MAX_ATTEMPTS:
                assert (job.status, job.worker_id) == ("queued", None), job
                assert (
                    job.message == f"re-queued: its worker stalled (no progress reported for 0.5 s) (attempt {attempt})"
                )
            else:
                assert job.status == "failed" and "stalled (no progress reported for 0.5 s) 3 times" in job.error
        release.set()
        t.join(30)
        assert ran == ["superseded"]  # it woke up and wrote nothing
        with Session(eng) as s:
            job = s.get(Job, jid)
            assert job.result is None and job.progress == 0.2 and job.status == ("queued" if attempt < 3 else "failed")

    def steady(job, rep):
        for i in range(80):  # 1.6 s, twice the limit, reporting every 20 ms how far it got
            rep(0.5, f"step {i}")
            time.sleep(0.02)
        return {"steady": True}

    def touching(job, rep):
        for _ in range(80):  # a long stretch between reports that says it is alive (Reporter.touch)
            rep.touch()
            time.sleep(0.02)
        return {"touched": True}

    def beating_build(job, rep):  # as the pool build's executor: no report, its processes' PPO rollouts beat
        from curripo_core.compute import beat, beating

        with beating(rep.touch, every=0.1):  # (the executor's: one a second, against an hour's limit)
            for _ in range(80):
                beat()
                time.sleep(0.02)
        return {"pool": True}

    # (a limit of 0.8 s here: a progress write under load, waiting on SQLite's lock, took a good part of 0.3 s)
    for kind, fn, out in (
        ("traversal", steady, {"steady": True}),
        ("train_reward_models", touching, {"touched": True}),
        ("pool_build", beating_build, {"pool": True}),
    ):
        with Session(eng) as s:
            j = enqueue(s, kind).id
        assert claim(eng, "w") == j
        stalled = []
        assert run_one(eng, j, {kind: fn}, heartbeat_s=0.05, stall_s=0.8, on_stall=stalled.append) == "succeeded"
        with Session(eng) as s:
            assert s.get(Job, j).result == out and stalled == []
    eng.dispose()


def test_a_report_that_says_the_same_again_is_not_progress(db_url):
    """A pool build on Ray reports "policy 0/4 trained" at every poll of its tasks (its cancel check) while they run:
    every report counted as alive, so a pool task that hung kept its build running forever. Words said again are
    not progress; the build stalls, and the run that said them stops as a superseded one does."""
    upgrade(db_url)
    eng = make_engine(db_url)
    with Session(eng) as s:
        jid = enqueue(s, "pool_build").id

    def polling(job, rep):
        rep(0.0, "policy 0/4 trained", force=True)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:  # a Ray map's polls, its tasks hung: the same report each time
            rep(0.0, "policy 0/4 trained")
            time.sleep(0.02)
        return {"pool": True}

    assert claim(eng, "w") == jid
    stalled: list[int] = []
    assert run_one(eng, jid, {"pool_build": polling}, heartbeat_s=0.05, stall_s=0.8, on_stall=stalled.append) == (
        "superseded"
    )
    with Session(eng) as s:
        job = s.get(Job, jid)
        assert stalled == [jid] and job.status == "queued" and "stalled" in job.message
    eng.dispose()


def test_a_worker_process_whose_job_hangs_exits_and_its_supervisor_starts_one_that_finishes_the_job(tmp_path):
    """A real worker process (work_loop with exit_on_stall, as `curripo worker` runs it) whose training hangs on its
    first attempt: it gives the job back and exits with STALL_EXIT; the supervisor serve runs starts a fresh worker,
    which finishes the job at its second attempt."""
    from app.jobs import STALL_EXIT
    from app.settings import Settings
    from app.supervisor import WorkerSupervisor

    db_url = f"sqlite:///{tmp_path / 'stall.db'}"
    upgrade(db_url)
    eng = make_engine(db_url)
    with Session(eng) as s:
        jid = enqueue(s, "train_reward_models").id
    script = f"""
import threading
from app.db import make_engine
from app.jobs import work_loop

def train(job, rep):
    rep(0.1, "fitting", force=True)
    if job.attempts == 1:
        threading.Event().wait()  # hangs for good
    return {{"attempt": job.attempts}}

work_loop(make_engine({db_url!r}), {{"train_reward_models": train}}, poll_s=0.05, heartbeat_s=0.05, stall_s=1.0,
          exit_on_stall=True)
"""
    st = Settings(data_dir=tmp_path, database_url=db_url, worker_restart_s=0.2)
    sup = WorkerSupervisor(1, eng, st, poll_s=0.05, cmd=[sys.executable, "-c", script])
    sup.start()
    try:
        deadline = time.monotonic() + 90
        while True:
            with Session(eng) as s:
                job = s.get(Job, jid)
                assert job is not None
                if job.status not in ("queued", "running"):
                    break
            assert time.monotonic() < deadline, f"the job did not end: {job}, {list(sup.events)}"
            time.sleep(0.1)
    finally:
        sup.stop()
    assert (job.status, job.attempts, job.result) == ("succeeded", 2, {"attempt": 2}), job
    exits = [code for *_, what, _, code in sup.events if what == "exited"]
    assert exits[0] == STALL_EXIT, list(sup.events)
    eng.dispose()


def test_a_statement_the_database_refuses_fails_the_job_at_once_with_its_reason_and_only_an_away_database_requeues(
    db_url, tmp_path
):
    """Every OperationalError counted as "the database did not answer": a table gone (a migration not run) was
    run three times and then failed as "the database did not answer 3 times", its reason lost. Now the service's
    one rule (db.db_unavailable, the API's 503 rule) decides: a statement's own error fails the job at once with
    it; a database locked past its busy timeout queues the job again, and the third time fails it saying the last."""
    import sqlite3

    import sqlalchemy as sa

    upgrade(db_url)
    eng = make_engine(db_url)
    with Session(eng) as s:
        broken, locked = enqueue(s, "broken").id, enqueue(s, "locked").id

    def broken_fn(job, rep):
        with Session(eng) as s:
            s.execute(sa.text("SELECT * FROM no_such_table"))
        return {}

    held = tmp_path / "held.db"
    holder = sqlite3.connect(held, isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")  # another process's write lock, held past the busy timeout (0 s)
    other = sa.create_engine(f"sqlite:///{held}", connect_args={"timeout": 0})

    def locked_fn(job, rep):
        with other.connect() as c:
            c.execute(sa.text("CREATE TABLE t (x INTEGER)"))
        return {}

    table = {"broken": broken_fn, "locked": locked_fn}
    assert claim(eng, "w", ("broken",)) == broken and run_one(eng, broken, table) == "failed"
    with Session(eng) as s:
        job = s.get(Job, broken)
        assert job.attempts == 1 and "no_such_table" in job.error and "did not answer" not in job.error
    for attempt in (1, 2, 3):
        assert claim(eng, "w", ("locked",)) == locked
        assert run_one(eng, locked, table) == ("failed" if attempt == 3 else "queued")
    holder.execute("ROLLBACK")
    holder.close()
    other.dispose()
    with Session(eng) as s:
        job = s.get(Job, locked)
        assert job.status == "failed" and "did not answer 3 times (the last: OperationalError" in job.error
        assert "database is locked" in job.error
    eng.dispose()


def test_a_postgresql_deadlock_is_a_passing_conflict_that_runs_again(pg_url):
    """A deadlock (SQLSTATE 40P01, found within PostgreSQL's deadlock_timeout, 1 s) is not a defect of the
    statements: run again, they succeed. So db_unavailable, the one rule of a job's re-queue and of the API's 503
    with Retry-After, takes it for passing (it took it for a defect: a 500, a failed job)."""
    import sqlalchemy as sa

    from app.db import db_unavailable

    _reset = sa.create_engine(pg_url)
    with _reset.begin() as c:
        c.execute(sa.text("DROP TABLE IF EXISTS dl"))
        c.execute(sa.text("CREATE TABLE dl (id INTEGER PRIMARY KEY, x INTEGER)"))
        c.execute(sa.text("INSERT INTO dl VALUES (1, 0), (2, 0)"))
    both, errors = threading.Barrier(2), []

    def lock(first: int, second: int) -> None:
        with _reset.connect() as c, c.begin():
            c.execute(sa.text("UPDATE dl SET x = x + 1 WHERE id = :i"), {"i": first})
            both.wait(10)
            try:
                c.execute(sa.text("UPDATE dl SET x = x + 1 WHERE id = :i"), {"i": second})
            except sa.exc.DBAPIError as e:
                errors.append(e)

    ts = [threading.Thread(target=lock, args=ab) for ab in ((1, 2), (2, 1))]
    for t in ts:
        t.start()
    for t in ts:
        t.join(30)
    with _reset.begin() as c:
        c.execute(sa.text("DROP TABLE dl"))
    _reset.dispose()
    assert len(errors) == 1 and errors[0].orig.sqlstate == "40P01"
    assert db_unavailable(errors[0])
