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


@pytest.mark.parametrize(
    "env, token_file, says",
    [
        ({"CURRIPO_ADMIN_TOKEN": "secret-token-123\r"}, None, "CURRIPO_ADMIN_TOKEN: Value error, the admin token must"),
        ({"CURRIPO_PORT": "0"}, None, "CURRIPO_PORT: Input should be greater than or equal to 1"),
        ({}, "\n", "holds no usable admin token"),
    ],
)
def test_serve_refuses_settings_it_cannot_use_in_one_line_without_echoing_them_and_starts_nothing(
    tmp_path, env, token_file, says
):
    """A token with an env file's CR was accepted and then matched no request (the admin locked out, every call
    401), and an empty admin_token file gave the token ""; a bad setting answered with a traceback that printed
    the token. Now each exits 2 saying which setting and why, and serves nothing."""
    data = tmp_path / "data"
    if token_file is not None:
        data.mkdir()
        (data / "admin_token").write_text(token_file)
    base = {k: v for k, v in os.environ.items() if not k.startswith("CURRIPO_")}
    base.update(CURRIPO_DATA_DIR=str(data), CURRIPO_POOL_PROFILE="tiny", CURRIPO_PORT=str(free_port()))
    r = subprocess.run(
        [sys.executable, "-m", "app.cli", "serve"], env={**base, **env}, capture_output=True, text=True, timeout=120
    )
    out = r.stdout + r.stderr
    assert r.returncode == 2 and says in out, out
    assert "Traceback" not in out and "secret-token-123" not in out
    assert not (data / "curripo.db").exists()  # nothing migrated, nothing served


@pytest.mark.parametrize("args", [["--port", "70000"], ["--port", "0"], ["--workers", "1000"], ["--workers", "-1"]])
def test_serve_options_out_of_range_are_refused_before_anything_starts(args):
    """--port 70000 bound port 4464 (70000 modulo 65536) while the console said 70000, --port 0 meant 8000, and
    --workers had no ceiling (a thousand processes, each importing torch)."""
    from typer.testing import CliRunner

    from app.cli import build_cli

    r = CliRunner().invoke(build_cli(), ["serve", *args])
    assert r.exit_code == 2 and args[0] in r.output, r.output


def test_an_admin_token_no_header_can_carry_is_refused_as_a_setting(tmp_path):
    from pydantic import ValidationError

    from app.settings import Settings

    for bad in ("pässwort-1234", "has a space in it", "secret-token-123\n", "short"):
        with pytest.raises(ValidationError, match="8-512 visible ASCII characters"):
            Settings(admin_token=bad, data_dir=tmp_path)
    assert Settings(admin_token="A-good_token.123~", data_dir=tmp_path).ensure_admin_token() == (
        "A-good_token.123~",
        False,
    )
