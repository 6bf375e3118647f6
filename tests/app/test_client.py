"""curripo_client over real HTTP (uvicorn on a port): a robot's user downloads its served policy and runs it
locally with either backend, getting POST /act's actions; it follows a new assignment; errors are the service's."""

from __future__ import annotations

from types import SimpleNamespace

import httpx
import numpy as np
import pytest
from conftest import ADMIN, TINY, auth, label, live_server, make_user, run_worker, train_and_traverse

from app.main import create_app
from curripo_client import Client, ServiceError


@pytest.fixture
def live(settings):
    """A service on a real port with two labelled users and one traversal; the jobs run in this process."""
    app = create_app(settings)
    with live_server(app) as port, httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as http:
        c = SimpleNamespace(app=app, get=http.get, post=http.post)
        users = [make_user(c, n) for n in ("ann", "bob")]
        for (uid, tok), target in zip(users, (0.0, 1.0)):
            label(c, uid, tok, 12, target)
        train_and_traverse(c)
        yield SimpleNamespace(c=c, url=f"http://127.0.0.1:{port}", users=users)


@pytest.mark.pg_slow  # a live service with a training and two traversals: PostgreSQL in the slow tier
def test_the_local_policy_acts_as_act_does_samples_as_its_checkpoint_and_follows_a_new_assignment(live, tmp_path):
    """Both backends (onnx, numpy) against one live service: one training and traversal for the two (a
    parametrized test built the service twice)."""
    from curripo_core.policy import load_checkpoint

    (uid, tok) = live.users[0]
    pols = {b: Client(live.url, tok, uid).policy(backend=b, refresh_s=0) for b in ("onnx", "numpy")}
    obs = np.random.default_rng(1).standard_normal((8, 17)) * 2
    remote = live.c.post(f"/users/{uid}/act", json={"observations": obs.tolist()}, headers=auth(tok)).json()
    for backend, pol in pols.items():
        assert pol.backend == backend and (pol.obs_dim, pol.act_dim) == (17, 6)
        np.testing.assert_allclose(pol.act(obs), np.array(remote["actions"]), atol=1e-5, err_msg=backend)
        assert pol.act(obs[0]).shape == (6,) and pol.refresh() is False  # same checkpoint: nothing downloaded
        # the stochastic policy: the checkpoint's own samples (ActorCritic.act, as the experiments draw them)
        weights = tmp_path / f"served-{backend}.safetensors"
        weights.write_bytes(live.c.get(f"/checkpoints/{pol.checkpoint_id}/weights", headers=auth(tok)).content)
        own, _ = load_checkpoint(weights)
        np.testing.assert_allclose(pol.std, np.exp(own.log_std), rtol=1e-6)
        for s in (3, 4):
            sample = pol.act(obs, np.random.default_rng(s), deterministic=False)
            np.testing.assert_allclose(sample, own.act(obs, np.random.default_rng(s)), atol=1e-5, err_msg=backend)
            assert np.abs(sample).max() <= 1.0 and not np.allclose(sample, pol.act(obs))
        with pytest.raises(ValueError, match="needs an rng"):
            pol.act(obs, deterministic=False)
    before = pols["onnx"].checkpoint_id
    r = live.c.post("/traversals", json={"params": {**TINY, "budget_steps": 2048}}, headers=auth(ADMIN))
    assert r.status_code == 202
    run_worker(live.c)  # a new wake: the user is served one of its checkpoints
    now = live.c.get(f"/users/{uid}/policy", headers=auth(tok)).json()["checkpoint_id"]
    assert now != before
    live.c.app.state.assignment_cache.clear()  # /act remembers an assignment for ASSIGNMENT_TTL_S (2 s)
    remote = live.c.post(f"/users/{uid}/act", json={"observations": obs.tolist()}, headers=auth(tok)).json()
    for backend, pol in pols.items():
        assert pol.refresh() is True and pol.checkpoint_id == now, backend
        np.testing.assert_allclose(pol.act(obs), np.array(remote["actions"]), atol=1e-5, err_msg=backend)


@pytest.mark.pg_slow
def test_the_client_says_what_the_service_refused_and_checks_its_inputs(live):
    (uid, tok), (other, _) = live.users
    with pytest.raises(ServiceError) as e:
        Client(live.url, "not-a-token", uid).policy()
    assert e.value.status == 401
    with pytest.raises(ServiceError) as e:
        Client(live.url, tok, other).policy()  # another user's policy reads as unknown
    assert e.value.status == 404 and "not found" in e.value.detail
    pol = Client(live.url, tok, uid).policy(refresh_s=0)
    for bad in (np.zeros(5), np.full(17, np.nan), np.zeros((2, 3, 17))):
        with pytest.raises(ValueError, match="observations must be finite"):
            pol.act(bad)
    with pytest.raises(ValueError, match="backend"):
        Client(live.url, tok, uid).policy(backend="tflite")  # type: ignore[arg-type]


@pytest.mark.pg_slow
def test_the_readmes_gymnasium_rollout_runs_against_a_live_service(live):
    """The README's Python example, as written, against this service (its URL, token and user id from the
    environment variables it reads)."""
    import os
    import re
    import subprocess
    import sys
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    code = next(b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if "curripo_client" in b)
    uid, tok = live.users[0]
    env = dict(os.environ, CURRIPO_URL=live.url, CURRIPO_TOKEN=tok, CURRIPO_USER=str(uid))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    served = live.c.get(f"/users/{uid}/policy", headers=auth(tok)).json()["checkpoint_id"]
    assert f"checkpoint {served} moved" in p.stdout
