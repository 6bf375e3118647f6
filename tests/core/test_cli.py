"""The `curripo` command end to end: real processes, real pools, JSON on stdout, errors with exit 2."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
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
    cov = out["coverage"]  # per-bin counts of policy segments, Hopper's 0.25 m/s bins over [0, 2.5)
    assert cov["bins"][0] == "0-0.25" and len(cov["counts"]) == 10
    assert cov["below"] + sum(cov["counts"]) + cov["above"] == cov["total"] == out["policy_segments"]


@pytest.mark.slow  # a bank fit through the CLI (~25 s)
def test_bank_fit_json(data_dir):
    p = run(
        [
            "bank",
            "fit",
            "--task",
            "hc-1d",
            "--users",
            "3",
            "--feedback",
            "noisy",
            "--seed",
            "1",
            "--profile",
            "tiny",
            "--pairs",
            "200",
            "--max-steps",
            "200",
            "--json",
        ],
        data_dir,
    )
    out = json.loads(p.stdout)
    assert out["users"] == 3 and len(out["accuracy"]) == 3
    assert all(0.0 <= a <= 1.0 for a in out["accuracy"])
    assert out["below_90"] == sum(1 for a in out["accuracy"] if a < 0.9)
    assert out["seconds"] > 0 and os.path.exists(out["path"])


@pytest.mark.slow  # SB3 beside our PPO (~25 s)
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
        (["pool", "build", "--profile", "tiny", "--compute", "spark"], "compute must be 'local' or 'ray'"),
    ],
)
def test_bad_input_is_a_clear_error(data_dir, args, needle):
    p = run(args, data_dir, check=False)
    assert p.returncode == 2
    assert needle in p.stderr
    assert p.stdout == ""


RESULT_KEYS = {
    "config",
    "method",
    "task",
    "users",
    "feedback",
    "seed",
    "W_util",
    "W_nash",
    "W_egal",
    "per_user",
    "env_steps",
    "wall_time_s",
}


@pytest.mark.slow  # two experiment runs and a report (~30 s)
def test_run_curripo_and_rm_then_report(data_dir, tmp_path):
    out = tmp_path / "runs"
    p = run(
        [
            "run",
            "--task",
            "hc-1d",
            "--users",
            "3",
            "--method",
            "curripo",
            "--profile",
            "tiny",
            "--out",
            str(out),
            "--set",
            "c_lo=0.0",
            "--json",
        ],
        data_dir,
    )
    res = json.loads(p.stdout)
    assert set(res) >= RESULT_KEYS | {"wake", "stop_reason"}
    assert res["method"] == "curripo" and res["stop_reason"] == "budget" and res["config"]["traversal"]["c_lo"] == 0.0
    assert len(res["per_user"]) == 3 and all(set(u) >= {"target", "G"} for u in res["per_user"])
    assert res["wake"][0]["parent"] is None and all(w["parent"] < w["checkpoint"] for w in res["wake"][1:])
    assert {w["checkpoint"] for w in res["wake"]} >= {u["checkpoint"] for u in res["per_user"]}
    assert res["env_steps"] >= res["config"]["traversal"]["budget_steps"]
    on_disk = json.loads((out / "hc-1d-n3-oracle-curripo-s0-tiny.json").read_text())
    assert on_disk["W_util"] == res["W_util"]
    agr = res["agreement"]  # policy-level agreement over the wake's checkpoints
    assert len(agr["per_user"]) == 3 and agr["checkpoints"] == len(res["wake"])
    assert len(agr["serve_regret"]) == 3 and all(r >= 0 for r in agr["serve_regret"])
    # the same out and name with another bank would resume this run's checkpoints: refused
    clash = run(
        [
            "run",
            "--task",
            "hc-1d",
            "--users",
            "3",
            "--profile",
            "tiny",
            "--out",
            str(out),
            "--set",
            "c_lo=0.0",
            "--bank",
            "stop=target",
        ],
        data_dir,
        check=False,
    )
    assert clash.returncode == 2 and "another setting" in clash.stderr
    # the same command again resumes the finished traversal: same wake, nothing retrained
    again = json.loads(
        run(
            [
                "run",
                "--task",
                "hc-1d",
                "--users",
                "3",
                "--profile",
                "tiny",
                "--out",
                str(out),
                "--set",
                "c_lo=0.0",
                "--json",
            ],
            data_dir,
        ).stdout
    )
    assert again["wake"] == res["wake"]
    rm = json.loads(
        run(
            [
                "run",
                "--task",
                "hc-1d",
                "--users",
                "3",
                "--method",
                "rm",
                "--profile",
                "tiny",
                "--out",
                str(out),
                "--json",
            ],
            data_dir,
        ).stdout
    )
    assert set(rm) >= RESULT_KEYS and "served_from_pool" in rm and "wake" not in rm
    assert rm["env_steps"] == 3 * 2048
    rep = json.loads(run(["report", str(out), "--json"], data_dir).stdout)
    text = (out / "report.md").read_text()
    assert rep["runs"] == 2 and "CurriPO" in text and "RM" in text and "W_nash" in text
    assert all(os.path.getsize(f) > 1000 for f in rep["figures"]) and len(rep["figures"]) == 2


@pytest.mark.parametrize(
    "args, msg",
    [
        (["--method", "dpo"], "unknown method"),
        (["--feedback", "loud"], "unknown feedback"),
        (["--profile", "huge"], "unknown profile"),
        (["--set", "c_low=0.5"], "unknown traversal field"),
        (["--set", "c_lo"], "field=value"),
        (["--method", "rm", "--set", "q=1"], "traversal methods only"),
        (["--set", "q=-1"], "q must be"),
        (["--method", "random-order"], "run --method curripo first"),
        (["--bank", "widht=3"], "unknown BankConfig field"),
        (["--bank", "stop=early"], "stop must be"),
        (["--bank", "ensemble=0"], "ensemble must be in"),
        (["--set", "start_rule=fastest"], "start_rule must be one of best, race"),
        (["--set", "lcb_kappa=-1"], "lcb_kappa must be in"),
        (["--follow", "select=loudest"], "select must be one of uniform, disagreement"),
        (["--follow", "pairs_per_stage=0"], "pairs_per_stage must be in"),
        (["--follow", "spread=1"], "unknown FollowConfig field"),
        (["--method", "random-order", "--follow", "pairs_per_stage=8"], "not random-order"),
        (["--method", "vpl", "--follow", "pairs_per_stage=8"], "not vpl"),
        (["--method", "vpl", "--bank", "ensemble=3"], "vpl learns from the users' labels itself"),
        (["--method", "vpl", "--set", "q=1"], "traversal methods only"),
        (["--method", "cpl", "--bank", "ensemble=2"], "cpl learns from the users' labels itself"),
        (["--method", "cpl", "--follow", "pairs_per_stage=8"], "not cpl"),
        (["--method", "ipl", "--bank", "ensemble=2"], "ipl learns from the users' labels itself"),
        (["--compute", "spark"], "compute must be 'local' or 'ray'"),
    ],
)
def test_run_rejects_bad_arguments(data_dir, tmp_path, args, msg):
    p = run(
        ["run", "--task", "hc-1d", "--users", "3", "--profile", "tiny", "--out", str(tmp_path)] + args,
        data_dir,
        check=False,
    )
    assert p.returncode == 2 and msg in p.stderr
    assert not list(tmp_path.iterdir())  # nothing written


@pytest.mark.parametrize(
    "args, msg",
    [
        (["transfer", "--variants", "paper,bogus"], "unknown variant"),
        (["transfer", "--targets", "1,x"], "could not convert"),
        (["transfer", "--targets", "1,99"], "in [0, 20] m/s"),
        (["transfer", "--eval-episodes", "0"], "eval_episodes"),
        (["transfer", "--stage-steps", "10"], "stage_steps"),
        (["bench", "ppo", "--users", "999"], "--users must be in [1, 256]"),
        (["bench", "methods", "--users", "0"], "--users must be in [1, 256]"),
        (["bench", "methods", "--updates", "0"], "--updates in [1, 100000]"),
    ],
)
def test_transfer_and_batched_bench_refuse_bad_arguments_and_write_nothing(data_dir, tmp_path, args, msg):
    out = tmp_path / "t"
    extra = ["--out", str(out)] if args[0] == "transfer" else []
    p = run(args + extra, data_dir, check=False)
    assert p.returncode == 2 and msg in p.stderr, p.stderr
    assert not out.exists()


def test_report_of_an_empty_directory_fails(data_dir, tmp_path):
    p = run(["report", str(tmp_path)], data_dir, check=False)
    assert p.returncode == 2 and "no results JSON" in p.stderr


def test_curriculum_of_follows_parents():
    from curripo_core.methods.random_order import curriculum_of

    wake = [
        {"parent": None, "user": None},
        {"parent": 0, "user": 4},
        {"parent": 1, "user": 2},
        {"parent": 0, "user": 7},
        {"parent": 2, "user": 9},
    ]
    assert curriculum_of(wake, 4) == [4, 2, 9]
    assert curriculum_of(wake, 3) == [7]
    assert curriculum_of(wake, 0) == []


@pytest.mark.slow  # a killed RM run and its resume (~30 s)
def test_rm_killed_while_saving_its_batch_resumes_to_the_unbroken_result(data_dir, tmp_path):
    """A kill after the first user of a batch is saved leaves the batch's state: the rerun finishes
    that batch (saving only the others) and gives what an unbroken run gives."""
    from curripo_core.experiments import run_setting

    def killing_log(msg: str) -> None:
        if msg.startswith("user 0 "):
            raise KeyboardInterrupt("killed after the first user's policy was saved")

    kwargs = dict(task="hc-1d", users=3, feedback="oracle", method="rm", seed=0, profile="tiny", data_dir=data_dir)
    with pytest.raises(KeyboardInterrupt):
        run_setting(**kwargs, out=tmp_path / "killed", log=killing_log)
    work = tmp_path / "killed" / "hc-1d-n3-oracle-rm-s0-tiny"
    assert (work / "user_000.safetensors").exists() and not (work / "user_001.safetensors").exists()
    assert json.loads((work / "batch_000" / "users.json").read_text()) == [0, 1, 2]
    resumed = run_setting(**kwargs, out=tmp_path / "killed", log=lambda m: None)
    unbroken = run_setting(**kwargs, out=tmp_path / "unbroken", log=lambda m: None)
    assert [u["G"] for u in resumed["per_user"]] == [u["G"] for u in unbroken["per_user"]]
    assert not (work / "batch_000").exists()


@pytest.mark.slow  # a run and a resumed one (~10 s)
def test_a_policy_measured_alone_gets_the_numbers_it_gets_measured_with_the_others(data_dir, tmp_path):
    """Each policy's measured row (its competence under the bank, every user's G under it) is written once and
    read back by a resumed run; a row measured alone (the others read back) equals the one measured beside
    them, so a run that resumes, or finishes in another session, reports the same numbers."""
    from curripo_core.experiments import run_setting

    kwargs = dict(task="hc-1d", users=3, feedback="oracle", method="rm", seed=0, profile="tiny", data_dir=data_dir)
    together = run_setting(**kwargs, out=tmp_path, log=lambda m: None)
    work = tmp_path / "hc-1d-n3-oracle-rm-s0-tiny"
    (work / "measured" / "row_0001.json").unlink()
    (tmp_path / "hc-1d-n3-oracle-rm-s0-tiny.json").unlink()
    alone = run_setting(**kwargs, out=tmp_path, log=lambda m: None)
    assert sorted(p.name for p in (work / "measured").iterdir()) == [f"row_000{i}.json" for i in range(3)]
    assert alone["G_nodes"] == together["G_nodes"] and alone["comp"] == together["comp"]
    assert alone["served_from_pool"] == together["served_from_pool"]


@pytest.mark.slow  # two runs and a report (~40 s)
def test_vpl_killed_after_its_fit_resumes_from_the_saved_fit_to_the_unbroken_result(data_dir, tmp_path):
    """--method vpl (one latent model, then RM's per-user PPO on each user's conditioned reward): the fit is saved
    in the run's directory, a kill after it reuses it (no second fit) and gives what an unbroken run gives; the
    report shows the method under its paper name."""
    from curripo_core.experiments import run_setting

    method, label, env_steps = "vpl", "VPL", 3 * 2048

    def killing_log(msg: str) -> None:
        if msg.startswith(f"{label}: held-out accuracy"):
            raise KeyboardInterrupt(f"killed after the {label} fit was saved")

    kwargs = dict(task="hc-1d", users=3, feedback="oracle", method=method, seed=0, profile="tiny", data_dir=data_dir)
    with pytest.raises(KeyboardInterrupt):
        run_setting(**kwargs, out=tmp_path / "killed", log=killing_log)
    work = tmp_path / "killed" / f"hc-1d-n3-oracle-{method}-s0-tiny"
    assert (work / f"{method}.safetensors").exists() and not list(work.glob("user_*.safetensors"))
    logs: list[str] = []
    resumed = run_setting(**kwargs, out=tmp_path / "killed", log=logs.append)
    fitting = [m for m in logs if m.startswith(f"{label}: ") and "held-out" not in m]
    assert not fitting, fitting  # the saved fit, not a second one
    unbroken = run_setting(**kwargs, out=tmp_path / "unbroken", log=lambda m: None)
    assert set(resumed) >= RESULT_KEYS | {"served_from_pool", method} and resumed["env_steps"] == env_steps
    assert resumed[method]["held_out_accuracy"] == unbroken[method]["held_out_accuracy"]
    assert resumed.get("vpl", {}).get("latents") == unbroken.get("vpl", {}).get("latents")
    assert [u["G"] for u in resumed["per_user"]] == [u["G"] for u in unbroken["per_user"]]
    assert resumed["served_from_pool"] == unbroken["served_from_pool"]
    rep = json.loads(run(["report", str(tmp_path / "unbroken"), "--json"], data_dir).stdout)
    assert rep["runs"] == 1 and f"| {label} |" in (tmp_path / "unbroken" / "report.md").read_text()


@pytest.mark.slow  # three runs of each method, a carry and a report (~60 s each)
@pytest.mark.parametrize("method, label", [("cpl", "CPL"), ("ipl", "IPL")])
def test_an_offline_method_resumes_by_user_and_its_carried_users_finish_it_in_another_session(
    data_dir, tmp_path, method, label
):
    """--method cpl / ipl fit and measure one user at a time. Killed after user 1's fit was saved (not yet
    measured), the run resumes without touching user 0's measured row or fitting user 1 again; and with only
    scripts/carry.py's units of the killed run (a later session: runs/ gone), a fresh directory fits and
    measures only users 1 and 2. Both give what an unbroken run gives; the carried run counts the carried
    users' seconds in its wall time."""
    from curripo_core.experiments import run_setting

    def killing_log(msg: str) -> None:
        if msg.startswith(f"{label} user 1: held-out accuracy"):
            raise KeyboardInterrupt(f"killed after user 1's {label} fit was saved")

    def carry(what: str, runs, to) -> str:
        argv = [
            sys.executable,
            str(Path(__file__).parents[2] / "scripts" / "carry.py"),
            what,
            "--runs",
            str(runs),
            "--carry",
            str(to),
        ]
        return subprocess.run(argv, capture_output=True, text=True, check=True).stdout

    name = f"hc-1d-n3-oracle-{method}-s0-tiny"
    kwargs = dict(task="hc-1d", users=3, feedback="oracle", method=method, seed=0, profile="tiny", data_dir=data_dir)
    with pytest.raises(KeyboardInterrupt):
        run_setting(**kwargs, out=tmp_path / "runs" / "q", log=killing_log)
    work = tmp_path / "runs" / "q" / name
    row0, fit1 = work / "measured" / "row_0000.json", work / f"{method}_user_001.safetensors"
    assert row0.exists() and fit1.exists() and not (work / "measured" / "row_0001.json").exists()
    saved = carry("save", tmp_path / "runs", tmp_path / "carry")
    assert f"q/{name}: {1 + (method == 'cpl')} unit(s) carried" in saved  # (and CPL's clone)
    carried = sorted(str(p.relative_to(tmp_path / "carry" / "q" / name)) for p in (tmp_path / "carry").rglob("*.*"))
    assert carried == sorted(["setting.json", "measured/row_0000.json"] + (["cpl_bc.safetensors"] * (method == "cpl")))
    stamps = {p: p.stat().st_mtime_ns for p in (row0, fit1)}
    resumed = run_setting(**kwargs, out=tmp_path / "runs" / "q", log=lambda m: None)
    assert {p: p.stat().st_mtime_ns for p in (row0, fit1)} == stamps  # neither measured nor fitted again

    carry("restore", tmp_path / "next", tmp_path / "carry")
    logs: list[str] = []
    later = run_setting(**kwargs, out=tmp_path / "next" / "q", log=logs.append)
    assert not [m for m in logs if m.startswith(f"{label} user 0") or "behaviour-cloning updates" in m], logs
    assert [m for m in logs if m.startswith(f"{label} user 1: held-out")]  # fitted again: its fit was not carried
    assert later["wall_time_earlier_s"] > 0 and resumed["wall_time_earlier_s"] > 0  # user 0's, read back
    for got in (resumed, later):  # every fit's seconds are in the wall time, the carried ones' too
        assert got["wall_time_s"] >= got[method]["fit_time_s"] > 0

    unbroken = run_setting(**kwargs, out=tmp_path / "unbroken", log=lambda m: None)
    assert set(unbroken) >= RESULT_KEYS | {"served_from_pool", method} and unbroken["env_steps"] == 0
    for got in (resumed, later):
        assert got[method]["held_out_accuracy"] == unbroken[method]["held_out_accuracy"]
        assert [u["G"] for u in got["per_user"]] == [u["G"] for u in unbroken["per_user"]]
        assert got["served_from_pool"] == unbroken["served_from_pool"]
        assert got["comp"] == unbroken["comp"] and got["G_nodes"] == unbroken["G_nodes"]
    after = carry("save", tmp_path / "next", tmp_path / "carry")
    assert "finished, its carried units removed" in after and not (tmp_path / "carry" / "q" / name).exists()
    rep = json.loads(run(["report", str(tmp_path / "unbroken"), "--json"], data_dir).stdout)
    assert rep["runs"] == 1 and f"| {label} |" in (tmp_path / "unbroken" / "report.md").read_text()


@pytest.mark.parametrize(
    "method, where",
    [
        pytest.param("cpl", ("config", "held_out"), marks=pytest.mark.slow),  # CPL's two phases: ~20-40 s
        ("vpl", ("config", "vpl", "held_out")),
    ],
)
def test_a_method_that_learns_from_the_labels_holds_out_the_banks_pairs(data_dir, tmp_path, method, where):
    """--bank held_out=0.3: the bank holds out 30 % of each user's pairs, and VPL / CPL hold out the same ones
    (the same fraction, seed and reward_bank.held_out_mask), so every method trains on the same labels."""
    from curripo_core.experiments import run_setting

    res = run_setting(
        task="hc-1d", users=3, feedback="oracle", method=method, profile="tiny", data_dir=data_dir, out=tmp_path,
        log=lambda m: None, bank={"held_out": 0.3},
    )  # fmt: skip
    got = res
    for k in where:
        got = got[k]
    assert got == 0.3 and res["config"]["bank"]["held_out"] == 0.3


def test_a_run_with_an_ensemble_bank_reads_each_user_through_its_members_bound(data_dir, tmp_path):
    """--bank ensemble=2: a bank of 2 models per user; the traversal covers the 3 users (not 6) and its
    competences are the members' lower bound."""
    from curripo_core.experiments import run_setting
    from curripo_core.reward_bank import load_bank

    over = {"c_lo": 0.0, "c_stop": 1.0, "lcb_kappa": 1.0}
    res = run_setting(
        task="hc-1d", users=3, feedback="oracle", method="curripo", profile="tiny", data_dir=data_dir,
        out=tmp_path, log=lambda m: None, overrides=over, bank={"ensemble": 2},
    )  # fmt: skip
    bank, stats, _ = load_bank(res["bank"]["path"])
    assert bank.n_users == 6 and len(res["bank"]["accuracy"]) == 6 and res["config"]["bank"]["ensemble"] == 2
    assert len(res["per_user"]) == 3 and len(res["coverage"]) == 3
    comp = np.array(res["comp"])
    assert comp.shape == (len(res["wake"]), 3) and ((comp >= 0) & (comp <= 1)).all()
    assert res["stop_reason"] == "budget" and len(res["wake"]) >= 3


@pytest.mark.slow  # three tiny runs with refits: ~15 s
def test_a_following_traversal_killed_after_a_refit_resumes_with_the_same_bank(data_dir, tmp_path):
    """--follow: after each stage every user labels pairs of the new checkpoint's probe segments and the
    bank is refitted; killed as stage 2 starts (stage 1's refit saved), the resumed run ends as an unbroken
    one: the same wake, comp table, labels and refit history."""
    from curripo_core.experiments import run_setting

    def killing_log(msg: str) -> None:
        if msg.startswith("stage 2:"):
            raise KeyboardInterrupt("killed after stage 1's refit")

    kwargs = dict(
        task="hc-1d", users=3, feedback="noisy", method="curripo", profile="tiny", data_dir=data_dir,
        overrides={"c_lo": 0.0, "c_stop": 1.0, "start_rule": "race"},
        follow={"pairs_per_stage": 20, "refit_max_steps": 50},
    )  # fmt: skip
    with pytest.raises(KeyboardInterrupt):
        run_setting(**kwargs, out=tmp_path / "killed", log=killing_log)
    work = tmp_path / "killed" / "hc-1d-n3-noisy-curripo-s0-tiny"
    state = json.loads((work / "state.json").read_text())["state"]
    assert state["bank_version"] == 1 and (work / "bank_0001.safetensors").exists()
    resumed = run_setting(**kwargs, out=tmp_path / "killed", log=lambda m: None)
    unbroken = run_setting(**kwargs, out=tmp_path / "unbroken", log=lambda m: None)

    def timeless(rows: list[dict]) -> list[dict]:
        return [{k: v for k, v in r.items() if k not in ("seconds", "wall_time_s")} for r in rows]

    assert timeless(resumed["wake"]) == timeless(unbroken["wake"]) and resumed["comp"] == unbroken["comp"]
    strip = timeless(unbroken["follow"]["history"])
    assert timeless(resumed["follow"]["history"]) == strip
    stages = unbroken["stages"]
    assert [h["stage"] for h in strip] == list(range(1, stages + 1))
    assert unbroken["labels_per_user"] == 300 + 20 * stages  # the tiny profile's 300 pool pairs, then 20 a stage
    # what each stage's users were asked about is the kept checkpoint's own probe, whichever racer won
    from curripo_core.policy import load_checkpoint
    from curripo_core.pool import build_pool
    from curripo_core.traversal import probe_rollout

    pool = build_pool("hc-1d", "tiny", data_dir)
    udir = tmp_path / "unbroken" / "hc-1d-n3-noisy-curripo-s0-tiny"
    assert any(w["race"] for w in unbroken["wake"])
    for w in unbroken["wake"][1:]:
        pol, _ = load_checkpoint(udir / f"ckpt_{w['checkpoint']:04d}.safetensors")
        seg, _ = probe_rollout(pool.task, pol, 2, 100, 0 * 7919 + w["checkpoint"], pool.segments.length)
        with np.load(udir / "probes" / f"probe_{w['checkpoint']:04d}.npz") as z:
            assert np.array_equal(z["obs"], seg.obs), w


@pytest.mark.slow  # three tiny runs with refits: ~15 s
def test_rm_with_the_following_bank_asks_a_traversals_labels_in_rounds_and_resumes_at_its_last_round(
    data_dir, tmp_path
):
    """--method rm --follow: each user's PPO in rm_rounds rounds, each user asked about its own policy after
    each; as many labels as a traversal of the profile's budget would ask (tiny: 3 stages x 20 = 60, so 30 a
    round in 2 rounds); killed after round 1, the resumed run ends as an unbroken one."""
    from curripo_core.experiments import run_setting

    def killing_log(msg: str) -> None:
        if msg.startswith("round 1/2"):
            raise KeyboardInterrupt("killed after round 1")

    kwargs = dict(
        task="hc-1d", users=3, feedback="oracle", method="rm", profile="tiny", data_dir=data_dir,
        follow={"pairs_per_stage": 20, "refit_max_steps": 50, "rm_rounds": 2},
    )  # fmt: skip
    with pytest.raises(KeyboardInterrupt):
        run_setting(**kwargs, out=tmp_path / "killed", log=killing_log)
    resumed = run_setting(**kwargs, out=tmp_path / "killed", log=lambda m: None)
    unbroken = run_setting(**kwargs, out=tmp_path / "unbroken", log=lambda m: None)
    assert resumed["labels_per_user"] == unbroken["labels_per_user"] == 300 + 60
    assert [h["stage"] for h in unbroken["follow"]["history"]] == [0, 1]
    assert all(h["new_labels"] == 30 for h in unbroken["follow"]["history"])
    assert resumed["comp"] == unbroken["comp"] and resumed["G_nodes"] == unbroken["G_nodes"]
    assert unbroken["env_steps"] == 3 * 2 * 2048  # as run: each round's 1,024 steps are one whole 2,048 rollout


@pytest.mark.slow  # three small fits of each offline method, timed (~25 s)
def test_bench_methods_times_every_offline_method_batched_and_alone_against_the_matmul_rate(data_dir):
    out = json.loads(
        run(["bench", "methods", "--users", "2", "--updates", "2", "--profile", "tiny", "--json"], data_dir).stdout
    )
    assert out["users"] == 2 and out["updates_timed"] == 4
    assert out["matmul_gflops"]["before"] > 0 and out["matmul_gflops"]["after"] > 0
    for m in ("cpl", "ipl"):
        r = out[m]
        assert r["user_updates_per_s_batched"] > 0 and r["user_updates_per_s_one_user"] > 0
        assert r["gflops_batched"] == pytest.approx(
            r["gflop_per_user_update"] * r["user_updates_per_s_batched"], rel=0.05
        )
        assert 0 < r["share_of_matmul"]
    assert out["vpl"]["steps_per_s"] > 0 and set(out["hours_at_paper_counts"]) == {
        "cpl_fine_tune_45k",
        "ipl_60k",
        "vpl_15k",
    }


@pytest.mark.slow  # three trainings of 2 x 2,048 steps and four 3-second physics measurements (~30 s)
def test_bench_ppo_users_trains_the_same_policies_alone_batched_and_over_two_processes(data_dir):
    out = json.loads(
        run(["bench", "ppo", "--users", "2", "--steps", "2048", "--workers", "2", "--json"], data_dir).stdout
    )
    assert out["identical_policies"] and out["identical_policies_processes"] and out["workers"] == 2
    assert out["total_steps"] == 2 * 2048
    for k in ("sequential_sps", "batched_sps", "processes_sps", "physics_limit_sps", "physics_limit_threads_sps"):
        assert out[k] > 0, k
    assert out["processes_of_threads_limit"] == pytest.approx(
        out["processes_sps"] / out["physics_limit_threads_sps"], rel=0.01
    )
