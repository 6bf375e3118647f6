"""The k comparison (issue 21 part 1): TraversalConfig.parallel k = 1, 2, 4, read from the results JSONs that
queue_k.sh wrote, and a projection of each run's wall time onto n machines like this one (2 CPUs each).

    .venv/bin/python docs/runs/issue21/k_table.py [directory] [--profile quick]

Measured: W_util / W_nash / W_egal, env steps, stages, rounds (the critical path: a round waits for its slowest
stage call), the training wall time on this machine (2 CPUs, so at most 2 stage calls at once).
Projected (a projection, not a measurement): t, the seconds per env step of one stage call on one CPU, probes
included, is measured on the k = 1 run (sum of its stages' wall times over the env steps on each stage's critical
path: a race's two racers run at once on the 2 CPUs, so half its steps). A round of c calls of s steps each on n
machines of 2 CPUs takes ceil(c / 2n) * s * t; a run's projection is the sum over its rounds."""

import json
import math
import sys
from pathlib import Path


def calls(node: dict) -> tuple[int, int]:
    """(stage calls, env steps of each) of a wake node: a race is two calls of half the steps."""
    return (2, node["steps"] // 2) if node.get("race") else (1, node["steps"])


def rounds(run: dict) -> list[list[dict]]:
    out: dict[int, list[dict]] = {}
    for i, n in enumerate(run["wake"][1:]):
        out.setdefault(n.get("round", i), []).append(n)
    return [out[r] for r in sorted(out)]


def projected(run: dict, t: float, machines: int) -> float:
    total = 0.0
    for nodes in rounds(run):
        c = sum(calls(n)[0] for n in nodes)
        s = max(calls(n)[1] for n in nodes)
        total += math.ceil(c / (2 * machines)) * s * t
    return total


def main() -> None:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    d = Path(args[0]) if args else Path(__file__).parent
    profile = sys.argv[sys.argv.index("--profile") + 1] if "--profile" in sys.argv else "quick"
    runs = {}
    for k in (1, 2, 4):
        p = d / f"hc-1d-n12-oracle-curripo-k{k}-s0-{profile}.json"
        if p.exists():
            runs[k] = json.loads(p.read_text())
    if 1 not in runs:
        sys.exit(f"no k = 1 run in {d}: the projection's seconds per step come from it")
    one = runs[1]
    t = sum(n["wall_time_s"] for n in one["wake"][1:]) / sum(calls(n)[1] for n in one["wake"][1:])
    print(f"seconds per env step of one stage call (k = 1 run, probes included): {t * 1e6:.1f} us\n")
    print(
        "| k | W_util | W_nash | W_egal | env steps | stages | rounds | train wall (this machine) |"
        " projected: 1 machine | k machines | 4 machines |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for k, r in runs.items():
        print(
            f"| {k} | {r['W_util']:.3f} | {r['W_nash']:.3f} | {r['W_egal']:.3f} | {r['env_steps']:,} | {r['stages']} |"
            f" {len(rounds(r))} | {r['train_time_s']:,.0f} s | {projected(r, t, 1):,.0f} s |"
            f" {projected(r, t, k):,.0f} s | {projected(r, t, 4):,.0f} s |"
        )


if __name__ == "__main__":
    main()
