"""Why policy-level agreement is lower on H-1D than on HC-1D (issue 17's check): per run, the share of the wake's
checkpoints that serve a user at all (G > 0.01), and the agreement over those alone, beside the agreement over all.

Reads the results JSONs only (no run): ``comp`` (each user's competence of each checkpoint), ``G_nodes`` (ground
truth) and ``per_user`` targets. Run: ``python docs/runs/issue17/agreement_why.py docs/runs/issue17/<files>``.
"""

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))
from curripo_core.metrics import spearman  # noqa: E402

SERVES = 0.01  # G above this: the checkpoint serves the user at all


def main(paths: list[str]) -> None:
    print(
        "| run | agreement mean (all checkpoints) | checkpoints serving a user (G > 0.01), mean share "
        "| agreement over those alone (users with >= 3) | agreement over the rest | users defined |"
    )
    print("|---|---|---|---|---|---|")
    for p in paths:
        r = json.loads(Path(p).read_text())
        comp, G = np.asarray(r["comp"]), np.asarray(r["G_nodes"])
        n = comp.shape[1]
        share, over, rest, alln = [], [], [], []
        for u in range(n):
            alln.append(spearman(comp[:, u], G[:, u]))
            good = G[:, u] > SERVES
            share.append(good.mean())
            if good.sum() >= 3:
                over.append(spearman(comp[good, u], G[good, u]))
            if (~good).sum() >= 3:
                rest.append(spearman(comp[~good, u], G[~good, u]))

        def m(x):
            x = [v for v in x if np.isfinite(v)]
            return f"{np.mean(x):.2f} (n={len(x)})" if x else "-"

        name = Path(p).name.replace("-quick.json", "")
        print(f"| {name} | {m(alln)} | {np.mean(share):.2f} | {m(over)} | {m(rest)} | {r['agreement']['defined']} |")


if __name__ == "__main__":
    main(sys.argv[1:])
