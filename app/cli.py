"""The ``curripo`` command, assembled here (``build_cli``): the core's commands (pool, bank, bench, run,
transfer, report, demo; ``curripo_core.cli``, which knows nothing of the service) plus the service's:
``serve`` (API + supervised worker), ``worker`` (more workers), ``simulate`` (scripted users over HTTP)
and ``bench serve``."""

from __future__ import annotations

import contextlib
import logging
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from curripo_core import cli as core_cli

if TYPE_CHECKING:
    from .settings import Settings

__all__ = ["app", "build_cli"]


MAX_WORKERS = 64
"""the most worker processes one ``serve`` starts (each imports torch and holds a few hundred MB)."""


@contextlib.contextmanager
def settings_in_words() -> Iterator[None]:
    """A setting the service cannot use, raised in the block, exits 2 saying which and why, without a traceback
    and without echoing the value (a token is one)."""
    from pydantic import ValidationError

    from .settings import Settings, UnusableSettings

    try:
        yield
    except ValidationError as e:
        env = str(Settings.model_config.get("env_prefix", ""))
        why = "; ".join(f"{env}{'.'.join(map(str, err['loc'])).upper()}: {err['msg']}" for err in e.errors())
        typer.echo(f"error: the service's settings are not usable: {why}", err=True)
        raise typer.Exit(2) from None
    except UnusableSettings as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None


def settings_or_exit() -> Settings:
    """The service's settings, or exit 2 saying which one is wrong (settings_in_words)."""
    from .settings import get_settings

    with settings_in_words():
        return get_settings()
    raise AssertionError("unreachable")  # (settings_in_words exits)


def serve(
    host: str = typer.Option(None, help="bind address (default CURRIPO_HOST, 127.0.0.1)"),
    port: int = typer.Option(None, min=1, max=65535, help="port (default CURRIPO_PORT, 8000)"),
    workers: int = typer.Option(1, min=0, max=MAX_WORKERS, help="worker processes started beside the API (0: none)"),
    short_workers: int = typer.Option(
        1,
        min=0,
        max=MAX_WORKERS,
        help="workers beside those that run only reward-model training (a person's model never waits behind "
        "a traversal); none when --workers is 0",
    ),
):
    """Start the API (uvicorn) and its worker process(es), restarted when they die; migrations run first."""
    import uvicorn

    from .main import create_app, server_config
    from .supervisor import WorkerSupervisor

    quiet_libraries()
    st = settings_or_exit()
    st.keep_private()
    with settings_in_words():  # an admin_token file that holds no usable token: said before anything is made
        st.stored_admin_token()
    api = create_app(st)
    if api.state.admin_token_created:
        typer.echo(
            f"admin token (shown once; also in {st.data_dir / 'admin_token'}, mode 0600): {api.state.admin_token}",
            err=True,
        )
    # started by the app's lifespan (once the API is up) and stopped by it, before uvicorn re-raises SIGTERM
    api.state.workers = supervisor = WorkerSupervisor(
        workers, api.state.engine, st, short=short_workers if workers > 0 else 0
    )
    bind_host, bind_port = host or st.host, port or st.port

    class Announcing(uvicorn.Server):
        """Says where the service is once its socket is bound (not before: a port in use fails first)."""

        async def startup(self, sockets=None) -> None:
            await super().startup(sockets)
            if self.started:
                typer.echo(announcement(api, bind_host, bind_port), err=True)

    config = server_config(api, bind_host, bind_port)
    try:
        Announcing(config).run()
    finally:
        supervisor.stop()


def quiet_libraries() -> None:
    """The console says what the service does, not what its libraries do: Alembic's nine INFO lines of
    plugins and context at every start go (its warnings stay)."""
    logging.getLogger("alembic").setLevel(logging.WARNING)


def announcement(api, host: str, port: int) -> str:
    """The lines ``serve`` prints once it listens: where the API, the dashboard and the docs are, how a
    person gets a labelling link, and whether the behaviour pool is ready."""
    shown = "localhost" if host in ("127.0.0.1", "0.0.0.0", "::") else host
    base = f"http://{shown}:{port}"
    st = api.state.settings
    ready = api.state.pool.exists()
    pool = (
        f"behaviour pool {st.task} ({st.pool_profile}): ready"
        if ready
        else f"behaviour pool {st.task} ({st.pool_profile}): being built by the worker (GET /health shows progress)"
    )
    return "\n".join(
        [
            f"curripo listening on {base} (bound to {host}:{port})",
            f"  dashboard      {base}/dashboard   (paste the admin token)",
            f"  API docs       {base}/docs",
            f"  label link     GET {base}/users/<id>/label-link with the admin token: the page a person labels on",
            f"  {pool}",
        ]
    )


def worker(
    once: bool = typer.Option(False, help="exit when the queue is empty"),
    die_with_parent: bool = typer.Option(
        False,
        help="the kernel kills this worker when its parent exits "
        "(how `serve` starts it; a job it held resumes in the next worker)",
    ),
    lane: str = typer.Option("any", help="which jobs it claims: any, or short (reward-model training only)"),
):
    """Claim and run jobs (pool build, reward-model training, traversals) until stopped."""
    from .jobs import LANES

    if lane not in LANES:
        raise typer.BadParameter(f"one of {', '.join(LANES)}, not {lane!r}", param_hint="--lane")
    if die_with_parent:
        _die_with_parent()
    from .db import make_engine, upgrade
    from .executors import Executors
    from .jobs import work_loop
    from .pool_state import PoolState

    logging.basicConfig(level=logging.INFO, format="%(asctime)s worker %(message)s")
    quiet_libraries()
    st = settings_or_exit()
    st.keep_private()
    upgrade(st.db_url)
    engine = make_engine(st.db_url)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    work_loop(
        engine,
        Executors(st, engine, PoolState(st, engine)).table(),
        stop=stop,
        once=once,
        heartbeat_s=st.heartbeat_s,
        stale_s=st.stale_s,
        lane=lane,
        stall_s=st.job_stall_s,
        exit_on_stall=True,
    )


SIM_MAX_USERS, SIM_MAX_LABELS, SIM_MAX_JOIN = 1000, 10_000, 100
"""what one ``curripo simulate`` may create: every user and every label is a row in the service's database."""


def simulate_cmd(
    url: str = typer.Option("http://127.0.0.1:8000", help="the running service"),
    task: str = typer.Option(
        "hc-1d", help="the service's task (hc-1d, hc-2d, h-1d, h-2d): the users' profiles have one target per feature"
    ),
    users: int = typer.Option(12, help="scripted users"),
    feedback: str = typer.Option("oracle", help="oracle | noisy"),
    labels: int = typer.Option(200, help="labels per user"),
    seed: int = typer.Option(0),
    budget: int = typer.Option(0, help="traversal budget in env steps (0: the service default)"),
    stage_steps: int = typer.Option(0, help="env steps per stage (0: the service default)"),
    targets: str = typer.Option(
        None, help="users' target speeds: LO:HI (evenly spaced) or a comma list (default: sampled from --seed)"
    ),
    set_: list[str] = typer.Option([], "--set", help="traversal field=value (on_empty=closest, c_lo, ...), repeatable"),
    join: str = typer.Option(
        None,
        help="after the traversal, users who join at these target speeds (a comma list), one at a time while a "
        "second traversal runs: the seconds until each is served (onboarding), and its G against a fresh traversal",
    ),
    grow: bool = typer.Option(
        False,
        "--grow",
        help="with --join: also continue the first traversal's wake over everyone (POST /traversals "
        '{"continue": id}) and compare what it serves, and its env steps, with the fresh traversal\'s',
    ),
    query_strategy: str = typer.Option(
        None, help="how the users' pairs are chosen: active | uniform (default: the service's setting)"
    ),
    round_labels: int = typer.Option(
        0, help="label in rounds of this many pairs each, a training after each (0: all labels, then one training)"
    ),
    stage_labels: int = typer.Option(
        0,
        help="while the traversal runs, after each of its stages every user answers this many more pairs and all "
        "are trained again (the traversal reads the new models from its next round on); 0: no labels during it",
    ),
    admin_token: str = typer.Option(None, help="default: CURRIPO_ADMIN_TOKEN or data_dir/admin_token"),
    out: Path = typer.Option(None, "--out", help="also write the result JSON to this file"),
    as_json: bool = typer.Option(False, "--json"),
):
    """Scripted users over HTTP: label, train, traverse, then measure each served policy's satisfaction."""
    import json

    from curripo_core.queries import QUERY_STRATEGIES
    from curripo_core.tasks import get_task

    from .simulate import parse_targets, simulate

    if feedback not in ("oracle", "noisy"):
        typer.echo("error: --feedback must be oracle or noisy", err=True)
        raise typer.Exit(2)
    if not (1 <= users <= SIM_MAX_USERS and 2 <= labels <= SIM_MAX_LABELS and 0 <= seed < 2**31):
        typer.echo(
            f"error: --users must be in [1, {SIM_MAX_USERS}], --labels in [2, {SIM_MAX_LABELS}] "
            "and --seed in [0, 2^31)",
            err=True,
        )
        raise typer.Exit(2)
    try:
        tgt = None if targets is None else parse_targets(targets, users, get_task(task))
        joining = None if join is None else parse_targets(join, len(join.split(",")), get_task(task))
        if joining is not None and len(joining) > SIM_MAX_JOIN:
            raise ValueError(f"--join takes at most {SIM_MAX_JOIN} users, got {len(joining)}")
        if joining is not None and users + len(joining) > SIM_MAX_USERS:
            raise ValueError(f"--users and --join together create at most {SIM_MAX_USERS} users")
        if grow and joining is None:
            raise ValueError("--grow continues the wake for the users who join: give --join")
        if query_strategy is not None and query_strategy not in QUERY_STRATEGIES:
            raise ValueError(f"--query-strategy must be one of {', '.join(QUERY_STRATEGIES)}")
        if not 0 <= round_labels <= SIM_MAX_LABELS or not 0 <= stage_labels <= SIM_MAX_LABELS:
            raise ValueError(f"--round-labels and --stage-labels must be in [0, {SIM_MAX_LABELS}]")
        params = core_cli._parse_overrides(set_)
        if out is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
    except (KeyError, ValueError, OSError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e
    if stage_steps:
        params["stage_steps"] = stage_steps
    if admin_token is None:
        with settings_in_words():
            admin_token = settings_or_exit().ensure_admin_token()[0]
    token = admin_token
    try:
        res = simulate(
            url,
            token,
            task,
            users,
            feedback,
            labels,
            seed,
            budget or None,
            params,
            targets=tgt,
            join_targets=joining,
            grow=grow,
            query_strategy=query_strategy,
            round_labels=round_labels,
            stage_labels=stage_labels,
        )
    except (RuntimeError, ValueError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e
    if out is not None:
        from curripo_core.atomic import atomic_write_text

        atomic_write_text(out, json.dumps(res, indent=1) + "\n")
    if as_json:
        sys.stdout.write(json.dumps(res) + "\n")
        return

    def num(x) -> str:
        return "   -  " if x is None else f"{x:6.3f}"

    for u in res["per_user"]:  # rho: the service's agreement of C and G over the checkpoints (policy level)
        typer.echo(
            f"user {u['user_id']:4d} target {u['target']:.2f}: checkpoint {u['checkpoint_id']} "
            f"velocity {u['velocity']:5.2f}  competence {u['competence']:.3f}  G {u['G']:.3f}  "
            f"rho {num(u.get('rho'))}  "
            f"serve regret {num(u.get('serve_regret'))}  "
            f"held-out accuracy {num(u['accuracy_trace'][-1][1])}"
            + ("" if u["labels_to_90"] is None else f" (0.9 at {u['labels_to_90']} labels)")
        )
    typer.echo(
        f"W_util {res['W_util']:.3f}  W_nash {res['W_nash']:.3f}  W_egal {res['W_egal']:.3f}  "
        f"({res['stages']} stages, stop: {res['stop_reason']}, {res['env_steps']:,} env steps, "
        f"{res['wall_time_s']:.0f} s)"
    )
    if res.get("stop_detail"):
        warn = "WARNING: the traversal ran no stage; every user is served pi_0. " if res["stages"] == 0 else ""
        typer.echo(f"{warn}stop: {res['stop_detail']}")
    for j in res.get("joined", {}).get("users", []):
        o, f = j["onboarded"], j["fresh"]
        typer.echo(
            f"joined {j['user_id']:4d} target {j['target']:.2f}: served {j['seconds_to_act']:.1f} s after its last "
            f"label ({o['how']}{', a traversal running' if j['traversal_running'] else ''}): G {o['G']:.3f} "
            f"(velocity {o['velocity']:.2f}); a fresh traversal over everyone: G {f['G']:.3f} ({f['velocity']:.2f})"
        )
    for name in ("grown", "fresh"):
        w = res.get("joined", {}).get(name)
        if w:
            typer.echo(
                f"{name}: traversal {w['traversal_id']}"
                + (f" (from {w['continued_from']}, {w['inherited']} checkpoints kept)" if w["continued_from"] else "")
                + f", {w['stages']} stages, {w['env_steps']:,} env steps: joined users W_util "
                f"{w['joined_W']['W_util']:.3f}, first users W_util {w['first_W']['W_util']:.3f}"
            )
    ag = res.get("agreement")
    if ag:
        typer.echo(
            f"agreement of C with G over {ag['checkpoints']} checkpoints: mean rho {num(ag['mean'])}, "
            f"worst rho {num(ag['worst'])} (user {ag['worst_user']}), {ag['defined']} of "
            f"{len(ag['user_ids'])} defined; mean serve regret {num(ag['mean_serve_regret'])}"
        )


def bench_serve_cmd(
    seconds: float = typer.Option(15.0, help="seconds of load per endpoint"),
    concurrency: int = typer.Option(32, min=2, max=1024, help="concurrent keep-alive connections"),
    replicas: int = typer.Option(1, min=1, max=2, help="2: also /act on two API replicas at once"),
    as_json: bool = typer.Option(False, "--json"),
):
    """/act vs /health on loopback with a real assigned checkpoint: requests/s, p50, p99, ratio; two ceilings (a
    fixed answer under the same uvicorn and client: as an ASGI app, and inside the /act protocol); with
    --replicas 2, one replica against two."""
    import json

    from .bench_serve import bench_serve

    res = bench_serve(seconds, concurrency, replicas=replicas, log=lambda m: typer.echo(m, err=True))
    if as_json:
        sys.stdout.write(json.dumps(res) + "\n")
        return
    typer.echo(f"/act    {res['act_rps']:8.0f} req/s  p50 {res['act_p50_ms']:.2f} ms  p99 {res['act_p99_ms']:.2f} ms")
    typer.echo(
        f"/health {res['health_rps']:8.0f} req/s  p50 {res['health_p50_ms']:.2f} ms  p99 {res['health_p99_ms']:.2f} ms"
    )
    typer.echo(
        f"ratio act/health {res['ratio']:.2f}; "
        f"batched /act ({res['batch']} obs) {res['batch_actions_per_s']:.0f} actions/s"
    )
    for name, key in (("ceiling (ASGI)", "ceiling"), ("ceiling (protocol)", "ceiling_protocol")):
        typer.echo(
            f"{name:19s} {res[f'{key}_rps']:8.0f} req/s  p50 {res[f'{key}_p50_ms']:.2f} ms  "
            f"p99 {res[f'{key}_p99_ms']:.2f} ms  (/act at {res[f'act_of_{key}']:.2f} of it)"
        )
    if "replicas" in res:
        r = res["replicas"]
        typer.echo(
            f"replicas one {r['one_rps']:.0f} req/s (p99 {r['one_p99_ms']:.2f} ms), two {r['two_rps']:.0f} req/s "
            f"(p99 {r['two_p99_ms']:.2f} ms): {r['two_over_one']:.2f}x, the same actions"
        )


def bench_mixed_cmd(
    database_url: str = typer.Option(
        None, "--database-url", help="the service's database (default: a SQLite file in a temporary directory)"
    ),
    seconds: float = typer.Option(20.0, min=1.0, max=600.0, help="seconds of load"),
    timeout_s: float = typer.Option(10.0, min=0.5, max=120.0, help="a request not answered in this counts as hung"),
    as_json: bool = typer.Option(False, "--json"),
):
    """Readers, actors and labellers with real and bogus tokens at once against `curripo serve`: answers by
    status, hung requests, latencies per kind of client, and /health after the load."""
    import json

    from .bench_mixed import bench_mixed

    res = bench_mixed(database_url, seconds, timeout_s, log=lambda m: typer.echo(m, err=True))
    if as_json:
        sys.stdout.write(json.dumps(res) + "\n")
        return
    for kind, s in res["clients"].items():
        typer.echo(
            f"{kind:16s} {s['requests']:6d} requests  {s['statuses']}  5xx {s['5xx']}  hung {s['hung']}  "
            f"p50 {s['p50_ms']:.1f} ms  p99 {s['p99_ms']:.1f} ms  max {s['max_ms']:.1f} ms"
        )
    typer.echo(f"/health after the load: {res['health_after']}")


def _die_with_parent() -> None:
    """Linux prctl(PR_SET_PDEATHSIG, SIGKILL): uvicorn re-raises SIGTERM after its graceful shutdown, so
    `serve`'s own clean-up may never run; the kernel then still takes its workers down."""
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1
    except OSError:  # not Linux: serve's finally block is the only clean-up
        pass


def build_cli() -> typer.Typer:
    """The full ``curripo`` command: a new Typer holding the core's commands and groups (the core's own
    objects are read, never changed) and the service's, declared here."""
    cli = typer.Typer(add_completion=False, no_args_is_help=True, help=core_cli.app.info.help)
    cli.registered_commands.extend(core_cli.app.registered_commands)
    for group in core_cli.app.registered_groups:
        if group.name != "bench":
            cli.registered_groups.append(group)
    bench = typer.Typer(no_args_is_help=True, help=core_cli.bench_app.info.help)
    bench.registered_commands.extend(core_cli.bench_app.registered_commands)
    bench.command("serve")(bench_serve_cmd)
    bench.command("mixed")(bench_mixed_cmd)
    cli.add_typer(bench, name="bench")
    cli.command("serve")(serve)
    cli.command("worker")(worker)
    cli.command("simulate")(simulate_cmd)
    return cli


app = build_cli()


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
