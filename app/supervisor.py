"""``curripo serve``'s worker processes, supervised: started, watched by one thread that polls them (so
a dead one is reaped at once, never left a zombie), its jobs given back to the queue the moment it is
known dead, and restarted with backoff (``worker_restart_s``, doubling while it keeps dying within a
minute of its start, up to ``worker_restart_max_s``). The same thread re-queues stale jobs of workers
elsewhere, so a job held by a dead worker does not wait for a live worker to notice it.

Every worker is started and stopped from the watching thread: ``--die-with-parent`` (PR_SET_PDEATHSIG)
fires when the *thread* that forked the child ends, so the children must belong to a thread that lives
until they are stopped."""

from __future__ import annotations

import logging
import os
import secrets
import subprocess
import sys
import threading
import time
from collections import deque

from sqlalchemy.engine import Engine

from .jobs import WORKER_NONCE_ENV, requeue_dead, requeue_stale, worker_id
from .settings import Settings

log = logging.getLogger("curripo.serve")
STABLE_S = 60.0  # a worker that lived this long before it died restarts after the first backoff again
WORKER_CMD = [sys.executable, "-P", "-m", "app.cli", "worker", "--die-with-parent"]
"""A worker runs the service's own code: -P keeps the working directory off its import path, where `-m` puts it
first, so a service started from another checkout's directory (an experiment's code snapshot on PYTHONPATH, run
from the main checkout) had its workers import that checkout's app and curripo_core instead (found 2026-12-22:
the API read checkpoint paths its workers had written in another version's form, and answered 500)."""


class WorkerSupervisor:
    def __init__(
        self,
        count: int,
        engine: Engine,
        settings: Settings,
        poll_s: float = 0.1,
        cmd: list[str] | None = None,
        short: int = 0,
    ):
        """``count`` workers of every job kind and ``short`` more of the short lane (jobs.LANES)."""
        self.count, self.engine, self.settings, self.poll_s = max(count, 0) + max(short, 0), engine, settings, poll_s
        base = cmd or WORKER_CMD
        self.lanes = ["any"] * max(count, 0) + ["short"] * max(short, 0)
        """each slot's lane (jobs.LANES)"""
        self.cmds = [base if lane == "any" else [*base, "--lane", lane] for lane in self.lanes]
        """each slot's command line"""
        self.events: deque[tuple[float, int, str, int, int | None]] = deque(maxlen=200)
        """(monotonic time, slot, "started" | "exited", pid, exit code): the recent history"""
        self._procs: list[subprocess.Popen | None] = [None] * self.count
        self._nonces = [""] * self.count
        self._started = [0.0] * self.count
        self._due = [0.0] * self.count  # when a dead slot may start again (monotonic)
        self._delay = [settings.worker_restart_s] * self.count
        self.restarts = 0
        self.deaths = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()

    # ---------------------------------------------------------------- read from the API (any thread)
    def pids(self) -> list[int]:
        return [p.pid for p in self._procs if p is not None]

    def alive(self, lane: str | None = None) -> int:
        """Workers (of ``lane``, default every lane) alive at the last poll (at most ``poll_s`` ago)."""
        return sum(p is not None for p, ln in zip(self._procs, self.lanes) if lane is None or ln == lane)

    def slots(self, lane: str) -> int:
        return self.lanes.count(lane)

    def status(self) -> str:
        """none (serve --workers 0) | running (all alive) | restarting (some dead, waiting for their backoff)."""
        if self.count == 0:
            return "none"
        return "running" if self.alive() == self.count else "restarting"

    # ---------------------------------------------------------------- life cycle
    def start(self, wait_s: float = 10.0) -> None:
        if self.count == 0 or self._thread is not None:
            return
        self._thread = threading.Thread(target=self._watch, name="worker-supervisor", daemon=True)
        self._thread.start()
        self._ready.wait(wait_s)  # the first workers are spawned

    def stop(self, timeout_s: float = 15.0) -> None:
        """Stop restarting, SIGTERM every worker, SIGKILL those still alive after 10 s (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _spawn(self, i: int) -> None:
        self._nonces[i] = secrets.token_hex(4)  # the name it gives itself, known here to name it once it dies
        p = self._procs[i] = subprocess.Popen(self.cmds[i], env={**os.environ, WORKER_NONCE_ENV: self._nonces[i]})
        self._started[i] = time.monotonic()
        self.events.append((self._started[i], i, "started", p.pid, None))
        log.info("worker %d (lane %s) started (pid %d)", i, self.lanes[i], p.pid)

    def _watch(self) -> None:
        try:
            for i in range(self.count):
                self._spawn(i)
        finally:
            self._ready.set()
        sweep_s = min(5.0, self.settings.stale_s / 4)
        last_sweep = time.monotonic()
        while not self._stop.wait(self.poll_s):
            now = time.monotonic()
            dead: list[str] = []
            for i, p in enumerate(self._procs):
                if p is not None and p.poll() is not None:  # poll() reaps it
                    self.deaths += 1
                    self.events.append((now, i, "exited", p.pid, p.returncode))
                    dead.append(worker_id(p.pid, self._nonces[i]))
                    lived = now - self._started[i]
                    if lived >= STABLE_S:
                        self._delay[i] = self.settings.worker_restart_s
                    self._due[i] = now + self._delay[i]
                    log.warning(
                        "worker %d (pid %d) exited with %s after %.1f s; restarting in %.1f s",
                        i,
                        p.pid,
                        p.returncode,
                        lived,
                        self._delay[i],
                    )
                    self._delay[i] = min(2 * self._delay[i], self.settings.worker_restart_max_s)
                    self._procs[i] = None
            self._requeue(dead, now - last_sweep >= sweep_s)
            if now - last_sweep >= sweep_s:
                last_sweep = now
            for i, p in enumerate(self._procs):
                if p is None and now >= self._due[i] and not self._stop.is_set():
                    try:
                        self._spawn(i)
                        self.restarts += 1
                    except OSError:
                        log.exception("worker %d could not be started", i)
                        self._due[i] = now + self._delay[i]
        self._terminate()

    def _requeue(self, dead: list[str], sweep: bool) -> None:
        try:
            if dead:
                ids = requeue_dead(self.engine, dead)
                if ids:
                    log.warning("job(s) %s of dead worker(s) %s re-queued", ids, dead)
            if sweep:
                requeue_stale(self.engine, self.settings.stale_s)
        except Exception:  # the database may be down for a moment: the next round tries again
            log.exception("re-queueing the jobs of dead workers failed")

    def _terminate(self) -> None:
        procs = [p for p in self._procs if p is not None]
        for p in procs:
            p.terminate()
        deadline = time.monotonic() + 10
        for p in procs:
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
