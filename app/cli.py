"""The ``curripo`` command: the core's commands (pool, bank, bench, run, report, demo) plus the
service's: ``serve`` (API + one worker), ``worker`` (more workers), ``simulate`` (scripted users over HTTP)."""

from __future__ import annotations

import logging
import signal
import subprocess
import sys
import threading

import typer

from curripo_core.cli import app

__all__ = ["app"]


@app.command("serve")
def serve(host: str = typer.Option(None, help="bind address (default CURRIPO_HOST, 127.0.0.1)"),
          port: int = typer.Option(None, help="port (default CURRIPO_PORT, 8000)"),
          workers: int = typer.Option(1, help="worker processes started beside the API (0: none)")):  # fmt: skip
    """Start the API (uvicorn) and its worker process(es); migrations run first."""
    import uvicorn

    from .main import create_app
    from .settings import get_settings

    st = get_settings()
    api = create_app(st)
    if api.state.admin_token_created:
        typer.echo(f"admin token (shown once; also in {st.data_dir / 'admin_token'}, mode 0600): "
                   f"{api.state.admin_token}", err=True)  # fmt: skip
    procs = [subprocess.Popen([sys.executable, "-m", "app.cli", "worker"]) for _ in range(max(workers, 0))]
    api.state.worker_proc_status = lambda: ("running" if procs and all(p.poll() is None for p in procs)
                                            else ("none" if not procs else "exited"))  # fmt: skip
    try:
        uvicorn.run(api, host=host or st.host, port=port or st.port, log_level="warning", access_log=False)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


@app.command("worker")
def worker(once: bool = typer.Option(False, help="exit when the queue is empty")):
    """Claim and run jobs (pool build, reward-model training, traversals) until stopped."""
    from .db import make_engine, upgrade
    from .executors import Executors
    from .jobs import work_loop
    from .pool_state import PoolState
    from .settings import get_settings

    logging.basicConfig(level=logging.INFO, format="%(asctime)s worker %(message)s")
    st = get_settings()
    upgrade(st.db_url)
    engine = make_engine(st.db_url)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    work_loop(engine, Executors(st, engine, PoolState(st)).table(), stop=stop, once=once)


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
