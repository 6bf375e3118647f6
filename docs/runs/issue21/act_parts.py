"""The /act fast path in parts, in one process (docs/performance.md, 2026-12-21).

A served service is prepared by ``bench_serve.served_service`` in a kept directory; the app is then built in this
process on that directory, warmed, and each part of ``ActFastPath._answer`` timed over 2,000 calls (under the 2 s
assignment TTL). Run: ``.venv/bin/python docs/runs/issue21/act_parts.py`` with nothing else running.

It measures the code of its day (up to 7944326: ``ActFastPath._answer``, gone since); run it from a worktree of that
commit. The act path after 2026-12-22 (``ActProtocol``, ``fast_answer``) is measured by act_layers.py.
"""

import asyncio
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))

import app.api.act as act  # noqa: E402
import app.bench_serve as bs  # noqa: E402
from app.main import create_app  # noqa: E402
from app.settings import Settings  # noqa: E402

N = 2000
KEPT = tempfile.mkdtemp()


class _Kept:  # served_service's TemporaryDirectory, kept: the app below reads it
    def __enter__(self):
        return KEPT

    def __exit__(self, *exc):
        return False


def per_call_us(f) -> float:
    t = time.perf_counter()
    for _ in range(N):
        f()
    return (time.perf_counter() - t) / N * 1e6


def main() -> None:
    from fastapi.testclient import TestClient

    bs.tempfile.TemporaryDirectory = lambda: _Kept()  # type: ignore[assignment,misc]
    with bs.served_service() as svc:
        pass
    app = create_app(Settings(data_dir=Path(KEPT), pool_profile="tiny", admin_token=svc.admin))
    with TestClient(app) as c:
        obs = np.random.default_rng(0).standard_normal(svc.obs_dim).round(4).tolist()
        h = {"Authorization": f"Bearer {svc.token}"}
        url = f"/users/{svc.user_id}/act"
        fast = app.middleware_stack
        while type(fast).__name__ != "ActFastPath":
            fast = fast.app
        body = json.dumps({"observation": obs}).encode()
        headers = [(b"authorization", f"Bearer {svc.token}".encode()), (b"content-type", b"application/json")]
        scope = {"type": "http", "method": "POST", "path": url, "headers": headers}
        state = app.state

        async def on_loop(f):  # the fast path runs on the event loop (a stale entry schedules its renewal there)
            return f()

        c.post(url, json={"observation": obs}, headers=h)
        ck = act.cached_assignment(state, svc.user_id)
        pol = state.policies.peek(ck[0])
        ob = np.asarray([obs])
        parts = {
            "_answer (all of it)": lambda: fast._answer(scope, body),
            "json.loads": lambda: json.loads(body),
            "ServedPolicy.act": lambda: pol.act(ob, state.rng, deterministic=True),
            "check_batch": lambda: act.check_batch([obs], svc.obs_dim, 64, True),
            "json.dumps": lambda: json.dumps({"action": [0.1] * 6}, separators=(",", ":"), allow_nan=False),
            "cached_caller": lambda: act.cached_caller(state, svc.token),
        }
        for name, f in parts.items():
            c.post(url, json={"observation": obs}, headers=h)  # the assignment fresh again
            print(f"{name:22s} {asyncio.run(on_loop(lambda f=f: per_call_us(f))):7.1f} us")


if __name__ == "__main__":
    main()
