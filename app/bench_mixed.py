"""``curripo bench mixed``: the service under ordinary mixed load, as an outsider can make it.

``curripo serve`` (its API and worker, a real assigned checkpoint: ``bench_serve.served_service``) on the
database given, then for ``seconds`` at once: readers of ``GET /users/{id}/preferences``, actors on
``POST /users/{id}/act`` and labellers (``queries/next`` then ``preferences``), each kind with the real
user's token and with a bogus one. Every request has ``timeout_s`` to answer; one that does not counts
as hung. After the load, ``GET /health`` must answer within ``timeout_s`` as well.

What it reports per kind of client: requests, answers by status class, hung requests, p50 / p99 / max
latency. The mixed-load test asserts no 5xx and nothing hung; the latencies go to docs/performance.md
(never asserted).
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import httpx
import numpy as np

from .bench_serve import served_service

BOGUS = "not-a-real-token"


@dataclass
class Tally:
    latencies: list[float] = field(default_factory=list)
    statuses: Counter = field(default_factory=Counter)
    hung: int = 0
    errors: list[str] = field(default_factory=list)  # a transport error's words (first few)
    lock: threading.Lock = field(default_factory=threading.Lock)  # shared by every thread of one kind

    def add(self, status: int | None, seconds: float = 0.0, error: str | None = None) -> None:
        with self.lock:
            if status is None:
                self.hung += 1
                return
            self.statuses[status] += 1
            if error is not None:
                self.errors.append(error)
            else:
                self.latencies.append(seconds)

    def summary(self) -> dict:
        a = np.asarray(self.latencies or [0.0]) * 1000
        return {
            "requests": len(self.latencies) + self.hung,
            "statuses": {str(k): v for k, v in sorted(self.statuses.items())},
            "5xx": sum(v for k, v in self.statuses.items() if k >= 500),
            "hung": self.hung,
            "transport_errors": self.errors[:5],
            "p50_ms": round(float(np.percentile(a, 50)), 2),
            "p99_ms": round(float(np.percentile(a, 99)), 2),
            "max_ms": round(float(a.max()), 2),
        }


def _client_loop(kind: str, url: str, uid: int, token: str, obs: list[float], stop: float, timeout_s: float, t: Tally):
    h = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=url, timeout=timeout_s) as c:
        while time.monotonic() < stop:
            t0 = time.perf_counter()
            try:
                if kind == "reader":
                    r = c.get(f"/users/{uid}/preferences", headers=h)
                elif kind == "actor":
                    r = c.post(f"/users/{uid}/act", json={"observation": obs}, headers=h)
                else:  # labeller: a pair, then its answer
                    r = c.get(f"/users/{uid}/queries/next", headers=h)
                    if r.status_code == 200:
                        r = c.post(
                            f"/users/{uid}/preferences",
                            json={"query_id": r.json()["query_id"], "choice": "a"},
                            headers=h,
                        )
            except httpx.TimeoutException:
                t.add(None)
                continue
            except httpx.HTTPError as e:  # refused or reset: counted as a 5xx (599), the server failed it
                t.add(599, error=f"{type(e).__name__}: {e}")
                time.sleep(0.05)
                continue
            t.add(r.status_code, time.perf_counter() - t0)


CLIENTS = {"reader": (12, 12), "actor": (2, 2), "labeller": (2, 1)}
"""Threads per kind: (with the user's token, with a bogus one)."""


def mixed_load(url: str, uid: int, token: str, obs_dim: int, seconds: float = 20.0, timeout_s: float = 10.0) -> dict:
    """Drive a running service (``uid``/``token``: a user with a served policy); the report."""
    obs = np.random.default_rng(0).standard_normal(obs_dim).round(4).tolist()
    stop = time.monotonic() + seconds
    tallies: dict[str, Tally] = {}
    threads = []
    for kind, (real, bogus) in CLIENTS.items():
        for which, n in (("token", real), ("bogus", bogus)):
            t = tallies[f"{kind}/{which}"] = Tally()
            for _ in range(n):
                tok = token if which == "token" else BOGUS
                th = threading.Thread(
                    target=_client_loop, args=(kind, url, uid, tok, obs, stop, timeout_s, t), daemon=True
                )
                threads.append(th)
    for th in threads:
        th.start()
    for th in threads:
        th.join(seconds + 3 * timeout_s)
    still = sum(th.is_alive() for th in threads)
    t0 = time.perf_counter()
    after: dict[str, object]
    try:
        health = httpx.get(f"{url}/health", timeout=timeout_s)
        after = {"status": health.status_code, "ms": round(1000 * (time.perf_counter() - t0), 2)}
    except httpx.HTTPError as e:
        after = {"status": None, "ms": None, "error": f"{type(e).__name__}: {e}"}
    return {
        "seconds": seconds,
        "timeout_s": timeout_s,
        "clients": {k: v.summary() for k, v in tallies.items()},
        "threads_still_running": still,
        "health_after": after,
    }


def bench_mixed(database_url: str | None, seconds: float = 20.0, timeout_s: float = 10.0, log=print) -> dict:
    """``curripo serve`` on ``database_url`` (None: its default SQLite file in a temporary data
    directory), a served user, then ``mixed_load``."""
    env = {} if database_url is None else {"CURRIPO_DATABASE_URL": database_url}
    with served_service(env, log) as svc:
        log(f"mixed load for {seconds:.0f} s: {sum(a + b for a, b in CLIENTS.values())} client threads ...")
        res = mixed_load(svc.url, svc.user_id, svc.token, svc.obs_dim, seconds, timeout_s)
    res["database"] = "sqlite" if database_url is None else database_url.split(":", 1)[0]
    return res
