"""The `curripo` command end to end: real processes, real pools, JSON on stdout, errors with exit 2."""

import json
import os
import subprocess
import sys

import pytest

CLI = [sys.executable, "-m", "curripo_core.cli"]


def run(args, data_dir, check=True):
    env = dict(os.environ, CURRIPO_DATA_DIR=str(data_dir))
    p = subprocess.run(CLI + args, capture_output=True, text=True, env=env, timeout=300)
    if check:
        assert p.returncode == 0, p.stderr
    return p


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cli-data")


def test_pool_build_json(data_dir):
    p = run(["pool", "build", "--task", "h-1d", "--profile", "tiny", "--json"], data_dir)
    out = json.loads(p.stdout)  # exactly one JSON object on stdout
    assert set(out) >= {"task", "profile", "segments", "velocity", "seconds", "path"}
    assert out["task"] == "h-1d" and out["profile"] == "tiny" and out["segments"] > 0
    assert out["velocity"]["min"] <= out["velocity"]["median"] <= out["velocity"]["max"]
    assert os.path.exists(out["path"]) and out["path"].startswith(str(data_dir))
    assert "%" in p.stderr  # progress went to stderr


def test_bank_fit_json(data_dir):
    p = run(["bank", "fit", "--task", "hc-1d", "--users", "3", "--feedback", "noisy", "--seed", "1",
             "--profile", "tiny", "--pairs", "200", "--max-steps", "200", "--json"], data_dir)
    out = json.loads(p.stdout)
    assert out["users"] == 3 and len(out["accuracy"]) == 3
    assert all(0.0 <= a <= 1.0 for a in out["accuracy"])
    assert out["below_90"] == sum(1 for a in out["accuracy"] if a < 0.9)
    assert out["seconds"] > 0 and os.path.exists(out["path"])


def test_bench_ppo_json_with_sb3_peer(data_dir):
    p = run(["bench", "ppo", "--task", "hc-1d", "--steps", "4096", "--seeds", "1", "--json"], data_dir)
    out = json.loads(p.stdout)
    for k in ("ours_sps", "sb3_sps", "ratio", "physics_limit_sps", "ours_metric", "sb3_metric"):
        assert out[k] is not None, k
    assert out["ratio"] == pytest.approx(out["ours_sps"] / out["sb3_sps"], rel=0.01)
    assert "mean_velocity" in out["ours_metric"] and "mean_velocity" in out["sb3_metric"]


@pytest.mark.parametrize(
    "args,needle",
    [
        (["pool", "build", "--task", "ant-1d"], "unknown task"),
        (["pool", "build", "--profile", "huge"], "unknown pool profile"),
        (["bank", "fit", "--feedback", "psychic", "--profile", "tiny"], "unknown feedback"),
        (["bank", "fit", "--users", "0"], "--users"),
        (["bank", "fit", "--pairs", "-3"], "--pairs"),
        (["bench", "ppo", "--seeds", "0"], "--seeds"),
    ],
)
def test_bad_input_is_a_clear_error(data_dir, args, needle):
    p = run(args, data_dir, check=False)
    assert p.returncode == 2
    assert needle in p.stderr
    assert p.stdout == ""
