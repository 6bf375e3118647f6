"""/act answered in the ASGI app against inside the protocol, same code otherwise (docs/performance.md, 2026-12-22).

A served service is prepared by ``bench_serve.served_service`` in a kept directory; then, twice each, alternating,
the app is served from that directory by one uvicorn process as ``serve`` configures it (``server_config``), with
``http="httptools"`` (uvicorn's own protocol: every /act an ASGI call, answered by ``ActFastPath``) or with
``ActProtocol`` (the default), and driven by ``bench_serve``'s client, 32 connections, 8 s. Printed per run:
requests/s, p99, the server's CPU time per request from /proc (user and system), and the time per request inside
``fast_answer`` (the answer itself: token, assignment, body, inference, encoding), timed in the server.
Run: ``.venv/bin/python docs/runs/issue21/act_layers.py`` with nothing else running.
"""

import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import uvloop

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
TICK = os.sysconf("SC_CLK_TCK")


def server(data_dir: str, admin: str, port: int, layer: str) -> None:
    import uvicorn

    import app.api.act as act
    from app.main import create_app, server_config
    from app.settings import Settings

    spent = {"s": 0.0, "n": 0}
    inner = act.fast_answer

    def timed(*a):
        t = time.perf_counter()
        out = inner(*a)
        spent["s"] += time.perf_counter() - t
        spent["n"] += 1
        return out

    act.fast_answer = timed
    signal.signal(signal.SIGUSR1, lambda *_: print(json.dumps(spent), flush=True))
    api = create_app(Settings(data_dir=Path(data_dir), pool_profile="tiny", admin_token=admin))
    extra = {"http": "httptools"} if layer == "asgi" else {}
    uvicorn.Server(server_config(api, "127.0.0.1", port, **extra)).run()


def cpu_s(pid: str) -> tuple[float, float]:
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return int(f[11]) / TICK, int(f[12]) / TICK


def main() -> None:
    import app.bench_serve as bs

    kept = tempfile.mkdtemp()

    class Kept:  # served_service's TemporaryDirectory, kept: the servers below read it
        def __enter__(self):
            return kept

        def __exit__(self, *exc):
            return False

    bs.tempfile.TemporaryDirectory = lambda: Kept()  # type: ignore[assignment,misc]
    with bs.served_service() as svc:
        pass
    obs = np.random.default_rng(0).standard_normal(svc.obs_dim).round(4).tolist()
    req = bs._request("POST", f"/users/{svc.user_id}/act", svc.token, {"observation": obs})
    for rep in range(2):
        for layer in ("asgi", "protocol"):
            port = bs._free_port()
            args = [sys.executable, __file__, "server", kept, svc.admin, str(port), layer]
            p = subprocess.Popen(args, stdout=subprocess.PIPE, text=True)
            try:
                for _ in range(100):
                    if f":{port} " in subprocess.run(["ss", "-ltn"], capture_output=True, text=True).stdout:
                        break
                    time.sleep(0.2)
                uvloop.run(bs._load(port, req, 4, 1.0))  # warm: the caches filled by the route's first answer
                os.kill(p.pid, signal.SIGUSR1)
                before = json.loads(p.stdout.readline())
                listing = subprocess.run(["ss", "-ltnp"], capture_output=True, text=True).stdout
                pid = next(re.search(r"pid=(\d+)", x).group(1) for x in listing.splitlines() if f":{port} " in x)
                c0 = cpu_s(pid)
                s = bs._summary(*uvloop.run(bs._load(port, req, 32, 8.0)), 8.0)
                c1 = cpu_s(pid)
                os.kill(p.pid, signal.SIGUSR1)
                after = json.loads(p.stdout.readline())
            finally:
                p.kill()
            n = s["requests"]
            fa = (after["s"] - before["s"]) / max(after["n"] - before["n"], 1)
            print(
                f"{layer:8s} run {rep + 1}: {s['rps']:6.0f} req/s  p99 {s['p99_ms']:.2f} ms  server CPU per request "
                f"{1e6 * (c1[0] - c0[0] + c1[1] - c0[1]) / n:.0f} us (user {1e6 * (c1[0] - c0[0]) / n:.0f}, "
                f"system {1e6 * (c1[1] - c0[1]) / n:.0f}); in fast_answer {1e6 * fa:.0f} us  errors {s['errors']}"
            )


if __name__ == "__main__":
    if sys.argv[1:2] == ["server"]:
        server(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5])
    else:
        main()
