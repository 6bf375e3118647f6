"""Carry the finished units of unfinished runs from one session into the next. A session's runs/ does not
survive it, and some runs need more than one session (IPL and CPL at the paper's update counts: 6-7 h of one
core); their units (methods.common.CARRIED: each measured policy, CPL's cloned actor, and the setting.json they
belong to) are small, so they travel through the repository.

    python scripts/carry.py save --done i20=docs/runs/issue20     # before a session stops; commit docs/runs/carry
    python scripts/carry.py restore --done i20=docs/runs/issue20  # before a queue starts

``save`` copies runs/<out>/<name>/'s units to docs/runs/carry/<out>/<name>/ for every run without its results
JSON, and removes the carried units of every run that has one: in runs/<out>/, or in the folder ``--done`` names
for that <out> (where a queue copies its finished results). ``restore`` puts the units of every unfinished run
back, never over a file that is there. A run is skipped, saying so, where the two sides hold different
setting.json files (restore), and a carry of another setting is replaced whole (save), so units of two
settings are never mixed; rows also record their method's settings, which the run checks as it reads them
(methods.common.measured_row). A queue given a new code snapshot must start its carried runs again: remove
docs/runs/carry/<out>. Prints one line per run.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from curripo_core.methods.common import CARRIED

ROOT = Path(__file__).resolve().parent.parent
SETTING = Path("setting.json")


def units(work: Path) -> list[Path]:
    """The files of ``work`` that are carried, relative to it (none unless a unit beside setting.json)."""
    found = sorted({p.relative_to(work) for pat in CARRIED for p in work.glob(pat) if p.is_file()})
    return found if any(p != SETTING for p in found) else []


def finished(out: str, name: str, runs: Path, done: dict[str, Path]) -> bool:
    return (runs / out / f"{name}.json").exists() or (out in done and (done[out] / f"{name}.json").exists())


def same_setting(a: Path, b: Path) -> bool:
    return (
        not (a / SETTING).exists()
        or not (b / SETTING).exists()
        or (a / SETTING).read_text() == (b / SETTING).read_text()
    )


def save(runs: Path, carry: Path, done: dict[str, Path]) -> list[str]:
    lines = []
    for dest in sorted(p for p in carry.glob("*/*") if p.is_dir()):
        if finished(dest.parent.name, dest.name, runs, done):
            shutil.rmtree(dest)
            lines.append(f"{dest.parent.name}/{dest.name}: finished, its carried units removed")
    for work in sorted(p for p in runs.glob("*/*") if p.is_dir()):
        out, name = work.parent.name, work.name
        dest = carry / out / name
        files = units(work)
        if finished(out, name, runs, done) or not files:
            continue
        if dest.exists() and not same_setting(work, dest):
            shutil.rmtree(dest)
            lines.append(f"{out}/{name}: the carried units were of another setting, replaced")
        for rel in files:
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(work / rel, dest / rel)
        lines.append(f"{out}/{name}: {len(files) - 1} unit(s) carried")
    return lines


def restore(carry: Path, runs: Path, done: dict[str, Path]) -> list[str]:
    lines = []
    for src in sorted(p for p in carry.glob("*/*") if p.is_dir()):
        out, name = src.parent.name, src.name
        work = runs / out / name
        if finished(out, name, runs, done):
            continue
        if not same_setting(src, work):
            lines.append(f"{out}/{name}: NOT restored: {work / SETTING} is of another setting than the carried one")
            continue
        new = 0
        for rel in units(src):
            if not (work / rel).exists():
                (work / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src / rel, work / rel)
                new += rel != SETTING
        lines.append(f"{out}/{name}: {new} unit(s) restored")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=["save", "restore"])
    ap.add_argument("--runs", type=Path, default=ROOT / "runs", help="the queues' --out folders' parent")
    ap.add_argument("--carry", type=Path, default=ROOT / "docs" / "runs" / "carry", help="where the units travel")
    ap.add_argument(
        "--done", action="append", default=[], metavar="OUT=DIR",
        help="a run of runs/OUT is finished where its results JSON is in DIR too (repeatable)",
    )  # fmt: skip
    a = ap.parse_args(argv)
    done = {}
    for d in a.done:
        out, sep, where = d.partition("=")
        if not sep or not out or not where:
            ap.error(f"--done takes OUT=DIR, got {d!r}")
        done[out] = Path(where)
    lines = save(a.runs, a.carry, done) if a.what == "save" else restore(a.carry, a.runs, done)
    print("\n".join(lines) or "nothing to carry")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
