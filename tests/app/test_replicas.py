"""Stateless API replicas (issue 21 part 2): two API processes, each with a working directory of its own, and a
worker in a third, on one PostgreSQL; everything a replica serves comes from the artifact store."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
from conftest import ADMIN, TINY, auth, free_port, label, make_user, pg_database
from sqlmodel import Session, col, select

from app.db import make_engine
from app.models import Artifact, Checkpoint, Segment


def _start(args: list[str], env: dict, log) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "app.cli", *args], env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
    )


@pytest.mark.slow  # three real processes, a pool registration, a training and a traversal (~1 min)
def test_two_api_replicas_and_a_worker_apart_serve_a_user_the_same_actions_from_the_artifact_store(data_dir, tmp_path):
    """The worker (its own data directory, holding the tiny pool) builds, trains and traverses; the two API
    replicas (empty data directories, the same admin token) get the pool, the checkpoints, the probe segments
    and the weights from the database alone. Both answer the same policy, the same deterministic actions and
    the same weights bytes for each user, whichever replica the user labelled through; each replica's copy of a
    checkpoint is the store's, sha256 and all."""
    with pg_database() as url:
        dirs = {n: tmp_path / n for n in ("worker", "a", "b")}
        for d in dirs.values():
            d.mkdir()
        shutil.copytree(data_dir / "pools", dirs["worker"] / "pools")  # built once: the worker only publishes it
        base = dict(
            os.environ,
            OMP_NUM_THREADS="1",
            CURRIPO_DATABASE_URL=url,
            CURRIPO_POOL_PROFILE="tiny",
            CURRIPO_ADMIN_TOKEN=ADMIN,
            CURRIPO_HEARTBEAT_S="0.2",
            CURRIPO_STALE_S="2",
        )
        ports = {"a": free_port(), "b": free_port()}
        procs = []
        logs = {n: open(tmp_path / f"{n}.log", "w") for n in dirs}
        try:
            procs.append(_start(["worker"], {**base, "CURRIPO_DATA_DIR": str(dirs["worker"])}, logs["worker"]))
            for n in ("a", "b"):
                env = {**base, "CURRIPO_DATA_DIR": str(dirs[n]), "CURRIPO_PORT": str(ports[n])}
                procs.append(_start(["serve", "--workers", "0"], env, logs[n]))
            api = {n: httpx.Client(base_url=f"http://127.0.0.1:{p}", timeout=30) for n, p in ports.items()}
            deadline = time.monotonic() + 240

            def until(what, cond):
                while True:
                    try:
                        got = cond()
                    except httpx.TransportError:
                        got = None
                    if got:
                        return got
                    dead = [p.args for p in procs if p.poll() is not None]
                    assert not dead, f"{dead} exited; logs in {tmp_path}"
                    assert time.monotonic() < deadline, f"timed out waiting for {what}; logs in {tmp_path}"
                    time.sleep(0.1)

            for n, c in api.items():  # the pool the worker registered, fetched from the store by each replica
                until(f"replica {n}'s pool", lambda c=c: c.get("/health").json()["pool"]["ready"])
            (pool,) = (dirs["worker"] / "pools").glob("halfcheetah-tiny-*.npz")
            for n in ("a", "b"):  # each replica's copy is the worker's file
                assert (dirs[n] / "pools" / pool.name).read_bytes() == pool.read_bytes()
            users = []
            for (name, target), via in zip((("ann", 0.0), ("bob", 1.0)), ("a", "b")):  # each labels through one
                uid, tok = make_user(api[via], name)
                label(api[via], uid, tok, 12, target)
                users.append((uid, tok))
            job = api["a"].post("/reward-models/train", json={}, headers=auth(ADMIN)).json()["job_id"]
            until(
                "the training",
                lambda: api["b"].get(f"/jobs/{job}", headers=auth(ADMIN)).json()["status"] == "succeeded",
            )
            r = api["b"].post("/traversals", json={"params": TINY}, headers=auth(ADMIN))
            assert r.status_code == 202, r.text
            job = r.json()["job_id"]
            until(
                "the traversal",
                lambda: api["a"].get(f"/jobs/{job}", headers=auth(ADMIN)).json()["status"] == "succeeded",
            )

            obs = (np.random.default_rng(0).standard_normal((16, 17)) * 2).round(4).tolist()
            engine = make_engine(url)
            for uid, tok in users:
                pol = {n: c.get(f"/users/{uid}/policy", headers=auth(tok)).json() for n, c in api.items()}
                assert pol["a"] == pol["b"] and pol["a"]["checkpoint_id"] is not None, pol
                acts = {
                    n: c.post(f"/users/{uid}/act", json={"observations": obs}, headers=auth(tok)).json()["actions"]
                    for n, c in api.items()
                }
                assert acts["a"] == acts["b"]  # bit for bit: the same file, the same numpy inference
                ck = pol["a"]["checkpoint_id"]
                weights = {n: c.get(f"/checkpoints/{ck}/weights", headers=auth(tok)).content for n, c in api.items()}
                assert weights["a"] == weights["b"]
                with Session(engine) as s:
                    row = s.get(Checkpoint, ck)
                    stored = s.get(Artifact, row.path)
                assert hashlib.sha256(weights["a"]).hexdigest() == row.sha256 == stored.sha256
                for n in ("a", "b"):  # the replica's own copy, at the key, the store's bytes
                    assert (dirs[n] / "artifacts" / row.path).read_bytes() == stored.data
                assert (dirs["worker"] / "artifacts" / row.path).read_bytes() == stored.data  # where it was written
            # a probe segment of the wake (a gait the traversal produced), read on the replica that has no file
            with Session(engine) as s:
                probe = s.exec(select(Segment).where(col(Segment.checkpoint_id).is_not(None))).first()
            assert probe is not None, "the traversal's probe segments are registered"
            seg = {n: c.get(f"/segments/{probe.id}", headers=auth(users[0][1])) for n, c in api.items()}
            assert seg["a"].status_code == seg["b"].status_code == 200 and seg["a"].json() == seg["b"].json()
            engine.dispose()
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, 9)
                    p.wait()
            for f in logs.values():
                f.close()
