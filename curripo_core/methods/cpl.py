"""CPL (the paper's appendix, Baselines): behaviour cloning on the pool, then each user's contrastive
fine-tuning on its own labelled pool pairs (curripo_core/cpl.py); no reward model, no environment steps.
Each user is fine-tuned alone and served its own actor; the served-from-pool table reads the users' bank as for
every method."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from ..batched_mlp import BatchedMLP, MeanPolicy
from ..cpl import CPLConfig, behaviour_clone, fit_cpl, load_cpl, save_cpl
from ..fit_files import read_fit, saved_fit, write_fit
from .common import CPL_BC_FILE, Setting, fit_and_measure_by_user, measure_policies


def run(s: Setting) -> dict:
    """Behaviour cloning once (saved in the run's work directory), then each user's fine-tuning alone
    (fine-tuning users together is no faster on this CPU: docs/performance.md), each resumable (its state saved
    every ``save_every`` updates, its actor once) and measured as soon as it is fitted
    (methods.common.fit_and_measure_by_user), so a run resumes by user, and scripts/carry.py carries the cloned
    actor and the measured users into a later session."""
    if s.pool is None or s.prefs is None:
        raise ValueError("CPL learns from the users' labels: the setting must carry the pool and its labels")
    pool, prefs = s.pool, s.prefs
    cfg = CPLConfig(bc_steps=s.prof.cpl_bc_steps, steps=s.prof.cpl_steps)
    s.work.mkdir(parents=True, exist_ok=True)
    bc_path = s.work / CPL_BC_FILE
    clone: list = []

    def progress(phase: str, k: int, n: int, loss: float) -> None:
        s.log(f"CPL {phase} {k:,}/{n:,}: loss {loss:.4f}")

    def fit_user(u: int) -> tuple[MeanPolicy, float, float]:
        path = s.work / f"cpl_user_{u:03d}.safetensors"
        fit = saved_fit(path, load_cpl, cfg)
        if fit is None:
            if not clone:
                clone.append(_cloned(s, cfg, bc_path, progress))

            def user_progress(phase: str, k: int, n: int, loss: float) -> None:
                progress(f"user {u} {phase}", k, n, loss)

            fit = fit_cpl(
                pool, prefs, cfg, s.seed, state_path=s.work / f"cpl_fit_{u:03d}.pt", held_out=s.held_out,
                users=[u], bc=(clone[0], 0.0), progress=user_progress,
            )  # fmt: skip
            save_cpl(path, fit, cfg, {"user": u})
        s.log(f"CPL user {u}: held-out accuracy {fit.accuracy[0]:.3f}, fine-tuned in {fit.seconds:.0f}s")
        return MeanPolicy(fit.actors, 0), float(fit.accuracy[0]), fit.seconds

    cloned_before = bc_path.exists()  # a clone read back (a carried one): its seconds were spent earlier
    rows, earlier = fit_and_measure_by_user(s, {"cpl": asdict(cfg), "held_out": s.held_out}, fit_user)
    acc = [r["accuracy"] for r in rows]
    s.log(f"CPL: held-out accuracy mean {np.mean(acc):.3f} (min {np.min(acc):.3f})")
    bc_s = _bc_seconds(bc_path)
    fit_s = bc_s + sum(r["fit_s"] for r in rows)
    out = measure_policies(s, [], fit_s)
    out["config"] = {"cpl": asdict(cfg), "held_out": s.held_out}
    out["env_steps"] = 0  # offline: it never steps the environment
    out["cpl"] = {
        "held_out_accuracy": [round(float(a), 4) for a in acc],
        "fit_time_s": round(fit_s, 1),
        "bc_time_s": round(bc_s, 1),
    }
    out["earlier_s"] = round(earlier + (bc_s if cloned_before else 0.0), 1)
    return out


def _cloned(s: Setting, cfg: CPLConfig, path, progress) -> BatchedMLP:
    """The cloned actor: read from ``path``, or cloned (resumable) and written there with its seconds."""
    assert s.pool is not None  # (run checked it)
    if path.exists():
        tensors, fields = read_fit(path, "curripo.cpl-bc", "a CPL behaviour-cloning file")
        if CPLConfig(**fields["config"]) != cfg:
            raise ValueError(f"{path} was cloned with {fields['config']}, this run asks for {asdict(cfg)}")
        actor = BatchedMLP.from_config(fields["actor"])
        actor.load_state_dict(tensors)
        return actor
    s.log(f"CPL: {cfg.bc_steps:,} behaviour-cloning updates, then {cfg.steps:,} fine-tuning updates a user ...")
    actor, seconds = behaviour_clone(s.pool, cfg, s.seed, s.work / "cpl_bc_fit.pt", progress)
    write_fit(path, "curripo.cpl-bc", actor.state_dict(), actor=actor.config(), config=asdict(cfg),
              meta={"seconds": seconds})  # fmt: skip
    (s.work / "cpl_bc_fit.pt").unlink(missing_ok=True)
    return actor


def _bc_seconds(path) -> float:
    if not path.exists():
        return 0.0
    return float(read_fit(path, "curripo.cpl-bc", "a CPL behaviour-cloning file")[1]["meta"]["seconds"])
