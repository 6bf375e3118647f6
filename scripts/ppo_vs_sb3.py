"""The PPO-vs-SB3 learning check of issue 21 part 4: per-peer means over seeds and each peer's difference from SB3
with Welch's t and a 95 % interval (docs/runs/issue21/PLAN.md fixes the reading).

    python scripts/ppo_vs_sb3.py docs/runs/issue21/bench-ppo-sb3-s0-9.json docs/runs/issue21/bench-ppo-*-s0-9.json

The first file must hold the SB3 peer; every file's own peer ("ours") is a row. Only per-seed final velocity and
G are read (the JSON keeps both per seed: per_seed_velocity, and G through its mean and seed std)."""

from __future__ import annotations

import json
import math
import sys


def t_quantile(p: float, dof: float) -> float:
    """Student t's p-quantile (p > 0.5): bisection on its CDF, the density integrated by Simpson's rule."""

    def pdf(x: float) -> float:
        c = math.lgamma((dof + 1) / 2) - math.lgamma(dof / 2) - 0.5 * math.log(dof * math.pi)
        return math.exp(c - (dof + 1) / 2 * math.log1p(x * x / dof))

    def cdf(x: float, steps: int = 2000) -> float:
        h = x / steps
        area = pdf(0) + pdf(x) + sum((4 if i % 2 else 2) * pdf(i * h) for i in range(1, steps))
        return 0.5 + area * h / 3

    lo, hi = 0.0, 50.0
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if cdf(mid) < p else (lo, mid)
    return (lo + hi) / 2


def welch(m1: float, s1: float, m2: float, s2: float, n: int) -> tuple[float, float, float]:
    """(difference m1 - m2, t, 95 % half-width) from means and population stds over n seeds each."""
    v1, v2 = s1**2 * n / (n - 1), s2**2 * n / (n - 1)  # the JSON's stds divide by n
    se = math.sqrt(v1 / n + v2 / n)
    dof = (v1 / n + v2 / n) ** 2 / ((v1 / n) ** 2 / (n - 1) + (v2 / n) ** 2 / (n - 1))
    return m1 - m2, (m1 - m2) / se, t_quantile(0.975, dof) * se


def main(paths: list[str]) -> None:
    runs = [(p, json.load(open(p))) for p in paths]
    sb3 = runs[0][1]["sb3_metric"]
    n = runs[0][1]["seeds"]
    print("| peer | file | velocity (mean ± seed std) | G at 3 m/s | G − SB3's (95 % interval) | Welch t on G |")
    print("|---|---|---|---|---|---|")
    print(f"| SB3 | {runs[0][0].split('/')[-1]} | {sb3['mean_velocity']:.3f} ± {sb3['mean_velocity_seed_std']:.3f} "
          f"| {sb3['G_target']:.3f} ± {sb3['G_target_seed_std']:.3f} | | |")  # fmt: skip
    for path, d in runs:
        m = d["ours_metric"]
        diff, t, hw = welch(m["G_target"], m["G_target_seed_std"], sb3["G_target"], sb3["G_target_seed_std"], n)
        v = f"{m['mean_velocity']:.3f} ± {m['mean_velocity_seed_std']:.3f}"
        g = f"{m['G_target']:.3f} ± {m['G_target_seed_std']:.3f}"
        print(f"| ours | {path.split('/')[-1]} | {v} | {g} | {diff:+.3f} (± {hw:.3f}) | {t:.2f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
