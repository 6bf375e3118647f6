"""The compute layer: a local Ray in the suite (capped at 2 CPUs and 100 MB of object store), whose tasks return
what this process computes, bit for bit: a PPO run, and a whole traversal (a race's racers and a round's stages
run as tasks at once)."""

import hashlib
import json
import os
import signal
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from curripo_core.compute import OBJECT_STORE_BYTES, LocalCompute, RayCompute, default_compute
from curripo_core.config import BankConfig, PPOConfig

pytestmark = pytest.mark.xdist_group("ray")  # one xdist worker starts the suite's local Ray


@pytest.fixture(scope="module")
def ray_compute():
    import sys

    import ray
    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # pytest's test modules are not importable there
    c = RayCompute(local_cpus=2)
    before = signal.signal(signal.SIGTERM, _own_sigterm)
    try:
        c.start()
        SIGTERM_AFTER_START.append(signal.getsignal(signal.SIGTERM))
    finally:
        signal.signal(signal.SIGTERM, before)
    yield c
    ray.shutdown()


SIGTERM_AFTER_START: list = []


def _own_sigterm(signum, frame):  # what a worker process of the service installs: hand the job back, then stop
    pass


def test_starting_ray_leaves_the_processs_own_sigterm_handler_in_place(ray_compute):
    """ray.init sets SIGTERM to sys.exit; a service worker that stops cleanly on SIGTERM (it hands its running job
    back) then died mid-job instead, its job waiting stale_s and counting an attempt."""
    assert SIGTERM_AFTER_START == [_own_sigterm]


@pytest.fixture(scope="module")
def setting(tmp_path_factory):
    from curripo_core.pipeline import population_for
    from curripo_core.pool import build_pool
    from curripo_core.reward_bank import compute_stats, fit_bank
    from curripo_core.users import make_preferences

    pool = build_pool("hc-1d", "tiny", tmp_path_factory.mktemp("data"))
    pop = population_for(pool, 3, seed=0)
    prefs = make_preferences(pop, pool.segments, 400, "oracle", 0)
    fit = fit_bank(pool.segments, prefs, BankConfig(max_steps=300, eval_every=100), 0)
    return pool, pop, fit, compute_stats(fit.bank, pool.segments)


def square(x, y=0):
    return x * x + y


def fails(x):
    raise ValueError(f"no good: {x}")


def test_local_and_ray_map_give_the_calls_results_in_order(ray_compute):
    import ray

    calls = [(i, 1) for i in range(5)]
    assert LocalCompute().map(square, calls) == ray_compute.map(square, calls) == [1, 2, 5, 10, 17]
    assert ray_compute.map(square, []) == []
    # the suite's Ray is the capped local one: 2 CPUs, the 100 MB object store (Ray's default is ~30 % of RAM)
    res = ray.cluster_resources()
    assert res["CPU"] == 2 and res["object_store_memory"] == pytest.approx(OBJECT_STORE_BYTES, rel=0.01)


def beats_for(seconds):
    import time

    from curripo_core.compute import beat

    end = time.monotonic() + seconds
    while time.monotonic() < end:
        beat()
        time.sleep(0.05)
    return seconds


def silent_for(seconds):  # a task that hangs this long: no beat until it ends
    import time

    time.sleep(seconds)
    return seconds


def test_a_ray_task_that_beats_is_seen_alive_while_one_that_hangs_is_seen_only_at_its_end(ray_compute):
    """The stall watch of a Ray traversal: every poll counted as alive, so a hung task kept its job running
    forever. Now only a task's beats (train_ppo's, after each rollout) and its end reach ``beat``."""
    import time

    seen: dict[str, list[float]] = {}
    for name, fn in (("beating", beats_for), ("silent", silent_for)):
        seen[name] = []
        t0 = time.monotonic()
        assert ray_compute.map(fn, [(3.5,)], beat=lambda n=name: seen[n].append(time.monotonic())) == [3.5]
        seen[name] = [t - t0 for t in seen[name]]
    assert len(seen["silent"]) == 1 and seen["silent"][0] >= 3.5  # its end only
    assert len(seen["beating"]) >= 3  # at least two while it ran (about one a second), then its end


def test_a_call_here_reaches_the_maps_beat_hook_at_most_once_a_poll_interval():
    from curripo_core.compute import beat, beating

    calls: list[int] = []

    def busy(n):
        for _ in range(n):
            beat()
        return n

    assert LocalCompute().map(busy, [(1000,), (1000,)], beat=lambda: calls.append(1)) == [1000, 1000]
    assert calls == [1]  # 2,000 beats within a second: throttled to one
    beat()  # outside a map with a hook: nothing
    assert LocalCompute().map(busy, [(10,)]) == [10] and calls == [1]
    outer: list[int] = []
    with beating(lambda: outer.append(1)):  # a map given no hook keeps the one its thread has (a watched job's)
        assert LocalCompute().map(busy, [(10,)]) == [10]
    assert outer == [1]


@pytest.mark.slow  # a Ray restart (~10 s)
def test_a_ray_started_again_in_the_same_process_gets_a_board_of_its_own(ray_compute):
    """The board was kept by Ray's job id, which a new local Ray starts again at 1: after a shutdown and a new
    init, a map handed its tasks the old session's actor handle."""
    import ray

    assert ray_compute.map(beats_for, [(1.5,)], beat=lambda: None) == [1.5]
    ray.shutdown()
    ray_compute.start()  # the same settings: the module's later tests use it
    seen: list[int] = []
    assert ray_compute.map(beats_for, [(2.5,)], beat=lambda: seen.append(1)) == [2.5]
    assert len(seen) >= 2


def test_a_failing_ray_task_raises_its_own_error_here(ray_compute):
    with pytest.raises(ValueError, match="no good: 2"):
        ray_compute.map(fails, [(2,)])


def test_default_compute_reads_the_environment(monkeypatch):
    monkeypatch.delenv("CURRIPO_COMPUTE", raising=False)
    monkeypatch.delenv("CURRIPO_RAY_ADDRESS", raising=False)
    assert isinstance(default_compute(), LocalCompute)
    monkeypatch.setenv("CURRIPO_RAY_ADDRESS", "10.0.0.9:6379")
    c = default_compute()
    assert isinstance(c, RayCompute) and c.address == "10.0.0.9:6379"  # joins it on its first map, not now
    monkeypatch.setenv("CURRIPO_COMPUTE", "local")
    assert isinstance(default_compute(), LocalCompute)
    with pytest.raises(ValueError, match="compute must be"):
        default_compute("spark")


def _ppo_run(pool, fit, stats, user, seed):
    from curripo_core.ppo import train_ppo
    from curripo_core.reward_bank import user_reward

    res = train_ppo(pool.task, user_reward(fit.bank, stats, user), 192, PPOConfig(n_steps=64), seed=seed)
    return res.policy


def test_a_ppo_run_on_ray_is_bit_identical_to_the_run_here(ray_compute, setting):
    pool, pop, fit, stats = setting
    calls = [(pool, fit, stats, 0, 0), (pool, fit, stats, 2, 1)]
    here, there = LocalCompute().map(_ppo_run, calls), ray_compute.map(_ppo_run, calls)
    for a, b in zip(here, there, strict=True):
        assert np.array_equal(a.theta, b.theta)
        assert np.array_equal(a.obs_rms.mean, b.obs_rms.mean) and np.array_equal(a.obs_rms.var, b.obs_rms.var)
    assert not np.array_equal(here[0].theta, here[1].theta)


def _files(d: Path) -> dict:
    """Every file's sha256; state.json without its wall times (the one thing that differs run to run)."""
    out = {}
    for p in sorted(d.rglob("*")):
        if p.name == "state.json":
            doc = json.loads(p.read_text())
            for n in doc["state"]["wake"]:
                n["wall_time_s"] = 0.0
            out[p.name] = doc
        elif p.is_file():
            out[str(p.relative_to(d))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.mark.parametrize("parallel", [1, 2])
def test_a_traversal_on_ray_writes_the_local_wake_file_for_file(ray_compute, setting, tmp_path, parallel):
    """k = 1 is the paper's algorithm, on Ray as here; k = 2 runs a round's two stages (and a race's two
    racers) as tasks at once, and its wake is the one this process computes running them in turn."""
    from curripo_core.traversal import TraversalConfig, build_traversal, wake_is_tree

    pool, pop, fit, stats = setting
    cfg = TraversalConfig(c_lo=0.0, stage_steps=512, budget_steps=2048, probe_episodes=2, probe_steps=100)
    cfg = replace(cfg, start_rule="race", on_empty="closest", parallel=parallel)
    runs = {}
    events: dict[str, list[str]] = {"here": [], "ray": []}
    for name, compute in (("here", LocalCompute()), ("ray", ray_compute)):
        d = tmp_path / name
        res = build_traversal(
            pool.task, fit.bank, stats, cfg, PPOConfig(n_steps=64), 0, pool.segments.length, d,
            store_probes=True, compute=compute, callback=lambda ev, n=name: events[n].append(ev["event"]),
        ).run()  # fmt: skip
        runs[name] = (res, _files(d))
    assert "alive" in events["ray"]  # a round's tasks beat, which is what the service's stall watch reads
    res = runs["ray"][0]
    assert wake_is_tree(res.wake) and res.state.stop_reason == "budget"
    assert runs["here"][1] == runs["ray"][1]
    assert any("race" in n.info for n in res.wake)  # a stage raced: two racers ran as two tasks
    if parallel == 2:
        assert max(n.info["round_size"] for n in res.wake[1:]) == 2


def test_ppo_train_split_into_ray_tasks_gives_the_one_process_batch(ray_compute, setting, tmp_path):
    """The baselines' per-user runs on Ray: a batch of 3 split into 2 tasks, each the batched loop over its share,
    equals the batch trained in this process, run for run; each part checkpoints in its own directory."""
    from curripo_core.ppo import train
    from curripo_core.reward_bank import user_reward

    pool, pop, fit, stats = setting
    fns = [user_reward(fit.bank, stats, u) for u in range(3)]
    cfg = PPOConfig(n_steps=64)
    one = train(pool.task, fns, 192, cfg, seeds=[5, 6, 7])
    split = train(pool.task, fns, 192, cfg, seeds=[5, 6, 7], workers=2, compute=ray_compute, checkpoint_dir=tmp_path)
    assert len(set(ray_compute.nodes)) == 1 and len(ray_compute.nodes) == 2  # two tasks on the one local node
    for a, b in zip(one, split, strict=True):
        assert np.array_equal(a.policy.theta, b.policy.theta) and a.steps == b.steps
    assert sorted(p.name for p in tmp_path.iterdir()) == ["part-0-of-2", "part-1-of-2"]
    assert ray_compute.slots() == 2


@pytest.mark.slow  # two RM runs of the tiny profile (~30 s)
def test_rm_run_on_ray_gives_the_local_results(ray_compute, tmp_path):
    from curripo_core.experiments import run_setting

    kw = dict(task="hc-1d", users=3, feedback="oracle", method="rm", seed=0, profile="tiny", log=lambda m: None)
    here = run_setting(**kw, out=tmp_path / "here", data_dir=tmp_path / "data")
    there = run_setting(**kw, out=tmp_path / "ray", data_dir=tmp_path / "data", compute=ray_compute)
    assert there["compute"] == "ray" and here["compute"] == "local"
    assert [u["G"] for u in there["per_user"]] == [u["G"] for u in here["per_user"]]
    assert there["W_util"] == here["W_util"]


@pytest.mark.slow  # two pool builds, ~25-50 s
def test_a_pool_built_on_ray_is_the_pool_built_here_array_for_array(ray_compute, tmp_path):
    """The pool's policy batches as Ray tasks: the same segments, bit for bit (the shipped pools' premise: a
    rebuild from their command gives their arrays; docs/runs/issue21 checks the HC-1D paper pool on Ray)."""
    from curripo_core.pool import build_pool

    here = build_pool("hc-1d", "tiny", tmp_path / "here", workers=1)
    there = build_pool("hc-1d", "tiny", tmp_path / "ray", compute=ray_compute)
    assert len(ray_compute.nodes) > 1  # the policy batches ran as tasks
    for f in ("obs", "act", "features", "qpos", "qvel", "source", "start"):
        np.testing.assert_array_equal(getattr(there.segments, f), getattr(here.segments, f), err_msg=f)
    assert there.info["key"] == here.info["key"]


def test_ray_and_onnxruntime_are_dependencies_the_installed_package_declares():
    """The wheel test installs without dependencies (they are this venv's), so it cannot see one missing from
    pyproject: the installed distribution's metadata must name both, in a range the installed versions meet."""
    from importlib.metadata import requires, version

    from packaging.requirements import Requirement

    declared = {r.name: r for r in map(Requirement, requires("curripo") or []) if r.marker is None}
    for name in ("ray", "onnxruntime"):
        assert name in declared, f"{name} is not a dependency of the installed curripo"
        assert declared[name].specifier.contains(version(name)), (name, version(name), str(declared[name]))
    import onnxruntime  # noqa: F401
    import ray  # noqa: F401


def test_a_policy_that_travels_keeps_its_parameter_views_on_its_own_writable_vector():
    """ActorCritic's named parameters are views of one flat vector; pickled (as Ray does) they must come back as
    views of the new vector, writable, not copies that a later update of theta would leave behind."""
    import pickle

    from curripo_core.policy import ActorCritic

    p = ActorCritic(4, 2, hidden=8, seed=3)
    q = pickle.loads(pickle.dumps(p))
    assert np.array_equal(q.theta, p.theta) and q.theta.flags.writeable
    q.theta[:] = 0.5
    assert all(np.all(v == 0.5) for v in q.p.values())  # every view follows the vector
    assert not np.all(p.theta == 0.5)
    assert len(pickle.dumps(p)) < 1.2 * p.theta.nbytes + 4096  # the views are not pickled as arrays of their own


def test_a_cluster_address_nobody_answers_fails_in_words_instead_of_waiting(monkeypatch):
    """ray.init on a dead address waits on its retries without end (measured: still waiting after 2 minutes); a job
    on it would stay running with nothing behind it. RayCompute refuses it in seconds, naming the address."""
    import socket
    import time

    import ray

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    if ray.is_initialized():
        ray.shutdown()
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match=f"no Ray cluster answers at 127.0.0.1:{port}"):
        RayCompute(address=f"127.0.0.1:{port}").map(square, [(1,)])
    assert time.monotonic() - t0 < 15 and not ray.is_initialized()


def test_ray_tasks_import_the_drivers_curripo_core_not_the_working_directorys(tmp_path):
    """A Ray worker starts with the driver's working directory first on its path: a driver run from this checkout
    with a snapshot of the code on PYTHONPATH (how the experiments run) had its tasks import this checkout's
    curripo_core. A driver in a subprocess, its curripo_core a copy, its working directory the repository."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    shutil.copytree(repo / "curripo_core", tmp_path / "snap" / "curripo_core", ignore=shutil.ignore_patterns("pools"))
    script = (
        "import curripo_core\n"
        "from curripo_core.compute import RayCompute\n"
        "def where(_):\n"
        "    import curripo_core\n"
        "    return curripo_core.__file__\n"
        "print(curripo_core.__file__)\n"
        "print(RayCompute(local_cpus=1).map(where, [(0,)])[0])\n"
    )
    (tmp_path / "driver.py").write_text(script)
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "snap"), "OMP_NUM_THREADS": "1"}
    env.pop("CURRIPO_RAY_ADDRESS", None)
    out = subprocess.run(
        [sys.executable, str(tmp_path / "driver.py")], cwd=repo, env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]
    driver, task = out.stdout.split()[-2:]
    assert driver.startswith(str(tmp_path / "snap")) and task == driver
