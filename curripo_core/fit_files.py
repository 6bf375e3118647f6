"""What the methods that learn from the labels themselves (VPL, CPL, IPL) share around their fits: the fitted
networks as one safetensors file with JSON fields, a resumable fit's saved state, and held-out accuracy by the
bank's rule (decided oracle pairs only; a tie counts as wrong)."""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .atomic import atomic_path, atomic_save_safetensors
from .data import Preferences

__all__ = ["decided_held_out", "fit_users", "pair_accuracy", "read_fit", "save_state", "saved_fit", "write_fit"]


def fit_users(prefs: Preferences, users: Sequence[int] | None) -> list[int]:
    """The rows of ``prefs`` a fit trains (all by default), checked: distinct, in range, at least one."""
    ids = list(range(prefs.n_users)) if users is None else [int(u) for u in users]
    if not ids or len(set(ids)) != len(ids) or not all(0 <= u < prefs.n_users for u in ids):
        raise ValueError(f"users must be distinct rows of the {prefs.n_users} users' labels, got {list(users or [])}")
    return ids


def saved_fit(path: Path, load: Callable[[Path], tuple[Any, Any, dict]], cfg: Any) -> Any | None:
    """The fit an earlier process saved at ``path`` (``load``: load_cpl, load_ipl), or None where there is none;
    a fit of another config than ``cfg`` is refused."""
    if not path.exists():
        return None
    fit, have, _ = load(path)
    if have != cfg:
        raise ValueError(f"{path} was fitted with {asdict(have)}, this run asks for {asdict(cfg)}")
    return fit


def write_fit(path: str | os.PathLike, fmt: str, tensors: dict[str, torch.Tensor], **fields: Any) -> None:
    """``tensors`` and ``fields`` (each JSON-encoded) as one safetensors file of format ``fmt``, atomically."""
    md = {"format": fmt, **{k: json.dumps(v) for k, v in fields.items()}}
    atomic_save_safetensors(path, {k: v.detach().contiguous() for k, v in tensors.items()}, md)


def read_fit(path: str | os.PathLike, fmt: str, what: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The tensors and decoded fields of a file :func:`write_fit` wrote; ValueError if it is not of ``fmt``."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        md = f.metadata() or {}
        if md.get("format") != fmt:
            raise ValueError(f"{path} is not {what} (format {md.get('format')!r})")
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open has no iterator)
    return tensors, {k: json.loads(v) for k, v in md.items() if k != "format"}


def save_state(path: str | os.PathLike, state: dict[str, Any]) -> None:
    """A resumable fit's state (torch.save), written atomically: a kill mid-write leaves the last one."""
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def decided_held_out(prefs: Preferences, held: np.ndarray, u: int) -> np.ndarray:
    """User u's held-out pairs whose oracle label is decided (finite and not 0.5): the pairs accuracy reads."""
    h = np.flatnonzero(held[u])
    yo = np.asarray(prefs.y_oracle[u, h], np.float64)
    return h[np.isfinite(yo) & (yo != 0.5)]


def pair_accuracy(diff: np.ndarray, y_oracle: np.ndarray) -> float:
    """The share of pairs whose score difference (second minus first) has the oracle's sign; a tie is wrong."""
    diff = np.asarray(diff)
    return float(np.mean(((diff > 0) == (np.asarray(y_oracle) > 0.5)) & (diff != 0)))
