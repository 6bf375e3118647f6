"""`curripo report DIR`: the paper-shaped tables and figures from the results JSONs of `curripo run`.

Tables (mean ± std over the seeds present, '—' where a setting was not run): Table 1 (N = 12) and
Table 2 (N = 100) of W_util with wall time, the ablation table (Tables 7/8), the welfare table
(W_util / W_nash / W_egal), the served-from-own-pool table (Tables 3/4), and per-user G_u.
Figures (PNG): the satisfaction landscape of each setting (users' targets on the axes, colour = G_u,
as Figure 2) and the wake tree of each traversal run.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from .atomic import atomic_write_text
from .methods import REGISTRY
from .metrics import policy_agreement
from .tasks import TASKS

FEEDBACKS = ("oracle", "noisy")
MAIN_METHODS = tuple(n for n, m in REGISTRY.items() if m.table == "main")
"""the paper's Table 1/2 columns, as far as the methods exist (methods.REGISTRY)."""
ABLATIONS = tuple(n for n, m in REGISTRY.items() if m.table == "ablation") + ("curripo",)
"""the paper's Tables 7/8 columns, CurriPO last (the reference); its variants (curripo-*) beside it."""
LABEL = {n: m.label for n, m in REGISTRY.items()}
REQUIRED = ("method", "task", "users", "feedback", "seed", "W_util", "W_nash", "W_egal", "per_user", "wall_time_s")


def load_results(directory: str | Path, random_order: list | None = None) -> list[dict]:
    """Every results JSON directly in ``directory`` (the state sub-directories are skipped); the
    random-order runs go to ``random_order`` when given."""
    d = Path(directory)
    if not d.is_dir():
        raise ValueError(f"{d} is not a directory of results (curripo run --out DIR)")
    runs = []
    for p in sorted(x for x in d.glob("*.json") if not x.name.startswith(".")):  # not atomic_path temporaries
        try:
            r = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{p} is not valid JSON: {e}") from e
        if isinstance(r, dict) and "targets" in r and random_order is not None:
            r["_file"] = p.name
            random_order.append(r)
            continue
        if not isinstance(r, dict) or any(k not in r for k in REQUIRED):
            continue
        r["_file"] = p.name
        runs.append(r)
    if not runs:
        raise ValueError(f"no results JSON in {d}")
    return runs


def _cell(values: list[float], digits: int = 3) -> str:
    if not values:
        return "—"
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}"


def _group(runs: list[dict]) -> dict[tuple, list[dict]]:
    g: dict[tuple, list[dict]] = defaultdict(list)
    for r in runs:
        g[(r["method"], r["task"], r["users"], r["feedback"])].append(r)
    return g


def _method_table(
    groups, methods, n_users: int, key: str = "W_util", with_time: bool = True, variants: bool = False
) -> list[str]:
    """Rows: ``methods`` present (and, with ``variants``, CurriPO runs tagged e.g. ``curripo-clo0.3``)."""
    cols = [(f, t) for f in FEEDBACKS for t in TASKS]
    head = "| Method | " + " | ".join(f"{f} {t.upper()}" for f, t in cols) + (" | Time (h) |" if with_time else " |")
    lines = [head, "|" + "---|" * (len(cols) + 1 + with_time)]
    present = {m for (m, _, n, _) in groups if n == n_users}
    extra = sorted(m for m in present - set(methods) if variants and m.startswith("curripo-"))
    for m in [m for m in methods if m in present] + extra:
        cells, times = [], []
        for f, t in cols:
            rs = groups.get((m, t, n_users, f), [])
            cells.append(_cell([r[key] for r in rs]))
            times += [r["wall_time_s"] / 3600 for r in rs]
        row = f"| {LABEL.get(m, m)} | " + " | ".join(cells)
        lines.append(row + (f" | {_cell(times, 2)} |" if with_time else " |"))
    return lines


def agreement_of(r: dict) -> dict | None:
    """A run's policy-level agreement: as written, or computed from its comp and G tables (older runs)."""
    if r.get("agreement"):
        return r["agreement"]
    if "comp" in r and "G_nodes" in r:
        return policy_agreement(np.array(r["comp"]), np.array(r["G_nodes"]))
    return None


def _agr_cell(rs: list[dict], key: str) -> str:
    vals = [a[key] for a in map(agreement_of, rs) if a and a.get(key) is not None]
    return _cell(vals, 2) if vals else "—"


def _welfare_table(groups) -> list[str]:
    lines = [
        "| Setting | Method | seeds | W_util | W_nash | W_egal | agreement mean | agreement worst | "
        "serve regret | env steps | wall time (min) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (m, t, n, f), rs in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][2], kv[0][3], kv[0][0])):
        lines.append(
            f"| {t.upper()} N={n} {f} | {LABEL.get(m, m)} | {len(rs)} | {_cell([r['W_util'] for r in rs])} | "
            f"{_cell([r['W_nash'] for r in rs])} | {_cell([r['W_egal'] for r in rs])} | "
            f"{_agr_cell(rs, 'mean')} | {_agr_cell(rs, 'worst')} | {_agr_cell(rs, 'mean_serve_regret')} | "
            f"{_cell([r.get('env_steps', 0) / 1e6 for r in rs], 1)}M | "
            f"{_cell([r['wall_time_s'] / 60 for r in rs], 1)} |"
        )
    return lines


def _pool_table(groups) -> list[str]:
    lines = ["| Setting | Method | own policy W_util | served from own pool W_util |", "|---|---|---|---|"]
    for (m, t, n, f), rs in sorted(groups.items()):
        pooled = [r["served_from_pool"]["W_util"] for r in rs if "served_from_pool" in r]
        if pooled:
            lines.append(
                f"| {t.upper()} N={n} {f} | {LABEL.get(m, m)} | {_cell([r['W_util'] for r in rs])} | {_cell(pooled)} |"
            )
    return lines if len(lines) > 2 else []


def _settings(runs):
    s = defaultdict(list)
    for r in runs:
        s[(r["task"], r["users"], r["feedback"], r["seed"])].append(r)
    return s


def _per_user_table(rs: list[dict]) -> list[str]:
    rs = sorted(
        rs,
        key=lambda r: (MAIN_METHODS + ABLATIONS).index(r["method"]) if r["method"] in MAIN_METHODS + ABLATIONS else 99,
    )
    targets = [u["target"] for u in rs[0]["per_user"]]
    order = sorted(range(len(targets)), key=lambda i: np.atleast_1d(targets[i]).tolist())
    lines = [
        "| user | target | " + " | ".join(LABEL.get(r["method"], r["method"]) for r in rs) + " |",
        "|---|---|" + "---|" * len(rs),
    ]
    for i in order:
        tgt = ", ".join(f"{x:.2f}" for x in np.atleast_1d(targets[i]))
        lines.append(f"| {i} | {tgt} | " + " | ".join(f"{r['per_user'][i]['G']:.3f}" for r in rs) + " |")
    return lines


def _landscape(rs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rs = sorted(rs, key=lambda r: r["method"])
    two_d = np.atleast_1d(rs[0]["per_user"][0]["target"]).size == 2
    fig, axes = plt.subplots(1, len(rs), figsize=(3.2 * len(rs), 3.0), squeeze=False)
    for ax, r in zip(axes[0], rs):
        t = np.array([np.atleast_1d(u["target"]) for u in r["per_user"]], dtype=float)
        G = np.array([u["G"] for u in r["per_user"]])
        if two_d:
            sc = ax.scatter(t[:, 0], t[:, 1], c=G, cmap="viridis", vmin=0, vmax=1, s=40, edgecolors="k", linewidths=0.3)
            ax.set_ylabel("target 2")
        else:
            sc = ax.scatter(t[:, 0], G, c=G, cmap="viridis", vmin=0, vmax=1, s=40, edgecolors="k", linewidths=0.3)
            ax.set_ylim(-0.03, 1.03)
            ax.set_ylabel("G_u")
        ax.set_xlabel("target velocity")
        ax.set_title(f"{LABEL.get(r['method'], r['method'])}: W_util {r['W_util']:.3f}", fontsize=9)
    fig.colorbar(sc, ax=axes[0].tolist(), shrink=0.8, label="G_u")
    fig.suptitle(f"{rs[0]['task'].upper()} N={rs[0]['users']} {rs[0]['feedback']} seed {rs[0]['seed']}", fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _wake_tree(r: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    wake = r["wake"]
    y = {n["checkpoint"]: (n["target"] if n["target"] is not None else 0.0) for n in wake}
    fig, ax = plt.subplots(figsize=(max(6, 0.45 * len(wake)), 4.2))
    for n in wake:
        x1, y1 = n["stage"], y[n["checkpoint"]]
        if n["parent"] is not None:
            p = n["parent"]
            ax.annotate(
                "",
                xy=(x1, y1),
                xytext=(wake[p]["stage"], y[p]),
                arrowprops={"arrowstyle": "->", "color": "0.5", "lw": 0.8},
            )
            gain = n["G_user"] - n["G_user_at_parent"]
            ax.text(x1, y1 + 0.08, f"u{n['user']} {n['target']:.2f}\nΔG {gain:+.2f}", fontsize=6, ha="center")
        ax.plot([x1], [y1], "o", color="C0" if n["parent"] is not None else "C3", ms=5)
    ax.set_xlabel("stage (wake index)")
    ax.set_ylabel("target of the optimised user (π0 at 0)")
    ax.set_title(
        f"wake of {LABEL.get(r['method'], r['method'])} {r['task'].upper()} N={r['users']} {r['feedback']} "
        f"seed {r['seed']} (stop: {r.get('stop_reason')})",
        fontsize=9,
    )
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def write_report(directory: str | Path) -> dict:
    """Write ``report.md`` and figures into ``directory``; returns {report, runs, figures}."""
    d = Path(directory)
    ro: list[dict] = []
    runs = load_results(d, ro)
    groups = _group(runs)
    fig_dir = d / "figures"
    fig_dir.mkdir(exist_ok=True)
    md = [
        f"# Results in {d}",
        "",
        f"{len(runs)} runs: " + ", ".join(sorted(r["_file"] for r in runs)),
        "",
        "Cells: mean ± std over the seeds present (a single seed: its value). Time: wall hours per run.",
        "",
    ]
    for n, title in ((12, "Table 1 shape: W_util, N = 12"), (100, "Table 2 shape: W_util, N = 100")):
        if any(k[2] == n for k in groups):
            md += [f"## {title}", ""] + _method_table(groups, MAIN_METHODS, n) + [""]
    for n in sorted({k[2] for k in groups}):
        if any((k[0] in ABLATIONS[:-1] or k[0].startswith("curripo-")) and k[2] == n for k in groups):
            md += [f"## Ablations (Tables 7/8 shape), N = {n}", ""]
            md += _method_table(groups, ABLATIONS, n, with_time=False, variants=True) + [""]
    md += [
        "## Welfare: utilitarian, Nash, egalitarian; policy-level agreement",
        "",
        "Agreement: per user, Spearman's rho across the run's checkpoints between competence (the bank's "
        "belief) and G (the truth); mean over users and the worst user. Serve regret: mean over users of "
        "max_w G - G of the checkpoint Eq. serve picks.",
        "",
    ]
    md += _welfare_table(groups) + [""]
    pool = _pool_table(groups)
    if pool:
        md += ["## Baselines served from their own pool (Tables 3/4 shape; Eq. serve over the method's policies)", ""]
        md += pool + [""]
    if ro:
        md += [
            "## Random Order (Appendix, Analysis on Ordering): the target user's G_u",
            "",
            "| setting | user | target | CurriPO curriculum (users) | permuted order | CurriPO G | Random Order G |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in ro:
            for t in r["targets"]:
                md.append(
                    f"| {r['task'].upper()} N={r['users']} {r['feedback']} s{r['seed']} | {t['user']} | "
                    f"{t['target']:.2f} | {t['curriculum']} | {t['order']} | {t['G_curripo']:.3f} | "
                    f"{t['G_random_order']:.3f} |"
                )
        md.append("")
    figures = []
    for (task, n, f, seed), rs in sorted(_settings(runs).items()):
        stem = f"{task}-n{n}-{f}-s{seed}"
        md += [f"## {task.upper()} N={n} {f} seed {seed}: per-user G_u", ""] + _per_user_table(rs) + [""]
        p = fig_dir / f"landscape-{stem}.png"
        _landscape(rs, p)
        figures.append(p)
        md += [f"![landscape]({p.relative_to(d)})", ""]
        for r in rs:
            if "wake" in r:
                w = fig_dir / f"wake-{stem}-{r['method']}.png"
                _wake_tree(r, w)
                figures.append(w)
                kl = r.get("mean_kl_ref")
                md += [
                    f"{LABEL.get(r['method'], r['method'])}: {len(r['wake']) - 1} stages, "
                    f"stop: {r.get('stop_reason')}, "
                    f"mean KL to reference per step {kl:.3f}"
                    if kl is not None
                    else "",
                    "",
                    f"![wake]({w.relative_to(d)})",
                    "",
                ]
    out = d / "report.md"
    atomic_write_text(out, "\n".join(md) + "\n")
    return {"report": str(out), "runs": len(runs), "figures": [str(p) for p in figures]}


def pool_figure(pool, path: str | Path) -> Path:
    """Histogram of a pool's segment-mean velocities: the raw build and the selection kept (policy
    segments per coverage bin, with the coverage rule's share line), and the random policy's segments."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cov, raw = pool.coverage(), pool.info.get("coverage_raw") or pool.coverage()
    labels = ["<" + cov["bins"][0].split("-")[0]] + cov["bins"] + [">=" + cov["bins"][-1].split("-")[1]]
    kept = [cov["below"]] + cov["counts"] + [cov["above"]]
    before = [raw["below"]] + raw["counts"] + [raw["above"]]
    x = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(8, 3.4))
    ax.bar(x - 0.2, before, 0.4, color="#bbbbbb", label=f"raw build ({raw['total']} policy segments)")
    ax.bar(x + 0.2, kept, 0.4, color="#1f77b4", label=f"pool ({cov['total']} policy segments)")
    ax.axhline(
        cov["min_share"] * cov["total"],
        color="#d62728",
        lw=1,
        ls="--",
        label=f"{cov['min_share']:.0%} of the pool's policy segments",
    )
    n_rand = int((pool.segments.source[:, 0] < 0).sum())
    ax.set_xticks(x, labels, rotation=35, fontsize=8)
    ax.set_xlabel("segment-mean forward velocity (m/s)")
    ax.set_ylabel("segments")
    ax.set_title(
        f"{pool.info['env']} {pool.info['profile']} pool: coverage rule "
        f"{'holds' if cov['ok'] else 'fails'}; + {n_rand} random-policy segments",
        fontsize=9,
    )
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
