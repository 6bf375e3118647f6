"""Where the expensive, independent pieces run: in this process (:class:`LocalCompute`), or as Ray tasks
(:class:`RayCompute`) on a local Ray started here or on the cluster at ``CURRIPO_RAY_ADDRESS``.

Both answer ``map(fn, calls)`` with ``[fn(*c) for c in calls]`` in order; Ray runs the calls at once, one CPU
each. What a call computes does not depend on where it runs: a Ray worker runs with one OpenMP/BLAS thread
(``RAY_ENV``), the setting the experiments and the test suite run under, and returns the same bits
(tests/core/test_compute.py). ``fn`` and the calls' arguments reach the workers pickled (cloudpickle), so an
object that knows it is about to travel can drop what only this process can use (traversal.PPOStage drops
its progress hook and resolves its following models)."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol

RAY_ADDRESS_ENV = "CURRIPO_RAY_ADDRESS"
"""the Ray cluster to join ("auto", "ray://host:10001" or "host:6379"); unset: a local Ray starts in-process."""
COMPUTE_ENV = "CURRIPO_COMPUTE"
""""local" or "ray": where :func:`default_compute` runs the pieces."""
OBJECT_STORE_BYTES = 100 * 1024**2
"""a local Ray's object store (Ray's own default is ~30 % of RAM): the objects that travel are checkpoints
(~46 KB), banks (9 KB a model), probe segments (~0.2 MB) and at most a pool (21 MB, the Hopper paper pool)."""
POLL_S = 1.0
"""how often a Ray map calls its ``poll`` hook while its tasks run."""
RAY_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
"""every Ray worker's threads: one, as the experiments run (and the bits of a PPO run depend on them)."""


_SINK = threading.local()


def beat() -> None:
    """One unit of progress of a long call (train_ppo calls it after every rollout): it reaches the ``beat`` hook
    of the map running the call, from this process or from a Ray task, at most once per POLL_S; outside a map
    with a hook it does nothing. A call that hangs stops beating, which is how a job's stall watch tells a hung
    Ray task from a slow one (app/jobs.py)."""
    hook = getattr(_SINK, "hook", None)
    if hook is not None:
        hook()


def current_beat() -> Callable[[], None] | None:
    """The hook :func:`beat` reaches in this thread now (None: none), for a map that runs calls elsewhere to pass
    on as its ``beat``, so that their beats reach it too."""
    return getattr(_SINK, "hook", None)


def set_beat(hook: Callable[[], None] | None, every: float = POLL_S) -> None:
    """From now on, :func:`beat` calls in this thread reach ``hook``, throttled to one per ``every`` seconds (None:
    nothing); for a process whose every call beats into one place (a pool build's worker processes)."""
    if hook is None:
        _SINK.hook = None
        return
    last = [float("-inf")]

    def throttled() -> None:
        now = time.monotonic()
        if now - last[0] >= every:
            last[0] = now
            hook()

    _SINK.hook = throttled


@contextlib.contextmanager
def beating(hook: Callable[[], None] | None, every: float = POLL_S) -> Iterator[None]:
    """:func:`beat` calls in this thread reach ``hook`` (throttled to one per ``every`` s) while the block runs."""
    prev = current_beat()
    set_beat(hook, every)
    try:
        yield
    finally:
        _SINK.hook = prev


class Compute(Protocol):
    remote: bool
    """True when the calls leave this process (they must pickle, and cannot call back into it)."""

    def map(
        self,
        fn: Callable[..., Any],
        calls: Sequence[tuple],
        poll: Callable[[], None] | None = None,
        beat: Callable[[], None] | None = None,
    ) -> list:
        """``[fn(*c) for c in calls]``, in order. ``poll`` is called about every POLL_S while remote calls run
        (a job's cancel check); what it raises cancels the calls still running and is raised here, and so does
        the first call that fails. ``beat`` is called (here, at most about once per POLL_S) when a call made
        progress: it called :func:`beat`, or it ended; a call that hangs never calls it."""
        ...

    def slots(self) -> int:
        """How many calls run at once (a Ray cluster's CPUs; 1 here)."""
        ...


class LocalCompute:
    """Each call in turn, in this process."""

    remote = False

    def map(
        self,
        fn: Callable[..., Any],
        calls: Sequence[tuple],
        poll: Callable[[], None] | None = None,
        beat: Callable[[], None] | None = None,
    ) -> list:
        # in-process calls report (and cancel) through their own hooks; their beats reach ``beat``, or with none
        # the hook this thread already has (a watched job's)
        with beating(beat) if beat is not None else contextlib.nullcontext():
            return [fn(*c) for c in calls]

    def slots(self) -> int:
        return 1

    def __repr__(self) -> str:
        return "LocalCompute()"


_INIT_LOCK = threading.Lock()
_REMOTE: dict[str, Any] = {}


_RUN_SOURCE = """
def curripo_run(root, fn_bytes, args_bytes, board=None, key=None):
    import sys
    if sys.path[:1] != [root]:
        sys.path.insert(0, root)
    import ray
    from ray import cloudpickle
    from curripo_core.compute import beating
    with beating(None if board is None else (lambda: board.beat.remote(key))):
        out = cloudpickle.loads(fn_bytes)(*cloudpickle.loads(args_bytes))
    return cloudpickle.dumps(out), ray.get_runtime_context().get_node_id()


class Board:
    # the beats of the Ray tasks of each running map (by its key), counted: no clocks of other nodes are read
    def __init__(self):
        self.beats = {}

    def beat(self, key):
        self.beats[key] = self.beats.get(key, 0) + 1

    def count(self, key):
        return self.beats.get(key, 0)

    def drop(self, key):
        self.beats.pop(key, None)
"""


def _make_run() -> Callable[..., tuple[Any, str]]:
    """What a Ray task runs: put the directory this process imported curripo_core from first on the worker's
    sys.path, then unpickle the call and run it; returns its result and the node it ran on. A Ray worker starts
    with the driver's working directory first on its path, so a driver run from one checkout with another on
    PYTHONPATH (the experiments run from code snapshots) had its tasks import the working directory's curripo_core
    (measured): hence the call travels as bytes, unpickled only once the path is right (its result goes back as
    bytes too), and this function is compiled outside any importable module so that Ray ships it by value
    (unpickling it imports nothing). On a node where that directory does not exist, the node's own installation
    is used."""
    return _task_namespace()["curripo_run"]


def _task_namespace() -> dict[str, Any]:
    """_RUN_SOURCE compiled: ``curripo_run`` and the ``Board`` actor's class that counts its tasks' beats (a
    class of no module, so that Ray ships it by value too)."""
    ns: dict[str, Any] = {"__name__": "__curripo_ray_task__"}
    exec(_RUN_SOURCE, ns)
    return ns


SOURCE_ROOT = str(Path(__file__).resolve().parents[1])
"""the directory this process imports curripo_core from (a checkout, a snapshot, or site-packages)."""


class RayCompute:
    """Each call as a Ray task of ``num_cpus`` CPUs (and ``resources``, e.g. a custom resource only some nodes
    have), all at once; ``map`` returns when every call has. Joins ``address`` (default: CURRIPO_RAY_ADDRESS)
    or, with none, starts a local Ray of ``local_cpus`` CPUs (default: this machine's) and an object store of
    ``object_store_bytes``, without the dashboard. Ray starts on the first map, not before (about 4 s here:
    docs/decisions.md). ``nodes`` lists the node id each call of the last map ran on. A Ray already started in
    this process (by another RayCompute, or a test's cluster) is used as it is, whatever this one's address."""

    remote = True

    def __init__(
        self,
        address: str | None = None,
        local_cpus: int | None = None,
        object_store_bytes: int = OBJECT_STORE_BYTES,
        num_cpus: float = 1,
        resources: dict[str, float] | None = None,
    ):
        self.address = address if address is not None else (os.environ.get(RAY_ADDRESS_ENV) or None)
        self.local_cpus = local_cpus
        self.object_store_bytes = int(object_store_bytes)
        self.num_cpus, self.resources = num_cpus, dict(resources or {})
        self.nodes: list[str] = []

    def __repr__(self) -> str:
        return f"RayCompute(address={self.address!r})"

    def start(self) -> None:
        """Join the cluster, or start the local Ray (once per process; a Ray already started here is used)."""
        import ray

        with _INIT_LOCK:
            if not ray.is_initialized():
                # ray.init sets SIGTERM to sys.exit (in the main thread): a process of ours that stops cleanly on
                # SIGTERM (a worker hands its job back) would then die mid-job; its own handler is put back
                own_sigterm = signal.getsignal(signal.SIGTERM)
                common: dict[str, Any] = {
                    "runtime_env": {"env_vars": dict(RAY_ENV)},
                    "log_to_driver": False,
                    "configure_logging": False,
                }
                try:
                    if self.address:
                        _check_reachable(self.address)
                        ray.init(address=self.address, **common)
                    else:
                        ray.init(
                            address="local",
                            num_cpus=self.local_cpus or os.cpu_count() or 1,
                            object_store_memory=self.object_store_bytes,
                            include_dashboard=False,
                            **common,
                        )
                finally:
                    if threading.current_thread() is threading.main_thread() and own_sigterm is not None:
                        signal.signal(signal.SIGTERM, own_sigterm)
            if "run" not in _REMOTE:
                _REMOTE["run"] = ray.remote(_make_run())

    def _board(self) -> Any:
        """This process's Board actor (no CPU of its own), made once per Ray session (a handle does not outlive
        ray.shutdown); None when it could not be made in that session, and a map then counts every poll as progress."""
        import ray

        # this driver's connection: its job and worker ids start again at 1 on a new local Ray (and a stale actor
        # handle aborts the process, inside Ray); an unnamed namespace is random per connection, a node id per start
        ctx = ray.get_runtime_context()
        session = (ctx.namespace, ctx.get_node_id(), ctx.get_job_id())
        with _INIT_LOCK:
            got = _REMOTE.get("board")
            if got is None or got[0] != session:
                try:
                    cls = ray.remote(num_cpus=0, max_restarts=-1)(_task_namespace()["Board"])
                    board = cls.remote()
                    # up before the first map reads it: an actor's process takes seconds to start on a busy
                    # machine, and a task shorter than that would have had no beat read at all
                    ray.get(board.count.remote(""), timeout=BOARD_START_S)
                    got = (session, board)
                except Exception:  # noqa: BLE001 (a board is for the stall watch only: its loss fails no job)
                    got = (session, None)  # not tried again in this session: each try may wait BOARD_START_S
                _REMOTE["board"] = got
            return got[1]

    def slots(self) -> int:
        import ray

        self.start()
        return max(1, int(ray.cluster_resources().get("CPU", 1) // self.num_cpus))

    def map(
        self,
        fn: Callable[..., Any],
        calls: Sequence[tuple],
        poll: Callable[[], None] | None = None,
        beat: Callable[[], None] | None = None,
    ) -> list:
        import ray

        if not calls:
            return []
        self.start()
        opts: dict[str, Any] = {"num_cpus": self.num_cpus, "max_retries": 0}
        if self.resources:
            opts["resources"] = self.resources
        remote = _REMOTE["run"].options(**opts)
        board = self._board() if beat is not None else None
        key = uuid.uuid4().hex
        beats = 0  # the tasks' beats the board had counted at the last poll
        unread = 0  # polls in a row at which the board did not answer
        refs: list = []
        pending: list = []
        got: dict = {}  # ref -> (result bytes, node), fetched once, as each call ends
        try:
            from ray import cloudpickle

            fn_ref = ray.put(cloudpickle.dumps(fn))  # pickled once for every call of this map
            for c in calls:
                refs.append(remote.remote(SOURCE_ROOT, fn_ref, cloudpickle.dumps(tuple(c)), board, key))
                pending.append(refs[-1])
            while pending:
                ready, pending = ray.wait(pending, num_returns=len(pending), timeout=POLL_S)
                got.update(zip(ready, ray.get(ready)))  # a call that failed raises here, before its siblings end
                if beat is not None:
                    now = _board_count(board, key)
                    unread = 0 if now is not None else unread + 1
                    if ready or (now is not None and now != beats) or board is None or unread >= BOARD_UNREAD_MAX:
                        beat()  # (with no board, or one long silent, every poll: the watch's loss fails no job)
                    beats = beats if now is None else now
                if pending and poll is not None:
                    poll()
        except BaseException:
            for r in pending:  # failed, cancelled or interrupted here: the calls still running stop there too
                ray.cancel(r, force=True)
            raise
        finally:
            if board is not None:
                board.drop.remote(key)
        self.nodes = [got[r][1] for r in refs]
        # (a result comes back as bytes: arrays unpickled from them are this process's own and writable, where
        # Ray's zero-copy arrays are read-only views of its object store, which torch warned about)
        return [cloudpickle.loads(got[r][0]) for r in refs]


BOARD_START_S = 60.0
"""how long the board actor may take to start (a process of its own); past it, maps count every poll as progress."""
BOARD_UNREAD_MAX = 60
"""polls in a row (about a minute) with no answer from the board after which every poll counts as progress."""


def _board_count(board: Any, key: str) -> int | None:
    """The beats ``board`` counted for map ``key``; None with no board, or one that did not answer within POLL_S
    (a slow answer is no beat, and no made-up one either)."""
    import ray

    if board is None:
        return None
    try:
        return int(ray.get(board.count.remote(key), timeout=POLL_S))
    except Exception:  # noqa: BLE001
        return None


CONNECT_S = 10.0
"""how long a cluster's address may take to accept a connection before RayCompute gives up on it."""


def _check_reachable(address: str, timeout: float = CONNECT_S) -> None:
    """ConnectionError, in words, when ``address`` ("host:port" or "ray://host:port") accepts no TCP connection
    within ``timeout``: ray.init on an address nobody answers waits on its own retries without end (measured: no
    answer after 2 minutes), which would leave a job running with nothing behind it. "auto" is Ray's to resolve."""
    import socket

    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        return  # "auto", "local" or a form Ray resolves itself
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout):
            pass
    except OSError as e:
        raise ConnectionError(
            f"no Ray cluster answers at {address} ({type(e).__name__}: {e}); check CURRIPO_RAY_ADDRESS, or unset it "
            "to run on a local Ray"
        ) from e


def default_compute(kind: str | None = None) -> Compute:
    """``kind`` ("local" or "ray"; default: CURRIPO_COMPUTE, else "ray" when CURRIPO_RAY_ADDRESS is set, else
    "local")."""
    kind = kind or os.environ.get(COMPUTE_ENV) or ("ray" if os.environ.get(RAY_ADDRESS_ENV) else "local")
    if kind == "local":
        return LocalCompute()
    if kind == "ray":
        return RayCompute()
    raise ValueError(f"compute must be 'local' or 'ray', not {kind!r}")


__all__ = [
    "COMPUTE_ENV",
    "OBJECT_STORE_BYTES",
    "RAY_ADDRESS_ENV",
    "RAY_ENV",
    "Compute",
    "LocalCompute",
    "RayCompute",
    "beat",
    "beating",
    "current_beat",
    "set_beat",
    "default_compute",
]
