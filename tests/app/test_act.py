"""Each user's served policy: its reference, its weights, and actions from it through ``POST /users/{id}/act``
(the route, and the ASGI fast path that answers warm calls with the route's very bytes)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ADMIN, auth, make_user

import app.api.act as act_module
import app.api.deps as deps


def test_the_served_policy_is_the_users_best_checkpoint_over_the_wake(served):
    client, (uid, tok) = served.client, served.users[0]
    t = client.get(f"/traversals/{served.traversal_id}", headers=auth(ADMIN)).json()
    pol = client.get(f"/users/{uid}/policy", headers=auth(tok)).json()
    assert pol["traversal_id"] == served.traversal_id and pol["obs_dim"] == 17 and pol["act_dim"] == 6
    # served = the argmax of this user's competence over the wake (Eq. serve)
    assert pol["competence"] == pytest.approx(t["coverage"][str(uid)])
    assert client.get(f"/users/{uid}/policy", headers=auth(ADMIN)).json() == pol
    me = client.get(f"/users/{uid}", headers=auth(tok)).json()
    assert me["policy"] == {k: pol[k] for k in ("checkpoint_id", "competence", "traversal_id", "how")}
    assert pol["how"] == "traversal"


def test_a_policy_and_its_actions_are_the_users_own_another_user_reads_them_as_unknown(served):
    client, (a, _), (_, tb) = served.client, served.users[0], served.users[1]
    assert client.get(f"/users/{a}/policy", headers=auth(tb)).status_code == 404
    assert client.get(f"/users/{a}/policy").status_code == 401
    assert client.post(f"/users/{a}/act", json={"observation": [0.0] * 17}, headers=auth(tb)).status_code == 404
    assert client.post(f"/users/{a}/act", json={"observation": [0.0] * 17}, headers=auth(ADMIN)).status_code == 403
    assert client.post(f"/users/{a}/act", json={"observation": [0.0] * 17}).status_code == 401


def test_the_weights_of_the_served_checkpoint_download_for_its_user_only(served):
    client, (a, ta), (_, tb) = served.client, served.users[0], served.users[1]
    ck = client.get(f"/users/{a}/policy", headers=auth(ta)).json()["checkpoint_id"]
    w = client.get(f"/checkpoints/{ck}/weights", headers=auth(ta))
    assert w.status_code == 200 and len(w.content) > 1000
    assert w.headers["content-type"] == "application/octet-stream"
    assert client.get(f"/checkpoints/{ck}/weights", headers=auth(ADMIN)).content == w.content
    wake = client.get(f"/traversals/{served.traversal_id}", headers=auth(ADMIN)).json()["wake"]
    others = [n["checkpoint_id"] for n in wake if n["checkpoint_id"] != ck]
    assert others and client.get(f"/checkpoints/{others[0]}/weights", headers=auth(ta)).status_code == 404
    theirs = client.get(f"/users/{served.users[1][0]}/policy", headers=auth(tb)).json()["checkpoint_id"]
    if theirs != ck:  # another user's checkpoint reads like an unknown one
        assert client.get(f"/checkpoints/{ck}/weights", headers=auth(tb)).status_code == 404
    assert client.get("/checkpoints/999999/weights", headers=auth(ta)).status_code == 404


def test_the_onnx_export_acts_as_act_does_for_its_user_only(served, tmp_path):
    """GET /checkpoints/{id}/onnx: onnxruntime on the downloaded model answers what POST /act answers
    (deterministic) to 1e-5, normaliser included; another user's checkpoint is unknown; a file removed here comes
    back from the artifact store, one gone from the store too is 410."""
    import shutil

    import onnxruntime as ort

    client, (a, ta) = served.client, served.users[0]
    ck = client.get(f"/users/{a}/policy", headers=auth(ta)).json()["checkpoint_id"]
    r = client.get(f"/checkpoints/{ck}/onnx", headers=auth(ta))
    assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
    assert r.headers["etag"] == f'"{ck}"' and f"checkpoint-{ck}.onnx" in r.headers["content-disposition"]
    session = ort.InferenceSession(r.content, providers=["CPUExecutionProvider"])
    obs = (np.random.default_rng(0).standard_normal((32, 17)) * 3).round(4)
    local = session.run(None, {"observation": obs})[0]
    remote = client.post(f"/users/{a}/act", json={"observations": obs.tolist()}, headers=auth(ta)).json()["actions"]
    np.testing.assert_allclose(local, np.array(remote), atol=1e-5)
    assert np.abs(local).max() <= 1.0
    mean, std = session.run(["mean", "std"], {"observation": obs})  # what a robot samples the policy from
    np.testing.assert_array_equal(np.clip(mean, -1, 1), local)
    assert std.shape == (6,) and (std > 0).all()
    wake = client.get(f"/traversals/{served.traversal_id}", headers=auth(ADMIN)).json()["wake"]
    others = [n["checkpoint_id"] for n in wake if n["checkpoint_id"] != ck]
    assert client.get(f"/checkpoints/{others[0]}/onnx", headers=auth(ta)).status_code == 404
    assert client.get(f"/checkpoints/{ck}/onnx").status_code == 401
    assert client.get("/checkpoints/999999/onnx", headers=auth(ADMIN)).status_code == 404
    # the admin reads any. A checkpoint whose file was removed here is copied back from the artifact store (the
    # same bytes); one gone from both (a row from before the store whose file was removed) answers 410
    from sqlmodel import Session

    from app.models import Artifact, Checkpoint
    from app.store import local

    st = client.app.state.settings
    with Session(client.app.state.engine) as db:
        row = db.get(Checkpoint, others[0])
        file = local(st, row.path)
        assert not row.path.startswith("/") and db.get(Artifact, row.path).sha256 == row.sha256
    shutil.move(file, tmp_path / "moved")
    assert client.get(f"/checkpoints/{others[0]}/onnx", headers=auth(ADMIN)).status_code == 200
    assert file.read_bytes() == (tmp_path / "moved").read_bytes()
    file.unlink()
    with Session(client.app.state.engine) as db:
        kept = db.get(Artifact, row.path)
        db.delete(kept)
        db.commit()
        kept = Artifact(key=kept.key, sha256=kept.sha256, size=kept.size, data=kept.data)
    try:
        assert client.get(f"/checkpoints/{others[0]}/onnx", headers=auth(ADMIN)).status_code == 410
        assert client.get(f"/checkpoints/{others[0]}/weights", headers=auth(ADMIN)).status_code == 410
    finally:
        with Session(client.app.state.engine) as db:
            db.add(kept)
            db.commit()
    assert client.get(f"/checkpoints/{others[0]}/onnx", headers=auth(ADMIN)).status_code == 200


def test_act_answers_one_observation_or_a_batch_deterministic_by_default(served):
    client, (uid, tok) = served.client, served.users[0]
    obs = np.zeros(17).tolist()
    a = client.post(f"/users/{uid}/act", json={"observation": obs}, headers=auth(tok))
    assert a.status_code == 200 and len(a.json()["action"]) == 6
    b = client.post(f"/users/{uid}/act", json={"observations": [obs, obs]}, headers=auth(tok)).json()
    assert b["actions"][0] == pytest.approx(a.json()["action"], abs=1e-5)  # deterministic by default
    noisy = client.post(f"/users/{uid}/act", json={"observation": obs, "deterministic": False}, headers=auth(tok))
    assert len(noisy.json()["action"]) == 6 and noisy.json()["action"] != a.json()["action"]


def test_warm_act_calls_take_the_fast_path_and_answer_the_routes_very_bytes(served):
    client, (uid, tok) = served.client, served.users[0]
    url, state = f"/users/{uid}/act", client.app.state
    obs = np.random.default_rng(0).standard_normal(17).round(3).tolist()
    for body in ({"observation": obs}, {"observations": [obs, [0] * 17]}, {"observation": [1] * 17}):
        state.assignment_cache.clear()  # cold: the route answers (and fills the cache)
        n0 = state.metrics.act_fast
        ref = client.post(url, json=body, headers=auth(tok))
        assert ref.status_code == 200 and state.metrics.act_fast == n0
        warm = client.post(url, json=body, headers=auth(tok))
        assert state.metrics.act_fast == n0 + 1, "the warm call did not take the fast path"
        assert warm.status_code == 200 and warm.content == ref.content
        assert warm.headers["content-type"] == ref.headers["content-type"] == "application/json"


def test_an_expired_assignment_answers_while_one_background_read_renews_it_and_a_failed_read_drops_it(served):
    """Past its TTL a cached assignment still answers /act (no request waits on the database) while one read of it
    runs in a worker thread; a read that fails (here: the user has no assignment) drops it, so the next call
    asks the route, which says why (404). Past TTL + ASSIGNMENT_STALE_S the request reads it itself."""
    import time

    from app.api.act import ASSIGNMENT_STALE_S, ASSIGNMENT_TTL_S

    client, (uid, tok) = served.client, served.users[0]
    url, state, obs = f"/users/{uid}/act", client.app.state, {"observation": [0.0] * 17}
    assert client.post(url, json=obs, headers=auth(tok)).status_code == 200  # cached, policy loaded
    expiry, *rest = state.assignment_cache[uid]
    state.assignment_cache[uid] = (time.monotonic() - 1.0, *rest)  # expired a second ago
    n0 = state.metrics.act_fast
    assert client.post(url, json=obs, headers=auth(tok)).status_code == 200
    assert state.metrics.act_fast == n0 + 1  # answered from the stale entry, on the fast path
    deadline = time.monotonic() + 10
    # the background read renews it, then its task ends (on the event loop, a moment after the read wrote the cache
    # from its thread: under load a check between the two found the task still there)
    while state.assignment_cache[uid][0] <= time.monotonic() or state.assignment_refresh:
        assert time.monotonic() < deadline, (
            f"the background read did not renew the assignment and end: {state.assignment_refresh}"
        )
        time.sleep(0.01)
    assert state.assignment_cache[uid][1:] == tuple(rest)
    # too old to answer: the route reads it (and answers alike)
    state.assignment_cache[uid] = (time.monotonic() - ASSIGNMENT_TTL_S - ASSIGNMENT_STALE_S, *rest)
    n0 = state.metrics.act_fast
    assert client.post(url, json=obs, headers=auth(tok)).status_code == 200 and state.metrics.act_fast == n0
    # a user with no assignment whose stale entry a read cannot renew: dropped, then the route's 404
    new, new_tok = make_user(client, "carl")
    state.assignment_cache[new] = (time.monotonic() - 1.0, *rest)
    assert client.post(f"/users/{new}/act", json=obs, headers=auth(new_tok)).status_code == 200  # (stale, served)
    while new in state.assignment_cache:
        assert time.monotonic() < deadline, "the failed read did not drop the entry"
        time.sleep(0.01)
    r = client.post(f"/users/{new}/act", json=obs, headers=auth(new_tok))
    assert r.status_code == 404 and not state.assignment_refresh


def test_act_refuses_bad_observations_from_the_route_even_on_warm_caches(served):
    client, (uid, tok) = served.client, served.users[0]
    url, state = f"/users/{uid}/act", client.app.state
    assert client.post(url, json={"observation": [0.0] * 17}, headers=auth(tok)).status_code == 200  # warm
    n_fast = state.metrics.act_fast
    for body in (
        {"observation": [0.0] * 16},
        {"observation": [0.0] * 18},
        {"observation": ["a"] * 17},
        {"observations": [[0.0] * 17, [0.0] * 3]},
        {},
        {"observation": [0.0] * 17, "observations": []},
        {"observations": []},
        {"observations": [[0.0] * 17] * 65},
        {"observation": [0.0] * 17, "deterministic": "yes"},
    ):
        r = client.post(url, json=body, headers=auth(tok))
        assert 400 <= r.status_code < 500 and "detail" in r.json(), (body, r.text)
    for bad in (b"NaN", b"Infinity", b"-Infinity"):
        raw = b'{"observation": [' + b", ".join([b"0.0"] * 16 + [bad]) + b"]}"
        r = client.post(url, content=raw, headers={**auth(tok), "Content-Type": "application/json"})
        assert r.status_code == 422 and "NaN or infinity" in r.json()["detail"][0]["msg"], r.text
        assert r.json()["detail"][0]["loc"] == ["body", "observation"]
    for raw, ctype in (
        (b'{"observation": [0.0', "application/json"),
        (b"[1, 2]", "application/json"),
        (json.dumps({"observation": [0.0] * 17}).encode(), "text/plain"),
        (json.dumps({"observation": [True] * 17}).encode(), "application/json"),
        (json.dumps({"observation": [0.0] * 17, "extra": 1}).encode(), "application/json"),
    ):
        r = client.post(url, content=raw, headers={**auth(tok), "Content-Type": ctype})
        assert 400 <= r.status_code < 500 and "detail" in r.json(), (raw, r.text)
    assert state.metrics.act_fast == n_fast


def test_the_fast_path_declines_what_the_route_would_refuse(served):
    client, (uid, tok) = served.client, served.users[0]
    url, state = f"/users/{uid}/act", client.app.state
    good = json.dumps({"observation": [0.0] * 17}).encode()
    assert client.post(url, content=good, headers={**auth(tok), "Content-Type": "application/json"}).status_code == 200
    n_fast = state.metrics.act_fast
    r = client.post(
        url,
        content=good,
        headers=[
            ("Authorization", "Bearer not-a-token"),
            ("Authorization", f"Bearer {tok}"),
            ("Content-Type", "application/json"),
        ],
    )
    assert r.status_code == 401  # the first Authorization header counts, as in Starlette
    r = client.post(url, content=good, headers={**auth(tok), "Content-Type": "application/jsonx"})
    assert r.status_code == 422
    arabic = "".join(chr(0x0660 + int(d)) for d in str(uid))  # Unicode digits: int() takes them, the route does not
    r = client.post(f"/users/{arabic}/act", content=good, headers={**auth(tok), "Content-Type": "application/json"})
    assert r.status_code == 422
    for big in ("2147483648", "9" * 30, "0"):  # ids no integer column holds: 422 from the route, not the fast path
        r = client.post(f"/users/{big}/act", content=good, headers={**auth(tok), "Content-Type": "application/json"})
        assert r.status_code == 422, (big, r.text)
    r = client.post(url, content=good, headers={**auth(ADMIN), "Content-Type": "application/json"})
    assert r.status_code == 403  # the admin may not act as a user, warm or not
    assert state.metrics.act_fast == n_fast


def test_the_fast_path_asks_who_may_act_of_the_same_functions_as_the_routes_dependency():
    """One definition of who may act: deps.self_only over deps.cached_caller, which deps.resolve_caller
    (the route's dependency, deps.acting_user) tries first."""
    assert act_module.self_only is deps.self_only and act_module.cached_caller is deps.cached_caller
    from app.api.routes.policies import act

    assert act_module.ACT_PATH == "/users/{user_id}/act"
    assert act.__module__ == "app.api.routes.policies" and act_module.ActFastPath.__module__ == "app.api.act"
