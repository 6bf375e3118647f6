"""What a newcomer sees on the console when they run `curripo serve`: where the service listens, where the
dashboard, the docs and the label links are, whether the pool is ready, and each job's end; none of the
libraries' chatter (Alembic's INFO lines, viser's banner). The capture goes to test-output/console.txt
(`make screenshots` copies it into docs/)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest
from conftest import free_port

OUT = Path(__file__).resolve().parents[2] / "test-output"


class NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args, **kwargs):
        return None


@pytest.mark.slow  # a real serve process through a training and a traversal, ~30 s
def test_serve_says_where_it_listens_when_the_pool_is_ready_and_each_jobs_end_and_nothing_else(tmp_path):
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("CURRIPO_")}
    env.update(CURRIPO_DATA_DIR=str(tmp_path / "data"), CURRIPO_POOL_PROFILE="tiny", CURRIPO_PORT=str(port))
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    lines: list[str] = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 240
        while not any("behaviour pool ready" in x for x in lines):  # the tiny pool is built by the worker
            assert proc.poll() is None and time.monotonic() < deadline, "\n".join(lines)
            time.sleep(0.2)
        opener = urllib.request.build_opener(NoRedirect)
        try:
            opener.open(f"http://127.0.0.1:{port}/")
            raise AssertionError("GET / answered without sending people on")
        except urllib.error.HTTPError as e:  # the redirect itself, not followed
            assert e.code == 307 and e.headers["location"] == "/dashboard"
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        reader.join(10)
    OUT.mkdir(exist_ok=True)
    (OUT / "console.txt").write_text("$ curripo serve\n" + "\n".join(lines) + "\n")
    text = "\n".join(lines)
    assert lines[0].startswith("admin token (shown once; also in ")
    assert f"curripo listening on http://localhost:{port}" in text
    assert f"http://localhost:{port}/dashboard" in text and f"http://localhost:{port}/docs" in text
    assert "label-link" in text and "being built by the worker" in text  # the tiny pool was not there yet
    assert "job 1 started" in text and "job 1 (pool_build) succeeded in" in text
    for chatter in ("setup plugin", "Context impl", "non-transactional DDL", "viser", "Uvicorn running"):
        assert chatter not in text, chatter
