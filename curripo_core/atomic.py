"""One way to write a file so that a reader, or a process killed mid-write, never sees half of it."""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path: str | os.PathLike, fsync: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same directory, same suffix, so writers that append a
    suffix such as ``np.savez`` keep the name); when the block ends normally it replaces ``path`` in
    one ``os.replace``, and when it raises it is removed and ``path`` is left as it was. The name is
    unique per process and thread, so concurrent writers never share a temporary file. With ``fsync``
    the temporary and then the directory are synced, so the new file also survives a power loss."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}-{threading.get_ident()}.tmp{path.suffix}")
    try:
        yield tmp
        if fsync:
            _fsync(tmp)
        os.replace(tmp, path)
        if fsync:
            _fsync(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


def temporaries(path: str | os.PathLike) -> list[Path]:
    """Temporaries of ``path`` left by writers killed mid-write (SIGKILL skips the clean-up)."""
    path = Path(path)
    return sorted(path.parent.glob(f".{path.stem}.*.tmp{path.suffix}"))


def _fsync(p: Path) -> None:
    fd = os.open(p, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_save_npz(path: str | os.PathLike, **arrays) -> Path:
    """``np.savez`` of ``arrays`` to ``path``, atomically."""
    import numpy as np

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return Path(path)


def atomic_save_safetensors(path: str | os.PathLike, tensors: dict, metadata: dict[str, str]) -> Path:
    """``tensors`` (all numpy arrays, or all torch tensors) and ``metadata`` as one safetensors file, atomically
    and byte-stable: safetensors writes its header's metadata in a hash map's order, which differs from one
    write to the next (the same policy saved four times gave four sha256s), so the header is written again
    with sorted keys. Equal contents give equal bytes, which the artifact store's sha256 and the test that
    a traversal on Ray writes the local wake file for file rely on."""
    import json

    first = next(iter(tensors.values()), None)
    if first is not None and type(first).__module__.startswith("torch"):
        from safetensors.torch import save
    else:
        from safetensors.numpy import save  # type: ignore[assignment]
    raw = save(tensors, metadata=metadata)
    n = int.from_bytes(raw[:8], "little")
    header = json.dumps(json.loads(raw[8 : 8 + n]), sort_keys=True, separators=(",", ":")).encode()
    header += b" " * (-len(header) % 8)  # the data stays 8-byte aligned, as safetensors writes it
    return atomic_write_bytes(path, len(header).to_bytes(8, "little") + header + raw[8 + n :])
