"""`curripo report` on hand-written results: tables, grouping over seeds, figures, random-order rows."""

import json

import pytest

from curripo_core.report import write_report


def result(method, seed, W, task="hc-1d", users=12, wake=False):
    r = {
        "method": method,
        "task": task,
        "users": users,
        "feedback": "oracle",
        "seed": seed,
        "W_util": W,
        "W_nash": W / 2,
        "W_egal": W / 4,
        "wall_time_s": 3600.0,
        "env_steps": 1_000_000,
        "config": {},
        "per_user": [{"target": 0.5, "G": W, "checkpoint": 0}, {"target": 3.0, "G": W, "checkpoint": 1}],
    }
    if wake:
        r["wake"] = [
            {"checkpoint": 0, "parent": None, "user": None, "stage": 0, "target": None},
            {"checkpoint": 1, "parent": 0, "user": 1, "stage": 1, "target": 3.0, "G_user": W, "G_user_at_parent": 0.0},
        ]
        r["stop_reason"], r["mean_kl_ref"] = "budget", 0.5
    if method == "rm":
        r["served_from_pool"] = {"W_util": W + 0.1}
        # the bank ranks user 1's two policies the wrong way round: rho -1 for user 1, +1 for user 0
        r["comp"], r["G_nodes"] = [[0.2, 0.9], [0.8, 0.1]], [[0.1, 0.3], [0.6, 0.7]]
    return r


def test_report_tables_and_figures(tmp_path):
    runs = [
        result("curripo", 0, 0.5, wake=True),
        result("curripo", 1, 0.3, wake=True),
        result("rm", 0, 0.2),
        result("no-kl", 0, 0.25, wake=True),
        result("curripo-clo0.3", 0, 0.4, wake=True),
    ]
    for i, r in enumerate(runs):
        (tmp_path / f"r{i}.json").write_text(json.dumps(r))
    (tmp_path / "ro.json").write_text(
        json.dumps(
            {
                "method": "random-order",
                "task": "hc-1d",
                "users": 12,
                "feedback": "oracle",
                "seed": 0,
                "targets": [
                    {
                        "user": 1,
                        "target": 3.0,
                        "curriculum": [0, 2, 1],
                        "order": [2, 0, 1],
                        "G_curripo": 0.5,
                        "G_random_order": 0.1,
                    }
                ],
            }
        )
    )
    (tmp_path / "state").mkdir()
    (tmp_path / "state" / "state.json").write_text("{}")  # sub-directories are not results
    (tmp_path / "other.json").write_text(json.dumps({"unrelated": True}))
    rep = write_report(tmp_path)
    text = (tmp_path / "report.md").read_text()
    assert rep["runs"] == 5
    table1 = text.split("## Table 1 shape")[1].split("##")[0]
    assert "| CurriPO | 0.400 ± 0.100 |" in table1 and "| RM | 0.200 |" in table1
    assert "No KL" not in table1 and "curripo-clo0.3" not in table1
    ablations = text.split("## Ablations")[1].split("##")[0]
    assert "| No KL | 0.250 |" in ablations and "| curripo-clo0.3 | 0.400 |" in ablations
    assert "| 0.200 | 0.300 |" in text  # RM served from its own pool
    # RM's agreement, computed from its comp and G tables: rho +1 and -1, regret 0 and 0.4
    assert "| RM | 1 | 0.200 | 0.100 | 0.050 | 0.00 | -1.00 | 0.20 |" in text
    assert "| 1 | 3.00 | [0, 2, 1] | [2, 0, 1] | 0.500 | 0.100 |" in text
    assert len(rep["figures"]) == 2 + 4  # landscapes of seeds 0 and 1, wakes of the 4 traversal runs
    assert all((tmp_path / "figures").joinpath(f.split("/")[-1]).stat().st_size > 1000 for f in rep["figures"])


def test_report_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="no results"):
        write_report(tmp_path)
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        write_report(tmp_path)
    with pytest.raises(ValueError, match="not a directory"):
        write_report(tmp_path / "missing")
