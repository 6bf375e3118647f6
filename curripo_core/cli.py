"""The ``curripo`` command: pool, bank, run (one experiment setting), report, bench and a quick demo
(the service adds serve, worker and simulate in app/cli.py).

Human-readable output by default; ``--json`` prints exactly one JSON object on stdout. Progress
always goes to stderr.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import typer

from .config import POOL_PROFILES
from .methods import METHODS
from .tasks import TASKS

app = typer.Typer(
    add_completion=False, no_args_is_help=True, help="CurriPO: per-user policies from pairwise preferences."
)
pool_app = typer.Typer(no_args_is_help=True, help="The behaviour pool D.")
bank_app = typer.Typer(no_args_is_help=True, help="The reward-model bank.")
bench_app = typer.Typer(no_args_is_help=True, help="Speed benchmarks against a named peer.")
app.add_typer(pool_app, name="pool")
app.add_typer(bank_app, name="bank")
app.add_typer(bench_app, name="bench")

TaskOpt = typer.Option("hc-1d", "--task", help=" | ".join(TASKS))
ProfileOpt = typer.Option("paper", "--profile", help=f"pool profile: {' | '.join(POOL_PROFILES)} (paper is shipped)")
DataOpt = typer.Option(None, "--data-dir", help="data directory (default $CURRIPO_DATA_DIR or ./data)")
JsonOpt = typer.Option(False, "--json", help="print one JSON object on stdout")


def _err(msg: str) -> None:
    typer.echo(msg, err=True)


def _progress(prefix: str):
    def cb(frac: float, msg: str) -> None:
        _err(f"[{prefix}] {100 * frac:5.1f}% {msg}")

    return cb


def _emit(obj: dict, as_json: bool, human: str) -> None:
    if as_json:
        sys.stdout.write(json.dumps(obj) + "\n")
    else:
        typer.echo(human)


def _fail(msg: str) -> None:
    _err(f"error: {msg}")
    raise typer.Exit(2)


@pool_app.command("build")
def pool_build(
    task: str = TaskOpt,
    profile: str = ProfileOpt,
    data_dir: Path | None = DataOpt,
    force: bool = typer.Option(False, help="rebuild even if cached"),
    workers: int = typer.Option(0, help="processes (0 = both cores)"),
    compute: str = typer.Option("local", help="local (--workers processes) | ray (Ray tasks; CURRIPO_RAY_ADDRESS)"),
    figure: Path | None = typer.Option(None, help="also draw the velocity histogram (PNG) here"),
    as_json: bool = JsonOpt,
):
    """Build (or load from cache) the pool of a task's env; report its velocity range and bin coverage."""
    from .compute import default_compute
    from .pool import build_pool

    try:
        t0 = time.perf_counter()
        p = build_pool(
            task, profile, data_dir, workers=workers or None, progress=_progress("pool"), force=force,
            compute=default_compute(compute),
        )  # fmt: skip
    except ValueError as e:
        _fail(str(e))
    cov = p.coverage()
    if figure is not None:
        from .report import pool_figure

        pool_figure(p, figure)
    out = {
        "task": p.task.name,
        "profile": p.info["profile"],
        "segments": len(p.segments),
        "policy_segments": int(cov["total"]),
        "velocity": p.velocity_summary(),
        "coverage": cov,
        "coverage_raw": p.info.get("coverage_raw"),
        "seconds": round(time.perf_counter() - t0, 3),
        "build_seconds": round(p.info["seconds"], 1),
        "key": p.info["key"],
        "path": str(p.path),
    }
    v = out["velocity"]
    bins = " ".join(f"{b}:{c}" for b, c in zip(cov["bins"], cov["counts"]))
    _emit(
        out,
        as_json,
        f"pool {out['path']}: {out['segments']} segments, segment velocity "
        f"min {v['min']:.2f} / median {v['median']:.2f} / max {v['max']:.2f} m/s\n"
        f"policy segments per bin (below {cov['below']}, above {cov['above']}): {bins}\n"
        f"coverage rule (>= {cov['min_share']:.0%} and >= {cov['min_count']} per bin): "
        f"{'holds' if cov['ok'] else 'FAILS in ' + ', '.join(cov['failing'])}",
    )


@pool_app.command("ship")
def pool_ship(task: str = TaskOpt, profile: str = ProfileOpt, data_dir: Path | None = DataOpt, as_json: bool = JsonOpt):
    """Write the (built) pool's compact copy into the package (curripo_core/pools) and record its
    sha256, the command that built it and its coverage in pools/MANIFEST.json."""
    import platform

    import mujoco
    import numpy

    from . import pool as pool_mod
    from .atomic import atomic_write_text

    try:
        p = pool_mod.build_pool(task, profile, data_dir, progress=_progress("pool"))
        name, cfg = pool_mod.resolve_profile(profile)
        dest = pool_mod.write_compact(p, pool_mod.SHIPPED_DIR / pool_mod.pool_path(p.task, cfg, ".", name).name)
    except ValueError as e:
        _fail(str(e))
    manifest = pool_mod.shipped_manifest()
    entry = {
        "sha256": pool_mod.file_sha256(dest),
        "bytes": dest.stat().st_size,
        "env": p.info["env"],
        "profile": name,
        "key": p.info["key"],
        "segments": len(p.segments),
        "command": f"curripo pool build --task {p.task.name} --profile {name} --force && "
        f"curripo pool ship --task {p.task.name} --profile {name}",
        "build_seconds": round(p.info["seconds"], 1),
        "coverage": p.coverage(),
        "built_with": {
            "mujoco": mujoco.__version__,
            "numpy": numpy.__version__,
            "python": platform.python_version(),
            "machine": platform.machine(),
        },
    }
    manifest[dest.name] = entry
    # a re-ship replaces the package's earlier pool of this env and profile (another key): one ruler
    superseded = [n for n, e in manifest.items() if n != dest.name and (e["env"], e["profile"]) == (entry["env"], name)]
    for old in superseded:
        (pool_mod.SHIPPED_DIR / old).unlink(missing_ok=True)
        del manifest[old]
    manifest_path = pool_mod.SHIPPED_DIR / "MANIFEST.json"
    atomic_write_text(manifest_path, json.dumps(dict(sorted(manifest.items())), indent=1) + "\n")
    _emit(
        {"path": str(dest), **entry, "superseded": superseded},
        as_json,
        f"shipped {dest} ({entry['bytes'] / 1e6:.1f} MB, sha256 {entry['sha256'][:12]})"
        + (f"; removed the superseded {', '.join(superseded)}" if superseded else ""),
    )


@bank_app.command("fit")
def bank_fit(
    task: str = TaskOpt,
    users: int = typer.Option(12, help="population size N"),
    feedback: str = typer.Option("oracle", help="oracle | noisy"),
    seed: int = typer.Option(0),
    profile: str = ProfileOpt,
    data_dir: Path | None = DataOpt,
    pairs: int = typer.Option(0, help="labelled pairs per user (0 = BankConfig default)"),
    max_steps: int = typer.Option(0, help="cap on gradient steps (0 = BankConfig default)"),
    bank: list[str] = typer.Option([], "--bank", help="BankConfig field=value (stop=plateau, ...), repeatable"),
    as_json: bool = JsonOpt,
):
    """Sample N scripted users, label pool pairs with a teacher, fit the batched Bradley-Terry bank."""
    from dataclasses import replace

    from .pipeline import fit_population_bank

    if users < 1:
        _fail("--users must be >= 1")
    if pairs < 0 or max_steps < 0:
        _fail("--pairs and --max-steps must be >= 0")
    try:
        cfg = _bank_config(bank)
        cfg = replace(cfg, max_steps=max_steps) if max_steps else cfg
        res = fit_population_bank(
            task, users, feedback, seed, profile, data_dir, pairs or None, progress=_progress("bank"), cfg=cfg
        )
    except ValueError as e:
        _fail(str(e))
    acc = res["accuracy"]
    _emit(
        res,
        as_json,
        f"bank of {users} users: held-out accuracy mean {sum(acc) / len(acc):.3f}, "
        f"min {min(acc):.3f}; {res['below_90']} below 0.90; {res['seconds']:.1f} s; {res['path']}",
    )


@bench_app.command("ppo")
def bench_ppo_cmd(
    task: str = TaskOpt,
    steps: int = typer.Option(200_000, help="env steps per run"),
    minibatch: int = typer.Option(64, help="minibatch size, the same for both peers"),
    target: float = typer.Option(3.0, help="target speed of the reward"),
    seed: int = typer.Option(0),
    seeds: int = typer.Option(3, help="training seeds per peer"),
    no_sb3: bool = typer.Option(False, help="skip the SB3 peer"),
    users: int = typer.Option(
        0, help="instead: K runs batched in one PPO loop against K sequential runs (batches of one), --steps each"
    ),
    workers: int = typer.Option(2, help="with --users: processes of the third peer (the runs split over them)"),
    as_json: bool = JsonOpt,
):
    """Our PPO vs Stable-Baselines3 PPO: env-steps/s, ratio, physics limit, learning check. With
    --users K: batched K-run PPO against K sequential runs of our PPO, in the same process."""
    from .bench import bench_batched_ppo, bench_ppo
    from .tasks import get_task

    if users:
        if not 1 <= users <= 256 or steps < 2048 or not 1 <= workers <= 64:
            _fail("--users must be in [1, 256], --steps >= 2048 and --workers in [1, 64]")
        out = bench_batched_ppo(get_task(task), runs=users, steps=steps, target=target, seed=seed, workers=workers)
        _emit(out, as_json, json.dumps(out))
        return
    try:
        t = get_task(task)
        if steps < 1 or seeds < 1 or minibatch < 1:
            raise ValueError("--steps, --seeds and --minibatch must be >= 1")
        out = bench_ppo(t, steps, minibatch, target, seed, sb3=not no_sb3, seeds=seeds)
    except ImportError:
        _fail("stable-baselines3 is not installed: pip install -e '.[bench]' (or pass --no-sb3)")
    except ValueError as e:
        _fail(str(e))
    human = f"ours {out['ours_sps']:.0f} env-steps/s"
    if out["sb3_sps"]:
        human += f", SB3 {out['sb3_sps']:.0f} env-steps/s, ratio {out['ratio']:.2f}x"
    human += f", physics limit {out['physics_limit_sps']:.0f}/s per core"
    _emit(out, as_json, human + "\n" + json.dumps(out))


@bench_app.command("methods")
def bench_methods_cmd(
    task: str = TaskOpt,
    users: int = typer.Option(12, help="users whose updates are batched"),
    updates: int = typer.Option(20, help="updates per timed interval (two intervals per method and mode)"),
    profile: str = ProfileOpt,
    data_dir: Path | None = DataOpt,
    seed: int = typer.Option(0),
    as_json: bool = JsonOpt,
):
    """VPL, CPL and IPL update rates: all users batched against one user alone, against this machine's matmul
    rate measured in the same run."""
    from .bench_methods import bench_methods
    from .tasks import get_task

    if not 1 <= users <= 256 or not 1 <= updates <= 100_000:
        _fail("--users must be in [1, 256] and --updates in [1, 100000]")
    try:
        out = bench_methods(get_task(task), users, updates, profile, data_dir, seed)
    except ValueError as e:
        _fail(str(e))
    lines = [f"matmul {out['matmul_gflops']['before']} / {out['matmul_gflops']['after']} GFLOP/s (before / after)"]
    for m in ("cpl", "ipl"):
        r = out[m]
        lines.append(
            f"  {m}: {r['user_updates_per_s_batched']} user-updates/s batched, {r['user_updates_per_s_one_user']} "
            f"alone ({r['batched_over_one_user']}x); {r['gflops_batched']} GFLOP/s = {r['share_of_matmul']:.0%}"
        )
    v = out["vpl"]
    lines.append(f"  vpl: {v['steps_per_s']} steps/s; {v['gflops']} GFLOP/s = {v['share_of_matmul']:.0%}")
    _emit(out, as_json, "\n".join(lines))


@bench_app.command("kl")
def bench_kl_cmd(
    task: str = TaskOpt,
    steps: int = typer.Option(400_000, help="env steps of the start policy and of each stage"),
    seed: int = typer.Option(0),
    profile: str = ProfileOpt,
    data_dir: Path | None = DataOpt,
    as_json: bool = JsonOpt,
):
    """Measure whether the KL penalty (both forms, several beta) keeps a stage near its reference."""
    from .bench import bench_kl
    from .tasks import get_task

    try:
        out = bench_kl(get_task(task), data_dir, profile, seed=seed, steps=steps, progress=_progress("kl"))
    except ValueError as e:
        _fail(str(e))
    lines = [f"start user {out['start_user_target']:.2f} m/s -> stage user {out['stage_user_target']:.2f} m/s"]
    for r in out["runs"]:
        lines.append(
            f"  {r['kl_mode']:8s} beta={r['beta']:<5} KL last {r['kl_last']:.3f} max {r['kl_max']:.3f} "
            f"G start {r['G_start_user']:.3f} G stage {r['G_stage_user']:.3f} v {r['mean_velocity']:.2f}"
        )
    _emit(out, as_json, "\n".join(lines))


def _parse_overrides(items: list[str], option: str = "--set") -> dict:
    """field=value pairs; a value is JSON (number, true/false, null) or else a plain string."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"{option} wants field=value (e.g. c_lo=0.5), got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v.strip()
    return out


def _bank_config(items: list[str]):
    """BankConfig with ``--bank field=value`` overrides (unknown fields name the valid ones)."""
    from .config import BankConfig, from_dict

    return from_dict(BankConfig, _parse_overrides(items, "--bank"))


@app.command("run")
def run_cmd(
    task: str = TaskOpt,
    users: int = typer.Option(12, help="population size N"),
    feedback: str = typer.Option("oracle", help="oracle | noisy"),
    method: str = typer.Option("curripo", help=" | ".join(METHODS)),
    seed: int = typer.Option(0),
    profile: str = typer.Option("quick", "--profile", help="quick | quick-third | paper | tiny (experiments.PROFILES)"),
    out: Path = typer.Option(Path("runs"), "--out", help="results directory"),
    data_dir: Path | None = DataOpt,
    set_: list[str] = typer.Option([], "--set", help="traversal field=value (c_lo, beta, q, ...), repeatable"),
    bank: list[str] = typer.Option([], "--bank", help="BankConfig field=value (stop=plateau, ...), repeatable"),
    follow: list[str] = typer.Option(
        [], "--follow", help="reward models follow the policies: FollowConfig field=value (pairs_per_stage=80, ...)"
    ),
    tag: str = typer.Option("", help="suffix of the method name in results (e.g. -clo0.5)"),
    compute: str = typer.Option(
        "local",
        help="where the PPO runs go: local (this process) | ray (Ray tasks: a traversal's stages, the per-user runs; "
        "the cluster at CURRIPO_RAY_ADDRESS, else a local Ray). The results are the same bits on either",
    ),
    as_json: bool = JsonOpt,
):
    """Run one setting end to end and write its results JSON (resumes a killed run in the same --out)."""
    from .compute import default_compute
    from .experiments import run_setting

    if users < 1:
        _fail("--users must be >= 1")
    try:
        res = run_setting(
            task,
            users,
            feedback,
            method,
            seed,
            profile,
            out,
            data_dir,
            _parse_overrides(set_),
            tag,
            bank=_parse_overrides(bank, "--bank"),
            follow=_parse_overrides(follow, "--follow") if follow else None,
            compute=default_compute(compute),
        )
    except ValueError as e:
        _fail(str(e))
    if "targets" in res:  # random-order
        _emit(
            res,
            as_json,
            "\n".join(
                f"user {r['user']} target {r['target']:.2f}: order {r['order']} "
                f"G {r['G_random_order']:.3f} (CurriPO {r['curriculum']}: {r['G_curripo']:.3f})"
                for r in res["targets"]
            ),
        )
        return
    _emit(
        res,
        as_json,
        f"{res['method']} {res['task']} N={users} {feedback} seed {seed}: W_util {res['W_util']:.3f} "
        f"W_nash {res['W_nash']:.3f} W_egal {res['W_egal']:.3f}, {res['env_steps']:,} env steps, "
        f"{res['wall_time_s']:.0f} s",
    )


@app.command("transfer")
def transfer_cmd(
    out: Path = typer.Option(Path("runs/transfer"), "--out", help="results directory (resumes a killed run)"),
    seed: int = typer.Option(0),
    stage_steps: int = typer.Option(400_000, help="PPO env steps of every cell's stage"),
    variants: str = typer.Option("paper,beta0,plastic", help="comma-separated: paper | beta0 | plastic"),
    targets: str = typer.Option("1,2,3,4,5", help="comma-separated target users (m/s)"),
    running: str = typer.Option("1,2,3", help="comma-separated targets whose pi_0 stage is a running start"),
    pool_profile: str = typer.Option("paper", "--pool", help=f"pool profile: {' | '.join(POOL_PROFILES)}"),
    eval_episodes: int = typer.Option(10, help="ground-truth episodes per cell"),
    figure: Path | None = typer.Option(None, help="also draw the heatmaps (PNG) here"),
    data_dir: Path | None = DataOpt,
    as_json: bool = JsonOpt,
):
    """The transfer experiment: one stage per (start point, target user, stage variant); G after it."""
    from .transfer import TransferConfig, run_transfer, transfer_figure

    def floats(s: str) -> tuple[float, ...]:
        return tuple(float(x) for x in s.split(",") if x.strip())

    try:
        cfg = TransferConfig(
            seed=seed,
            stage_steps=stage_steps,
            variants=tuple(v.strip() for v in variants.split(",") if v.strip()),
            targets=floats(targets),
            running=floats(running),
            pool_profile=pool_profile,
            eval_episodes=eval_episodes,
        )
        res = run_transfer(cfg, out, data_dir, log=lambda m: typer.echo(m, err=True))
    except ValueError as e:
        _fail(str(e))
    if figure:
        transfer_figure(res, figure)
    if as_json:
        sys.stdout.write(json.dumps(res["grid"]) + "\n")
        return
    for v, g in res["grid"].items():
        typer.echo(f"{v}: G after one stage (rows: start, columns: target m/s {g['targets']})")
        for s, row in zip(g["starts"], g["G"]):
            typer.echo(f"  {s:>7} " + " ".join(f"{x:6.3f}" for x in row))


@app.command("report")
def report_cmd(
    directory: Path = typer.Argument(..., help="directory of results JSONs (curripo run --out)"),
    as_json: bool = JsonOpt,
):
    """Tables (paper's Tables 1, 2, 7 and welfare) in report.md and PNG figures, from the results present."""
    from .report import write_report

    try:
        res = write_report(directory)
    except ValueError as e:
        _fail(str(e))
    _emit(res, as_json, f"wrote {res['report']} ({res['runs']} runs, {len(res['figures'])} figures)")


@app.command("demo")
def demo(task: str = TaskOpt, users: int = typer.Option(12), data_dir: Path | None = DataOpt, as_json: bool = JsonOpt):
    """Load the paper pool (shipped with the package), fit a bank of scripted users on oracle labels, and print both."""
    from .pipeline import fit_population_bank
    from .pool import build_pool

    try:
        p = build_pool(task, "paper", data_dir, progress=_progress("pool"))
        res = fit_population_bank(task, users, "oracle", 0, "paper", data_dir, progress=_progress("bank"))
    except ValueError as e:
        _fail(str(e))
    out = {"pool": {"path": str(p.path), "segments": len(p.segments), "velocity": p.velocity_summary()}, "bank": res}
    lines = [
        f"pool: {len(p.segments)} segments at {p.path}",
        "  segment velocity min {min:.2f} median {median:.2f} max {max:.2f} m/s".format(**p.velocity_summary()),
        f"bank: {users} users, {res['seconds']:.1f} s, {res['below_90']} below 0.90 held-out accuracy",
    ]
    for u, (tgt, acc) in enumerate(zip(res["targets"], res["accuracy"])):
        lines.append(f"  user {u:3d} target {', '.join(f'{x:.2f}' for x in tgt)}  accuracy {acc:.3f}")
    _emit(out, as_json, "\n".join(lines))


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
