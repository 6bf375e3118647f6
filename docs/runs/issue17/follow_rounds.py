"""Issue 17's HTTP simulate with labels during the traversal (simulate-follow-s0): each round's coverage and
admissibility as the traversal read them, recomputed from its saved models (models_KKKK.json) and stored probes.

    PYTHONPATH=/work/snap-b95fe1a .venv/bin/python docs/runs/issue17/follow_rounds.py runs/i17simf/data/artifacts

(runs/ does not outlive a session: the output is kept in follow_rounds.txt.)
"""

from __future__ import annotations

import json
import sys

from curripo_core.probes import wake_competence
from curripo_core.reward_bank import assemble_bank


def main(art: str) -> None:
    work = f"{art}/traversals/t1"
    doc = json.load(open(f"{work}/state.json"))
    cfg, st = doc["config"], doc["state"]
    print({k: cfg[k] for k in ("c_lo", "c_stop", "q", "lcb_kappa", "on_empty", "start_rule")})
    users = [n["user"] for n in st["wake"]]
    for k in range(1, len(st["wake"]) - 1):
        key = json.load(open(f"{work}/models_{k:04d}.json"))["key"]
        bank, stats = assemble_bank([(f"{art}/{p}", r) for p, r in key])
        comp = wake_competence(bank, stats, work, list(range(k + 1)), 5, cfg["lcb_kappa"])[0]
        cov, adm = comp.max(axis=0), (comp >= cfg["c_lo"]).any(axis=0)
        print(
            f"after stage {k:2d} (next stage's user {users[k + 1] + 1:2d}): coverage "
            + " ".join(f"{c:.2f}" for c in cov)
            + " | admissible "
            + "".join("A" if a else "." for a in adm)
        )


if __name__ == "__main__":
    main(sys.argv[1])
