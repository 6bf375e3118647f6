"""scripts/carry.py and the measured rows it carries (methods.common): what travels between sessions, what is
never mixed, and a row of other settings or a damaged one refused as it is read back."""

import importlib.util
import json
from pathlib import Path

import pytest

from curripo_core.methods.common import measured_row, row_path

spec = importlib.util.spec_from_file_location("carry", Path(__file__).parents[2] / "scripts" / "carry.py")
assert spec is not None and spec.loader is not None
carry = importlib.util.module_from_spec(spec)
spec.loader.exec_module(carry)


def make_run(runs: Path, out: str, name: str, setting: str, rows: list[int], other: bool = True) -> Path:
    work = runs / out / name
    (work / "measured").mkdir(parents=True)
    (work / "setting.json").write_text(setting)
    for i in rows:
        row_path(work, i).write_text(json.dumps({"index": i, "comp": [0.5], "G": [0.1], "se": [0.0]}))
    if other:  # what is not carried: a fit, a fit's state
        (work / "cpl_user_000.safetensors").write_bytes(b"x" * 100)
        (work / "cpl_fit_001.pt").write_bytes(b"y")
    return work


def test_save_carries_only_the_units_of_unfinished_runs_and_drops_finished_ones(tmp_path):
    runs, to = tmp_path / "runs", tmp_path / "carry"
    make_run(runs, "i20", "a", '{"s": 1}', [0, 1])
    make_run(runs, "i20", "b", '{"s": 1}', [0])
    (runs / "i20" / "b.json").write_text("{}")  # b finished here
    make_run(runs, "i20", "c", '{"s": 1}', [])  # nothing finished yet: nothing to carry
    lines = carry.save(runs, to, {})
    assert lines == ["i20/a: 2 unit(s) carried"]
    assert sorted(str(p.relative_to(to)) for p in to.rglob("*") if p.is_file()) == [
        "i20/a/measured/row_0000.json", "i20/a/measured/row_0001.json", "i20/a/setting.json",
    ]  # fmt: skip
    # a's results reach the queue's folder (not runs/): with --done the next save drops its units
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.json").write_text("{}")
    assert carry.save(runs, to, {"i20": tmp_path / "docs"}) == ["i20/a: finished, its carried units removed"]
    assert not (to / "i20" / "a").exists()


def test_restore_never_overwrites_and_never_mixes_two_settings(tmp_path):
    runs, to, nxt = tmp_path / "runs", tmp_path / "carry", tmp_path / "next"
    make_run(runs, "i20", "a", '{"s": 1}', [0, 1])
    carry.save(runs, to, {})
    assert carry.restore(to, nxt, {}) == ["i20/a: 2 unit(s) restored"]
    assert json.loads(row_path(nxt / "i20" / "a", 1).read_text())["index"] == 1
    assert not (nxt / "i20" / "a" / "cpl_user_000.safetensors").exists()
    row_path(nxt / "i20" / "a", 0).write_text("local")
    assert carry.restore(to, nxt, {}) == ["i20/a: 0 unit(s) restored"]
    assert row_path(nxt / "i20" / "a", 0).read_text() == "local"  # never over a file that is there
    other = make_run(tmp_path / "third", "i20", "a", '{"s": 2}', [])
    got = carry.restore(to, tmp_path / "third", {})
    assert len(got) == 1 and "NOT restored" in got[0] and not (other / "measured" / "row_0000.json").exists()
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "a.json").write_text("{}")  # finished, its JSON in the queue's folder: not restored
    assert carry.restore(to, tmp_path / "fourth", {"i20": tmp_path / "results"}) == []


def test_save_replaces_the_carry_of_another_setting_whole(tmp_path):
    runs, to = tmp_path / "runs", tmp_path / "carry"
    make_run(runs, "q", "a", '{"s": 1}', [0, 1, 2])
    carry.save(runs, to, {})
    make_run(tmp_path / "again", "q", "a", '{"s": 2}', [0])
    lines = carry.save(tmp_path / "again", to, {})
    assert lines == ["q/a: the carried units were of another setting, replaced", "q/a: 1 unit(s) carried"]
    assert sorted(p.name for p in (to / "q" / "a" / "measured").iterdir()) == ["row_0000.json"]
    assert (to / "q" / "a" / "setting.json").read_text() == '{"s": 2}'


def test_a_measured_row_of_other_settings_or_damaged_is_refused_as_it_is_read(tmp_path):
    path = row_path(tmp_path, 3)
    path.parent.mkdir(parents=True)
    row = {"index": 3, "comp": [0.2], "G": [0.3], "se": [0.0], "config": {"steps": 5}}
    path.write_text(json.dumps(row))
    assert measured_row(tmp_path, 3, {"steps": 5}) == row and measured_row(tmp_path, 4) is None
    with pytest.raises(ValueError, match="was measured with"):
        measured_row(tmp_path, 3, {"steps": 6})
    for bad in ('{"index": 2, "comp": [], "G": [], "se": []}', "<<<<<<< HEAD", '{"index": 3}'):
        path.write_text(bad)
        with pytest.raises(ValueError, match="remove it to measure that policy again"):
            measured_row(tmp_path, 3)
