"""`curripo bench methods`: the offline methods' update rates (VPL, CPL, IPL) on the task's pool and a population's
labels, each user's updates batched (all users in one network or loop) against one user alone, and both against
the matrix-multiply rate this machine gets in the same run (one core, torch's own kernel on a
(4800 x 256) @ (256 x 256) product, the shape these networks multiply).

A rate is counted between the progress reports of a fit (after its set-up and before its final measurements),
so it times updates only. FLOPs are the networks' matrix products: 2 x rows x in x out a layer forward, three
times that with the backward pass; the biases, activations and the optimiser are left out, so the share of the
machine's rate is a lower bound."""

from __future__ import annotations

import os
import time

import torch

from .tasks import Task

__all__ = ["bench_methods", "matmul_rate"]


def matmul_rate(seconds: float = 2.0) -> float:
    """GFLOP/s of torch's matmul on (4800, 256) @ (256, 256), the rows x width the offline methods multiply."""
    x, w = torch.randn(4800, 256), torch.randn(256, 256)
    for _ in range(5):
        x @ w
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(20):
            x @ w
        n += 20
    return 2 * 4800 * 256 * 256 * n / (time.perf_counter() - t0) / 1e9


def _mlp_flops(rows: int, sizes: list[int], passes: float) -> float:
    return passes * 2 * rows * sum(i * o for i, o in zip(sizes[:-1], sizes[1:]))


def _rate(fit, every: int) -> float:
    """Seconds per update between the first and the last progress report of ``fit(cb)``, which reports every
    ``every`` updates."""
    stamps: list[float] = []
    fit(lambda *a: stamps.append(time.perf_counter()))
    if len(stamps) < 2:
        raise RuntimeError("the fit reported fewer than two progress points")
    return (stamps[-1] - stamps[0]) / ((len(stamps) - 1) * every)


def bench_methods(task: Task, users: int = 12, updates: int = 20, profile: str = "paper", data_dir=None,
                  seed: int = 0) -> dict:  # fmt: skip
    """The JSON of `curripo bench methods`: per method, user-updates/s batched and one user at a time, their
    ratio, GFLOP/s and its share of ``matmul_rate`` measured before and after."""
    from .cpl import CPLConfig, fit_cpl
    from .ipl import IPLConfig, fit_ipl
    from .pipeline import population_for
    from .pool import build_pool, replay_transitions
    from .users import TeacherConfig, make_preferences
    from .vpl import VPLConfig, fit_vpl

    pool = build_pool(task, profile, data_dir)
    seg = pool.segments
    prefs = make_preferences(population_for(pool, users, seed), seg, 400, "oracle", seed, TeacherConfig())
    one = type(prefs)(prefs.idx0[:1], prefs.idx1[:1], prefs.y[:1], prefs.y_oracle[:1])
    d, a, length = seg.obs.shape[-1], seg.act.shape[-1], seg.length
    nxt, term = replay_transitions(task, seg)
    limit_before = matmul_rate()
    k = updates  # updates between two reports; three reports: two intervals
    out: dict = {
        "task": task.name,
        "users": users,
        "updates_timed": 2 * k,
        "pool_segments": len(seg),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "torch_threads": torch.get_num_threads(),
    }

    ccfg = CPLConfig(bc_steps=1, steps=3 * k, save_every=k, warmup=1)
    c_rows = 2 * ccfg.batch * length
    c_flops = _mlp_flops(c_rows, [d, ccfg.hidden, ccfg.hidden, a], 3)
    icfg = IPLConfig(steps=3 * k, save_every=k)
    i_rows = 2 * icfg.pairs * length + icfg.replay
    h = icfg.hidden
    i_flops = (_mlp_flops(i_rows, [d + a, h, h, 1], 2 * 1 + 2 * 3)  # target twins fwd, twins fwd + bwd
               + _mlp_flops(i_rows, [d, h, h, 1], 3 + 1 + 1)  # V fwd + bwd, V(s'), V for the advantage
               + _mlp_flops(i_rows, [d, h, h, a], 3))  # fmt: skip  # actor fwd + bwd
    per_user = {
        "cpl": (lambda p, cb: fit_cpl(seg, p, ccfg, seed, progress=cb), c_flops),
        "ipl": (lambda p, cb: fit_ipl(seg, nxt, term, p, icfg, seed, progress=cb), i_flops),
    }
    for name, (fit, flops) in per_user.items():
        batched = _rate(lambda cb, fit=fit: fit(prefs, cb), k)
        alone = _rate(lambda cb, fit=fit: fit(one, cb), k)
        out[name] = {
            "user_updates_per_s_batched": round(users / batched, 2),
            "user_updates_per_s_one_user": round(1 / alone, 2),
            "batched_over_one_user": round(alone * users / batched, 3),
            "gflop_per_user_update": round(flops / 1e9, 3),
            "gflops_batched": round(flops * users / batched / 1e9, 1),
            "gflops_one_user": round(flops / alone / 1e9, 1),
        }
    vcfg = VPLConfig(steps=3 * k, save_every=k)
    v_rows = vcfg.batch_contexts * vcfg.context * 2 * length
    v_flops = _mlp_flops(v_rows, [d + a + vcfg.latent, vcfg.hidden, vcfg.hidden, vcfg.hidden, 1], 3) + _mlp_flops(
        vcfg.batch_contexts, [vcfg.context * (2 * length * (d + a) + 1), vcfg.hidden, vcfg.hidden, vcfg.hidden], 3
    )
    step = _rate(lambda cb: fit_vpl(seg, prefs, vcfg, seed, progress=cb), k)
    out["vpl"] = {  # one model for all users: a step reads every user's contexts alike
        "steps_per_s": round(1 / step, 2),
        "gflop_per_step": round(v_flops / 1e9, 3),
        "gflops": round(v_flops / step / 1e9, 1),
    }
    limit_after = matmul_rate()
    limit = max(limit_before, limit_after)
    out["matmul_gflops"] = {"before": round(limit_before, 1), "after": round(limit_after, 1)}
    for name in ("cpl", "ipl"):
        out[name]["share_of_matmul"] = round(out[name]["gflops_batched"] / limit, 3)
    out["vpl"]["share_of_matmul"] = round(out["vpl"]["gflops"] / limit, 3)
    out["hours_at_paper_counts"] = {  # N users, the paper's update counts
        "cpl_fine_tune_45k": round(45_000 * users / out["cpl"]["user_updates_per_s_batched"] / 3600, 2),
        "ipl_60k": round(60_000 * users / out["ipl"]["user_updates_per_s_batched"] / 3600, 2),
        "vpl_15k": round(15_000 / out["vpl"]["steps_per_s"] / 3600, 2),
    }
    return out
