"""The artifact store: the files that more than one process reads, kept in the database (``Artifact``), so that
API replicas and workers on other machines, each with a working directory of its own, read what one worker wrote.

A key is the file's path relative to the artifact directory (``traversals/t3/ckpt_0002.safetensors``), or
``pools/<file>`` relative to the data directory for a built pool. Each process's artifact directory is its local
copy: a writer publishes a finished file (``publish``) in the transaction of the rows that name it, so no
replica ever sees a row whose file it cannot get; a reader asks for a stored name (``fetch``) and gets a local
path, copied from the table on a miss and checked against its sha256. A row written before the store (an
absolute path) names a file on the machine that wrote it, and is read from there as before.
Why the database and not an object store or a shared disk: docs/decisions.md ("the artifact store").
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from contextlib import nullcontext
from pathlib import Path, PurePosixPath

from sqlalchemy import Engine
from sqlmodel import Session, col, select

from curripo_core.atomic import atomic_write_bytes

from .models import ARTIFACT_KEY_MAX, Artifact, utcnow
from .settings import Settings

log = logging.getLogger("curripo.store")

POOLS = "pools/"
"""The key prefix of a built pool (a file in data_dir/pools, beside the artifacts)."""

STATE = "state.json"
"""The one file whose bytes change under its key: a traversal's progress, rewritten after every stage."""


class ArtifactMissing(FileNotFoundError):
    """A stored name that is neither here nor in the artifact store."""


def _root(settings: Settings, key: str) -> Path:
    return settings.data_dir if key.startswith(POOLS) else settings.artifacts


def key_of(settings: Settings, path: str | os.PathLike) -> str:
    """The key of a file under this process's artifact directory (or its data directory's pools)."""
    p = Path(path).resolve()
    for root, prefix in ((settings.data_dir / "pools", POOLS), (settings.artifacts, "")):
        try:
            rel = p.relative_to(root.resolve())
        except ValueError:
            continue
        key = prefix + rel.as_posix()
        if len(key) > ARTIFACT_KEY_MAX:
            raise ValueError(f"{key!r} is longer than an artifact key can be ({ARTIFACT_KEY_MAX})")
        return key
    raise ValueError(f"{path} is outside the artifact directory {settings.artifacts}")


def local(settings: Settings, stored: str | os.PathLike) -> Path:
    """Where a stored name lives in this process: a key under its own roots; an absolute path (a row from before
    the store) as it is."""
    s = os.fspath(stored)
    if os.path.isabs(s):
        return Path(s)
    key = PurePosixPath(s)
    if ".." in key.parts:
        raise ValueError(f"{s!r} is not an artifact key")
    return _root(settings, s) / key


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _file_sha(path: Path) -> str:
    return _sha(path.read_bytes())


def publish(session: Session, settings: Settings, path: str | os.PathLike) -> str:
    """Put a finished file in the store under its key, in the caller's transaction (the caller commits, with the
    rows that name it); a key already holding these bytes is left alone (its sha256 compared, its bytes not
    read). One statement writes it (INSERT ... ON CONFLICT DO UPDATE, SQLite and PostgreSQL), so two workers
    publishing one key at once (a pool both built) never fail on it. Returns the key."""
    from sqlalchemy.dialects import postgresql, sqlite

    p = Path(path)
    key = key_of(settings, p)
    data = p.read_bytes()
    sha = _sha(data)
    if session.exec(select(Artifact.sha256).where(Artifact.key == key)).first() == sha:
        return key
    insert = postgresql.insert if session.get_bind().dialect.name == "postgresql" else sqlite.insert
    stmt = insert(Artifact).values(key=key, sha256=sha, size=len(data), data=data, created_at=utcnow())
    stmt = stmt.on_conflict_do_update(
        index_elements=["key"], set_={c: stmt.excluded[c] for c in ("sha256", "size", "data", "created_at")}
    )
    session.execute(stmt)
    return key


def publish_tree(session: Session, settings: Settings, directory: str | os.PathLike) -> list[str]:
    """Every finished file under ``directory`` (not a writer's temporary: names starting with a dot), as
    ``publish``; unchanged ones cost a hash each. Returns their keys."""
    d = Path(directory)
    files = sorted(f for f in d.rglob("*") if f.is_file() and not f.name.startswith(".")) if d.is_dir() else []
    return [publish(session, settings, f) for f in files]


def fetch(
    engine: Engine,
    settings: Settings,
    stored: str | os.PathLike,
    sha256: str | None = None,
    session: Session | None = None,
) -> Path:
    """A local path for a stored name: this process's copy when it is there (and holds ``sha256``, when given),
    else the store's bytes, checked against the sha256 the store holds (and ``sha256``), written there first.
    Blocking (a worker thread). ArtifactMissing when neither has it; ValueError when the bytes are damaged.
    ``session``: a request's own, read with it: a route that holds a pooled connection must not wait for a
    second one (enough such requests at once take the whole pool and wait on each other until its timeout)."""
    p = local(settings, stored)
    if p.is_file() and (sha256 is None or _file_sha(p) == sha256):
        return p
    if os.path.isabs(os.fspath(stored)):
        raise ArtifactMissing(f"{stored} is not on this machine (a row from before the artifact store)")
    key = PurePosixPath(os.fspath(stored)).as_posix()
    with nullcontext(session) if session is not None else Session(engine) as s:
        row = s.exec(select(Artifact.data, Artifact.sha256).where(col(Artifact.key) == key)).first()
        if row is None:
            raise ArtifactMissing(f"{key} is neither in {_root(settings, key)} nor in the artifact store")
        data, want = row
    got = _sha(data)
    if got != want or (sha256 is not None and got != sha256):
        raise ValueError(f"the artifact store's {key} is damaged: sha256 {got}, expected {sha256 or want}")
    atomic_write_bytes(p, data)
    return p


def stored_keys(engine: Engine, prefix: str, session: Session | None = None) -> dict[str, str]:
    """key -> sha256 of every stored artifact under ``prefix`` (no bytes read); ``session`` as for fetch."""
    like = prefix.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%"
    with nullcontext(session) if session is not None else Session(engine) as s:
        rows = s.exec(select(Artifact.key, Artifact.sha256).where(col(Artifact.key).like(like, escape="\\"))).all()
    return dict(rows)


def _wake_size(path: Path) -> int:
    try:
        return len(json.loads(path.read_text())["state"]["wake"])
    except (OSError, ValueError, KeyError, TypeError):
        return -1


def restore_tree(engine: Engine, settings: Settings, directory: str | os.PathLike) -> int:
    """Bring this process's copy of ``directory`` (a traversal's) up to the store: every stored file missing here,
    and the stored ``state.json`` when it holds more of the wake than the local one (another worker went further;
    a local copy ahead of the store, from a worker killed before it published, is kept). A local file of other
    bytes than the store's under the same key (a checkpoint, a probe) is a run that did not count: another worker
    ran that stage again and recorded its own. Then the store wins for every file, ``state.json`` included, and
    the local files it does not hold are removed (they build on that run; published later, they would replace
    what the rows name). Returns files written or removed."""
    d = Path(directory)
    prefix = key_of(settings, d).rstrip("/") + "/"
    stored = stored_keys(engine, prefix)
    here = (
        {key_of(settings, f): f for f in d.rglob("*") if f.is_file() and not f.name.startswith(".")}
        if d.is_dir()
        else {}
    )
    differ = {key for key, sha in stored.items() if key in here and _file_sha(here[key]) != sha}  # one hash a file
    diverged = any(not key.endswith("/" + STATE) for key in differ)
    n = 0
    for key, sha in stored.items():
        p = local(settings, key)
        if key in here:
            if key not in differ:
                continue
            if key.endswith("/" + STATE) and not diverged:
                with Session(engine) as s:
                    row = s.get(Artifact, key)
                    data = b"" if row is None else row.data
                theirs = p.with_name(f".{p.name}.store")
                atomic_write_bytes(theirs, data)
                if _wake_size(theirs) > _wake_size(p):
                    os.replace(theirs, p)
                    n += 1
                else:
                    theirs.unlink()
                continue
        fetch(engine, settings, key, sha)  # other bytes here: replaced at once (the store's are what the rows name)
        n += 1
    if diverged:
        for key, f in here.items():
            if key not in stored:
                log.warning("%s: removed, it followed a run of a stage that another worker recorded", key)
                f.unlink(missing_ok=True)  # another process restoring it too may have been first
                n += 1
    return n
