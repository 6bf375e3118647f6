"""``curripo simulate`` end to end: scripted users at chosen target speeds drive a live service (uvicorn on
loopback, a worker thread claiming its jobs, the tiny pool), and each served checkpoint is measured."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import httpx
import numpy as np
import pytest
from conftest import ADMIN, TINY, auth, live_server, make_settings
from sqlmodel import Session, select

from app.executors import Executors
from app.jobs import work_loop
from app.main import create_app
from app.models import PairQuery
from app.pool_state import PoolState
from app.simulate import parse_targets, population, simulate
from curripo_core.tasks import get_task

HC = get_task("hc-1d")
TINY_SETS = [a for k, v in TINY.items() if k not in ("budget_steps", "stage_steps") for a in ("--set", f"{k}={v}")]


def test_targets_lo_hi_are_evenly_spaced_with_both_ends_and_a_list_is_taken_as_given():
    assert parse_targets("0.5:4.5", 12, HC) == pytest.approx(np.linspace(0.5, 4.5, 12))
    assert parse_targets("0.5:4.5", 12, HC)[0] == 0.5 and parse_targets("0.5:4.5", 12, HC)[-1] == 4.5
    assert parse_targets("1,2.5,4", 3, HC) == [1.0, 2.5, 4.0]
    assert parse_targets("2:9", 1, HC) == [2.0]  # one user: LO


@pytest.mark.parametrize(
    "spec, n, words",
    [
        ("1,2", 3, "2 targets for 3 users"),
        ("0.5:9", 4, "outside hc-1d's user range"),
        ("-1,2", 2, "outside"),
        ("nan,1", 2, "outside"),
        ("fast", 2, "LO:HI or 2 comma-separated"),
        ("1:2:3", 2, "LO:HI"),
    ],
)
def test_targets_out_of_range_miscounted_or_not_numbers_are_refused_in_words(spec, n, words):
    with pytest.raises(ValueError, match=words):
        parse_targets(spec, n, HC)


def test_given_targets_get_the_tasks_tolerance_and_bandwidth_like_sampled_users():
    pop = population(HC, 3, 0, [0.5, 2.0, 4.5])
    assert pop.targets[:, 0].tolist() == [0.5, 2.0, 4.5]
    assert np.all(pop.eta == np.asarray(HC.eta)) and np.all(pop.b == HC.bandwidth)
    sampled = population(HC, 3, 0, None)
    assert np.array_equal(sampled.eta, pop.eta) and np.array_equal(sampled.b, pop.b)


@pytest.mark.parametrize(
    "args, words",
    [
        (["--users", "3", "--targets", "0.5:7"], "outside hc-1d's user range"),
        (["--users", "1001"], "--users must be in [1, 1000]"),
        (["--labels", "10001"], "--labels in [2, 10000]"),
        (["--seed", "-1"], "--seed in [0, 2^31)"),
        (["--set", "c_lo"], "--set wants field=value"),
        (["--join", "9.5"], "outside hc-1d's user range"),
        (["--join", "1,fast"], "comma-separated"),
        (["--join", ",".join(["1"] * 101)], "--join takes at most 100"),
        (["--users", "1000", "--join", "1"], "together create at most 1000"),
        (["--grow"], "give --join"),
        (["--query-strategy", "clever"], "--query-strategy must be one of active, uniform"),
        (["--round-labels", "-1"], "--round-labels and --stage-labels must be in [0, 10000]"),
        (["--stage-labels", "10001"], "--round-labels and --stage-labels must be in [0, 10000]"),
    ],
)
def test_the_cli_refuses_bad_input_with_exit_2_before_it_calls_the_service(tmp_path, args, words):
    env = dict(os.environ, CURRIPO_DATA_DIR=str(tmp_path))
    r = subprocess.run(
        [sys.executable, "-m", "app.cli", "simulate", "--url", "http://127.0.0.1:9", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert r.returncode == 2 and words in r.stderr, r.stderr
    assert list(tmp_path.iterdir()) == []  # not even an admin token was written


@pytest.mark.parametrize(
    "args, words",
    [(["--replicas", "3"], "--replicas"), (["--concurrency", "1"], "--concurrency"), (["--seconds", "x"], "--seconds")],
)
def test_bench_serve_refuses_bad_options_with_exit_2_before_it_starts_a_service(tmp_path, args, words):
    env = dict(os.environ, CURRIPO_DATA_DIR=str(tmp_path), TMPDIR=str(tmp_path))
    r = subprocess.run(
        [sys.executable, "-m", "app.cli", "bench", "serve", *args], capture_output=True, text=True, timeout=120, env=env
    )
    assert r.returncode == 2 and words in r.stderr, r.stderr
    assert list(tmp_path.iterdir()) == []  # no service's data directory was made


@pytest.mark.slow  # a served service, a training and a traversal, then six short loads (~60 s)
def test_bench_serve_drives_act_health_a_batch_and_both_ceilings_without_an_error():
    """``bench serve`` end to end: /act (answered inside the protocol: the service is ``serve`` itself), /health,
    the batched /act and the two ceilings each answer every request with a 200; the figures it reports are there.
    (Nothing about speed: that is the bench's to print, not a test's to assert.)"""
    from app.bench_serve import bench_serve

    res = bench_serve(seconds=1.0, concurrency=4, batch=16, log=lambda m: None)
    assert res["errors"] == 0
    for key in ("act", "health", "ceiling", "ceiling_protocol"):
        assert res[f"{key}_rps"] > 0 and 0 < res[f"{key}_p50_ms"] <= res[f"{key}_p99_ms"]
    assert res["batch_actions_per_s"] > 0 and res["act_of_ceiling_protocol"] > 0


@contextmanager
def _service(data_dir, tmp_path) -> Iterator[tuple]:
    """A live service on a SQLite file with serve's two lanes of workers (one of any kind, one for training
    alone), as threads: (app, port)."""
    app = create_app(make_settings(f"sqlite:///{tmp_path / 'sim.db'}", data_dir, tmp_path / "artifacts"))
    st = app.state.settings
    stop = threading.Event()
    workers = [
        threading.Thread(
            target=work_loop,
            args=(app.state.engine, Executors(st, app.state.engine, PoolState(st)).table()),
            kwargs={"stop": stop, "poll_s": 0.05, "lane": lane},
            daemon=True,
        )
        for lane in ("any", "short")
    ]
    with live_server(app) as port:
        for w in workers:
            w.start()
        try:
            yield app, port
        finally:
            stop.set()
            for w in workers:
                w.join(60)


def _simulate_cli(port: int, tmp_path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", "simulate", "--url", f"http://127.0.0.1:{port}", "--admin-token", ADMIN]
        + list(args),
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, CURRIPO_DATA_DIR=str(tmp_path / "cli")),
    )


@pytest.mark.slow  # the CLI against a live service: four trainings and three traversals (~60 s)
def test_simulated_users_at_given_targets_are_labelled_trained_traversed_and_served(data_dir, tmp_path):
    """The command itself (a subprocess, as a person runs it) against a live service: users at the given
    targets, a traversal that ran stages, each served checkpoint measured; the JSON written to --out. A user
    who joins afterwards (--join) is served by onboarding, then by the first wake grown for everyone (--grow)
    and by a fresh traversal over everyone."""
    out = tmp_path / "results" / "sim.json"
    with _service(data_dir, tmp_path) as (app, port):
        r = _simulate_cli(
            port,
            tmp_path,
            *["--users", "2", "--labels", "10", "--targets", "0.3,1.2"],
            *["--query-strategy", "active", "--round-labels", "6"],
            *["--budget", str(TINY["budget_steps"]), "--stage-steps", str(TINY["stage_steps"]), *TINY_SETS],
            *["--join", "0.8", "--grow", "--out", str(out)],
        )
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(out.read_text())
    assert [u["target"] for u in res["per_user"]] == [0.3, 1.2]
    # two rounds (6 labels, then 4), a training after each; the second round asked from the prepared lists
    assert res["query_strategy"] == "active" and res["round_labels"] == 6
    assert all([n for n, _ in u["accuracy_trace"]] == [6, 10] for u in res["per_user"])
    with Session(app.state.engine) as s:
        purposes = [
            q.purpose for q in s.exec(select(PairQuery).where(PairQuery.user_id == res["per_user"][0]["user_id"])).all()
        ]
    assert purposes == ["first"] * 4 + ["heldout"] + ["first"] + ["active"] * 3 + ["heldout"]
    assert res["stages"] >= 1 and res["env_steps"] >= TINY["stage_steps"]
    G = np.array([u["G"] for u in res["per_user"]])
    assert np.all((G >= 0) & (G <= 1)) and res["W_util"] == pytest.approx(G.mean())
    assert all(np.isfinite(u["velocity"]) for u in res["per_user"]) and res["stop_detail"]
    assert "target 0.30" in r.stdout and "target 1.20" in r.stdout and "velocity" in r.stdout
    (j,) = res["joined"]["users"]
    assert j["target"] == 0.8 and j["onboarded"]["how"] == "onboarding" and j["fresh"]["how"] == "traversal"
    assert j["seconds_to_act"] > 0 and 0 <= j["onboarded"]["G"] <= 1 and 0 <= j["fresh"]["G"] <= 1
    assert j["user_id"] not in [u["user_id"] for u in res["per_user"]]
    assert "joined" in r.stdout and "fresh traversal over everyone" in r.stdout
    grown, fresh = res["joined"]["grown"], res["joined"]["fresh"]
    assert grown["continued_from"] == res["traversal_id"] and grown["inherited"] == res["stages"] + 1
    assert fresh["continued_from"] is None and fresh["traversal_id"] == res["joined"]["fresh_traversal_id"]
    for w in (grown, fresh):
        assert [u["user_id"] for u in w["per_user"]] == [u["user_id"] for u in res["per_user"]] + [j["user_id"]]
        assert w["joined_W"]["W_util"] == pytest.approx(w["per_user"][-1]["G"])
    assert fresh["per_user"][-1]["G"] == pytest.approx(j["fresh"]["G"])  # the same checkpoint, the same rollouts
    assert f"grown: traversal {grown['traversal_id']} (from {res['traversal_id']}" in r.stdout


@pytest.mark.slow  # the CLI against a live service: trainings while a traversal of three small stages runs (~60 s)
def test_simulated_users_labelling_during_a_traversal_are_trained_again_and_the_traversal_reads_them(
    data_dir, tmp_path
):
    """--stage-labels: after the traversal's stages, every user answers 3 more pairs and is trained again while
    it runs; the result counts them, the users' models have a version for each training, every round of the
    traversal saved the models it read (models_KKKK.json), and the table it reports is the last ones' reading
    (which models a round read depends on when each training ended: the deterministic case of a change mid-run
    is tests/app/test_traversals.py's)."""
    from app.models import RewardModel
    from app.store import local
    from curripo_core.probes import wake_competence
    from curripo_core.reward_bank import assemble_bank

    out = tmp_path / "sim.json"
    with _service(data_dir, tmp_path) as (app, port):
        r = _simulate_cli(
            port,
            tmp_path,
            *["--users", "2", "--labels", "8", "--targets", "0.3,1.2", "--stage-labels", "3"],
            *["--budget", str(3 * 4 * TINY["stage_steps"]), "--stage-steps", str(4 * TINY["stage_steps"]), *TINY_SETS],
            *["--set", "c_stop=1.0", "--out", str(out)],
        )
        assert r.returncode == 0, r.stderr[-2000:]
        tid = json.loads(out.read_text())["traversal_id"]
        t = httpx.get(f"http://127.0.0.1:{port}/traversals/{tid}", headers=auth(ADMIN)).json()
        got = [httpx.get(f"http://127.0.0.1:{port}/users/{u}", headers=auth(ADMIN)).json() for u in t["user_ids"]]
    res = json.loads(out.read_text())
    rounds = res["stage_rounds"]
    assert res["stages"] == 3, res  # (stages of seconds, polled every 2 s: the first is seen while it runs)
    assert res["stage_labels"] == 3 and len(rounds) >= 1
    assert [x["after_stages"] for x in rounds] == sorted({x["after_stages"] for x in rounds})  # each stage once
    with Session(app.state.engine) as s:
        models = s.exec(select(RewardModel)).all()
    assert {m.version for m in models} == set(range(1, len(rounds) + 2))  # a training before, one after each round
    assert [u["label_count"] for u in got] == [res["labels_per_user"]] * 2 == [8 + 3 * len(rounds)] * 2
    banks, K = {m.bank_path for m in models}, models[0].members
    # whichever models each round read (that depends on when the trainings ended), the table it reports is
    # the last round's models' reading of its stored probes
    st = app.state.settings
    work = st.artifacts / "traversals" / f"t{res['traversal_id']}"
    keys = [json.loads(f.read_text())["key"] for f in sorted(work.glob("models_*.json"))]
    assert len(keys) >= res["stages"] and {p for k in keys for p, _ in k} <= banks
    bank, stats = assemble_bank([(local(st, p), row) for p, row in keys[-1]])
    want = wake_competence(bank, stats, work, list(range(len(t["wake"]))), K)[0]
    for w, node in enumerate(t["wake"]):
        for i, u in enumerate(t["user_ids"]):
            assert t["competence"][str(node["checkpoint_id"])][str(u)]["c"] == pytest.approx(want[w, i], abs=1e-9)


@pytest.mark.parametrize("params", [{"c_low": 0.5}, {"c_lo": 1.5}, {"on_empty": "wait"}])
def test_traversal_params_the_service_would_refuse_stop_the_run_before_any_user_is_created(data_dir, tmp_path, params):
    app = create_app(make_settings(f"sqlite:///{tmp_path / 'sim.db'}", data_dir, tmp_path / "artifacts"))
    with live_server(app) as port:
        with pytest.raises(ValueError, match="traversal params refused"):
            simulate(f"http://127.0.0.1:{port}", ADMIN, users=1, labels=2, params=params, log=lambda m: None)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}") as c:
            assert c.get("/users", headers={"Authorization": f"Bearer {ADMIN}"}).json() == []
