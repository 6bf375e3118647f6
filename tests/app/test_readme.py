"""The README's example, as it stands, against a fresh `curripo serve` on the shipped paper pool: a newcomer
who pastes it gets a user, answers, a reward model, a small traversal, a served policy and its actions."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from conftest import free_port

README = Path(__file__).resolve().parents[2] / "README.md"
pytestmark = pytest.mark.slow


def readme_example() -> str:
    text = README.read_text()
    m = re.search(r"<!-- readme-example:[^>]*-->\n```bash\n(.*?)```", text, re.S)
    assert m, "README.md has no readme-example block"
    return m.group(1)


def test_the_readme_example_runs_as_written_against_a_fresh_service(tmp_path):
    block = readme_example()
    assert "API=http://127.0.0.1:8000" in block
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("CURRIPO_")}
    env["CURRIPO_PORT"] = str(port)
    env["PATH"] = f"{Path(sys.executable).parent}:{env.get('PATH', '')}"  # python3 as the README's user has it
    serve = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve"],
        cwd=tmp_path,  # the README's ./data
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 240
        while True:
            try:
                if b'"ready": true' in urllib.request.urlopen(f"http://127.0.0.1:{port}/health").read():
                    break
            except OSError:
                pass
            assert serve.poll() is None and time.monotonic() < deadline, "serve did not get ready"
            time.sleep(0.5)
        script = block.replace("API=http://127.0.0.1:8000", f"API=http://127.0.0.1:{port}")
        cmd = ["bash", "-euo", "pipefail", "-c", script]
        run = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    finally:
        serve.terminate()
        serve.wait(timeout=30)
    out = run.stdout
    assert run.returncode == 0, (out[-3000:], run.stderr[-3000:])
    assert out.count('"status":"succeeded"') >= 3  # the training job, the traversal job, the traversal
    assert '"label_count":1' in out and '"user_ids":[1]' in out  # ids as a fresh install gives them
    assert re.search(r'\{"action":\[(-?[0-9.e-]+,){5}-?[0-9.e-]+\]\}', out), out[-2000:]
    assert (tmp_path / "policy.safetensors").stat().st_size > 1000
