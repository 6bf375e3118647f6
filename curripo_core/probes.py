"""A traversal's stored probe segments: every checkpoint's probe rollouts (obs, act, features, qpos, alive) as
``probes/probe_WWWW.npz`` in the traversal's directory, so that any reward model can read the wake again
without a rollout (a following ruler's refit; a user who joins after the traversal, served by Eq. serve
over the stored segments: the service's onboarding; a person asked about the gaits the traversal produced,
replayed on screen from their qpos). Probes stored before qpos was kept load with ``qpos`` None."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from .atomic import atomic_save_npz
from .data import Segments

PROBE_DIR = "probes"


def probe_path(out_dir: str | os.PathLike, index: int) -> Path:
    return Path(out_dir) / PROBE_DIR / f"probe_{index:04d}.npz"


def save_probe(out_dir: str | os.PathLike, index: int, seg: Segments, alive: np.ndarray) -> Path:
    extra = {} if seg.qpos is None else {"qpos": seg.qpos}
    return atomic_save_npz(
        probe_path(out_dir, index), obs=seg.obs, act=seg.act, features=seg.features, alive=alive, **extra
    )


def load_probe(out_dir: str | os.PathLike, index: int) -> tuple[Segments, np.ndarray]:
    """Checkpoint ``index``'s probe segments and their alive flags (FileNotFoundError if never stored)."""
    with np.load(probe_path(out_dir, index)) as z:
        qpos = z["qpos"] if "qpos" in z.files else None
        return Segments(z["obs"], z["act"], z["features"], qpos), z["alive"]


def probe_index(name: str) -> int | None:
    """The wake index of a probe file's name (``probe_0003.npz`` -> 3; a path's last part is read), else None."""
    m = re.fullmatch(r"probe_(\d{4})\.npz", name.rsplit("/", 1)[-1])
    return None if m is None else int(m.group(1))


def stored_indices(out_dir: str | os.PathLike) -> list[int]:
    """The wake indices whose probes are stored, in order."""
    d = Path(out_dir) / PROBE_DIR
    found = (probe_index(p.name) for p in d.iterdir()) if d.is_dir() else ()
    return sorted(i for i in found if i is not None)


def wake_competence(
    bank, stats, out_dir: str | os.PathLike, indices: list[int], members: int = 1, kappa: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. comp of every checkpoint ``indices`` for every user of ``bank``, read from the stored probes
    (one batched reward-model pass per checkpoint, no rollout), and its standard errors: (W, N) each."""
    from .traversal import segment_competence

    rows, ses = [], []
    for w in indices:
        seg, alive = load_probe(out_dir, w)
        comp, se = segment_competence(bank, stats, seg.obs, seg.act, alive, members, kappa)
        rows.append(comp)
        ses.append(se)
    if not rows:
        return np.zeros((0, 0)), np.zeros((0, 0))
    return np.stack(rows), np.stack(ses)


def copy_probes(src: str | os.PathLike, dst: str | os.PathLike, indices: list[int]) -> None:
    """The stored probes ``indices`` of one traversal's directory into another's (a continued wake keeps
    its inherited checkpoints' segments beside its own), each written atomically."""
    for w in indices:
        seg, alive = load_probe(src, w)
        save_probe(dst, w, seg, alive)
