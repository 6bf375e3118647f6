"""Carry the finished units of unfinished runs from one session into the next. A session's runs/ does not
survive it, and some runs need more than one session (IPL and CPL at the paper's update counts: 6-7 h of one
core); their units (methods.common.CARRIED: each measured policy, CPL's cloned actor, and the setting they
belong to) are small, so they travel through the repository.

    python scripts/carry.py save      # before a session stops: runs/<out>/<name>/ -> docs/runs/carry/<out>/<name>/
    python scripts/carry.py restore   # before a queue starts: the other way, never over a file that is there

``save`` carries only runs without their results JSON (runs/<out>/<name>.json) and removes the carried units of
runs that have one; ``restore`` skips a run whose results JSON is there. A carried setting.json that differs
from the one a run then claims stops that run with the runner's error (experiments._claim_work_dir), so units of
another setting are never mixed in. Prints what it did, one line per run.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from curripo_core.methods.common import CARRIED

ROOT = Path(__file__).resolve().parent.parent


def units(work: Path) -> list[Path]:
    """The files of ``work`` that are carried, relative to it (none unless a unit beside setting.json)."""
    found = sorted({p.relative_to(work) for pat in CARRIED for p in work.glob(pat) if p.is_file()})
    return found if any(p.name != "setting.json" for p in found) else []


def save(runs: Path, carry: Path) -> list[str]:
    done = []
    for work in sorted(p for p in runs.glob("*/*") if p.is_dir()):
        out, name = work.parent.name, work.name
        dest = carry / out / name
        if (work.parent / f"{name}.json").exists():
            if dest.exists():
                shutil.rmtree(dest)
                done.append(f"{out}/{name}: finished, its carried units removed")
            continue
        files = units(work)
        if not files:
            continue
        for rel in files:
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(work / rel, dest / rel)
        done.append(f"{out}/{name}: {len(files) - 1} unit(s) carried")
    return done


def restore(carry: Path, runs: Path) -> list[str]:
    done = []
    for src in sorted(p for p in carry.glob("*/*") if p.is_dir()):
        out, name = src.parent.name, src.name
        work = runs / out / name
        if (runs / out / f"{name}.json").exists():
            continue
        new = 0
        for rel in units(src):
            if not (work / rel).exists():
                (work / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src / rel, work / rel)
                new += rel.name != "setting.json"
        done.append(f"{out}/{name}: {new} unit(s) restored")
    return done


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=["save", "restore"])
    ap.add_argument("--runs", type=Path, default=ROOT / "runs", help="the queues' --out folders' parent")
    ap.add_argument("--carry", type=Path, default=ROOT / "docs" / "runs" / "carry", help="where the units travel")
    a = ap.parse_args(argv)
    lines = save(a.runs, a.carry) if a.what == "save" else restore(a.carry, a.runs)
    print("\n".join(lines) or "nothing to carry", file=sys.stdout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
