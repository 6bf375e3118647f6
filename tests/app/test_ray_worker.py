"""The service's default compute: a worker runs a traversal's stages as tasks on the local Ray it starts
(Settings.compute = "ray"). Its wake is the one the in-process stages write, and a cancel reaches a stage
while it runs on Ray (the map polls the job between waits and cancels the tasks)."""

import threading
import time

import pytest
from conftest import ADMIN, TINY, auth, label, make_settings, make_user, run_worker
from fastapi.testclient import TestClient
from sqlmodel import Session, select

from app.main import create_app
from app.models import Checkpoint
from curripo_core.compute import RayCompute

pytestmark = pytest.mark.xdist_group("ray")  # with tests/core/test_compute.py: one xdist worker starts Ray


def _served(tmp_path, data_dir, compute: str):
    st = make_settings(f"sqlite:///{tmp_path / compute / 'curripo.db'}", data_dir, tmp_path / compute / "artifacts")
    (tmp_path / compute).mkdir()
    return TestClient(create_app(st.model_copy(update={"compute": compute})))


def _wake(client, tid) -> list:
    with Session(client.app.state.engine) as s:
        rows = s.exec(select(Checkpoint).where(Checkpoint.traversal_id == tid).order_by(Checkpoint.wake_index)).all()
        return [(c.wake_index, c.stage, c.sha256) for c in rows]


def _trained(c) -> None:
    for name, target in (("a", 0.0), ("b", 1.0)):
        uid, tok = make_user(c, name)
        label(c, uid, tok, 8, target)
    c.post("/reward-models/train", json={}, headers=auth(ADMIN))
    run_worker(c)


@pytest.mark.slow  # a traversal job on Ray, ~40-80 s (test_compute.py keeps a traversal on Ray in the fast tier)
def test_a_traversal_job_on_ray_writes_the_wake_of_in_process_stages(tmp_path, data_dir):
    import ray

    if ray.is_initialized():
        ray.shutdown()  # (so that the Ray seen below is the one this service's worker started)
    wakes = {}
    for compute in ("local", "ray"):
        with _served(tmp_path, data_dir, compute) as c:
            _trained(c)
            r = c.post("/traversals", json={"params": TINY}, headers=auth(ADMIN)).json()
            run_worker(c)
            job = c.get(f"/jobs/{r['job_id']}", headers=auth(ADMIN)).json()
            assert job["status"] == "succeeded", job
            wakes[compute] = _wake(c, r["traversal_id"])
            assert ray.is_initialized() == (compute == "ray")  # the local service never started one
    assert len(wakes["ray"]) == 3 and wakes["ray"] == wakes["local"]


def test_a_cancel_stops_a_stage_running_on_ray(tmp_path, data_dir):
    with _served(tmp_path, data_dir, "ray") as c:
        _trained(c)
        long = {**TINY, "stage_steps": 400_000, "budget_steps": 800_000}  # minutes a stage, were it not cancelled
        r = c.post("/traversals", json={"params": long}, headers=auth(ADMIN)).json()
        # a worker process runs its jobs in its main thread, where its local Ray starts; this test's worker runs in a
        # thread, so the Ray it uses is started here first, as the worker's would be (started in the thread, its
        # process died at the cancel, found when the traversal test before it, which started Ray here, went slow)
        RayCompute(address=c.app.state.settings.ray_address).start()
        worker = threading.Thread(target=run_worker, args=(c,))
        worker.start()
        deadline = time.monotonic() + 120
        while "stage 1" not in (c.get(f"/jobs/{r['job_id']}", headers=auth(ADMIN)).json()["message"] or ""):
            assert time.monotonic() < deadline, "the first stage never started"
            time.sleep(0.2)
        time.sleep(2)  # the stage is running as a Ray task
        asked = time.monotonic()
        assert c.post(f"/jobs/{r['job_id']}/cancel", headers=auth(ADMIN)).status_code == 200
        worker.join(timeout=60)
        assert not worker.is_alive()
        job = c.get(f"/jobs/{r['job_id']}", headers=auth(ADMIN)).json()
        assert job["status"] == "cancelled", job
        assert time.monotonic() - asked < 30  # a 400K-step stage takes minutes: it was stopped, not waited for
        assert _wake(c, r["traversal_id"]) == []  # the wake is recorded at a stage's end: none ended
        import ray

        total = ray.cluster_resources()["CPU"]
        while ray.available_resources().get("CPU", 0) < total:  # the task was cancelled, not left running
            assert time.monotonic() - asked < 30, f"Ray still holds {total - ray.available_resources().get('CPU', 0)}"
            time.sleep(0.2)
