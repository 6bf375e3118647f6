"""The table of issue 17's candidates and check: one markdown row per `curripo run` results JSON.

    python scripts/issue17_table.py RUN_JSON ...

Columns: seed, method (with its tag), W_util, W_nash, W_egal, policy-level agreement mean / worst, mean serve
regret, the share of stages that raised their user's competence over their parent's while lowering its G
("fooled", read from the run's final comp table), labels per user, env steps, wall minutes, the fastest
stage's rollout velocity and, for a race, how many stages kept the fresh racer. RM rows leave the stage
columns empty.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def fooled(run: dict) -> str:
    wake = run.get("wake")
    if not wake:
        return ""
    comp, G = run["comp"], run["G_nodes"]
    stages = [n for n in wake if n["parent"] is not None]
    bad = sum(
        1
        for n in stages
        if comp[n["checkpoint"]][n["user"]] > comp[n["parent"]][n["user"]]
        and G[n["checkpoint"]][n["user"]] < G[n["parent"]][n["user"]]
    )
    return f"{bad}/{len(stages)}"


def row(path: Path) -> str:
    r = json.loads(path.read_text())
    agr = r["agreement"]
    wake = r.get("wake") or []
    vel = [n["mean_velocity"] for n in wake if n.get("mean_velocity") is not None]
    races = [n["race"] for n in wake if n.get("race")]
    state = path.with_suffix("") / "state.json"  # a JSON written before the wake kept its races: the work dir's
    if not races and state.exists():
        races = [n["info"]["race"] for n in json.loads(state.read_text())["state"]["wake"] if n["info"].get("race")]
    cells = [
        str(r["seed"]),
        r["method"],
        f"{r['W_util']:.3f}",
        f"{r['W_nash']:.3f}",
        f"{r['W_egal']:.3f}",
        f"{agr['mean']:.2f} / {agr['worst']:.2f}" if agr["mean"] is not None else "undefined",
        f"{agr['mean_serve_regret']:.3f}",
        fooled(r),
        str(r.get("labels_per_user", r.get("config", {}).get("bank", {}).get("pairs_per_user", ""))),
        f"{r['env_steps'] / 1e6:.1f}M",
        f"{r['wall_time_s'] / 60:.1f}",
        f"{max(vel):.2f}" if vel else "",
        f"{sum(x['kept'] == 'fresh' for x in races)}/{len(races)}" if races else "",
    ]
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    print(
        "| seed | method | W_util | W_nash | W_egal | agreement mean / worst | serve regret | fooled stages "
        "| labels / user | env steps | wall (min) | fastest stage (m/s) | races kept fresh |"
    )
    print("|" + "---|" * 13)
    for p in sys.argv[1:]:
        print(row(Path(p)))


if __name__ == "__main__":
    main()
