"""A plain `pip install` of the built wheel (no -e, no repository beside it) runs `curripo serve`:
migrations, pages and the shipped pools are package data."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from conftest import free_port

REPO = Path(__file__).resolve().parents[2]


def _get(url: str, timeout: float = 5.0) -> tuple[int, bytes]:
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.status, r.read()


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """The wheel, built from a clean copy of this tree's files (no build/ left by an earlier build can
    slip files in) and installed (no deps: they are this venv's) into a directory that only holds it."""
    import shutil

    tmp = tmp_path_factory.mktemp("wheel")
    if (REPO / ".git").exists():  # exactly the files git tracks: one a commit forgot fails here, as in CI
        listed = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True, timeout=60)
        for name in filter(None, listed.stdout.decode().split("\0")):
            if (REPO / name).is_file():
                (tmp / "src" / name).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(REPO / name, tmp / "src" / name)
    else:
        junk = (".venv", "build", "*.egg-info", "data", "runs", "__pycache__", ".mypy_cache", ".pytest_cache")
        shutil.copytree(REPO, tmp / "src", ignore=shutil.ignore_patterns(*junk))
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--quiet"]
    subprocess.run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp / "dist"), str(tmp / "src")],
        check=True,
        timeout=300,
        cwd=tmp,
    )
    (wheel,) = (tmp / "dist").glob("curripo-*.whl")
    subprocess.run(
        [*pip, "install", "--no-deps", "--no-index", "--target", str(tmp / "site"), str(wheel)],
        check=True,
        timeout=300,
        cwd=tmp,
    )
    return tmp / "site"


@pytest.mark.slow  # builds and installs the wheel in a fresh venv (~40 s)
def test_the_installed_wheel_serves_from_outside_the_repository(installed, tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("CURRIPO_")}
    env.update(PYTHONPATH=str(installed), CURRIPO_DATA_DIR=str(tmp_path / "data"), OMP_NUM_THREADS="1")
    where = subprocess.run(
        [
            sys.executable,
            "-c",
            "import app, curripo_core, curripo_client; print(app.__file__); print(curripo_core.__file__); "
            "print(curripo_client.__file__); import onnxruntime, ray",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert all(line.startswith(str(installed)) for line in where.stdout.split()), where.stdout  # not the repo's
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-c", "from app.cli import app; app()", "serve", "--port", str(port)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        base = f"http://127.0.0.1:{port}"
        deadline, health = time.monotonic() + 240, None
        while time.monotonic() < deadline:
            assert proc.poll() is None, proc.stdout.read() if proc.stdout else "serve exited"
            try:
                health = json.loads(_get(f"{base}/health")[1])
                if health.get("pool", {}).get("ready"):
                    break
            except OSError:
                pass
            time.sleep(0.5)
        assert health and health["pool"]["ready"], health  # the shipped pool, replayed from package data
        assert _get(f"{base}/label")[0] == 200 and b"<html" in _get(f"{base}/label")[1].lower()
        assert _get(f"{base}/dashboard")[0] == 200
        db = tmp_path / "data" / "curripo.db"
        assert db.exists()  # migrated from the wheel's scripts
        # nobody but the service's user reads its database, tokens or artifacts (umask 077)
        for p in (db, tmp_path / "data" / "admin_token", *(tmp_path / "data").rglob("*")):
            assert p.stat().st_mode & 0o077 == 0, (p, oct(p.stat().st_mode))
        assert (tmp_path / "data").stat().st_mode & 0o077 == 0
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_the_dockerfile_copies_every_package_the_pyproject_ships():
    """The image installs with `pip install .` from what the Dockerfile copies: a package the pyproject ships but
    the Dockerfile leaves out would be missing from the image (curripo_client was, until 2026-12-22)."""
    import tomllib

    include = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    packages = {pattern.rstrip("*") for pattern in include}
    copied = {
        line.split()[1]
        for line in (REPO / "Dockerfile").read_text().splitlines()
        if line.startswith("COPY ") and len(line.split()) == 3
    }
    assert packages and packages <= copied, f"the Dockerfile does not copy {sorted(packages - copied)}"
    assert all((REPO / p).is_dir() for p in packages)
