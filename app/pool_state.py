"""The service's behaviour pool: loaded once per process from the core's cache, or reported not ready
(with the build job's progress) until the worker has built it."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from sqlalchemy import Engine, func
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session, col, select

from curripo_core.pool import Pool, load_pool, locate_pool, pool_path, resolve_profile, shipped_path
from curripo_core.queries import FIRST_SET, first_set
from curripo_core.tasks import get_task

from .jobs import enqueue
from .models import Job, Segment
from .settings import Settings
from .store import POOLS, ArtifactMissing, fetch

STORE_POLL_S = 1.0
"""How often a process without the pool asks the artifact store for it (a worker elsewhere may have built it)."""


@dataclass
class PoolInfo:
    ready: bool
    progress: float
    message: str
    failed: bool = False
    """its latest build job ended without a pool (failed; a restart queues it again)."""


class PoolState:
    def __init__(self, settings: Settings, engine: Engine | None = None):
        """``engine``: the database whose artifact store may hold the pool a worker on another machine built
        (None: this data directory and the package only)."""
        self.settings, self.engine = settings, engine
        self.task = get_task(settings.task)
        name, cfg = resolve_profile(settings.pool_profile)
        self.path = pool_path(self.task, cfg, settings.data_dir, name)
        """where this pool lives in the data directory (or would be built); the package may ship it instead"""
        self._pool: Pool | None = None
        self._lock = threading.Lock()
        self._segment_ids: list[int] | None = None
        self._first_set: list[tuple[int, int]] | None = None
        self._store_asked = -float("inf")

    @property
    def key(self) -> str:
        return self.path.stem

    def located(self):
        """The pool's file: the data directory's cache, else the package's shipped copy, else the artifact store's
        (a pool a worker built elsewhere, asked for at most every STORE_POLL_S); None if none has it."""
        found = locate_pool(self.task, self.settings.pool_profile, self.settings.data_dir)
        if found is None and self.engine is not None and time.monotonic() - self._store_asked >= STORE_POLL_S:
            self._store_asked = time.monotonic()
            try:
                found = fetch(self.engine, self.settings, POOLS + self.path.name)
            except ArtifactMissing:
                return None
        return found

    def shipped(self) -> bool:
        """Whether the package ships this pool (every process has it: nothing to put in the artifact store)."""
        _, cfg = resolve_profile(self.settings.pool_profile)
        return shipped_path(self.task, cfg, self.settings.pool_profile).exists()

    def exists(self) -> bool:
        """Whether the pool can be served (loads it on the first True, so later calls cost nothing)."""
        return self.get() is not None

    def get(self) -> Pool | None:
        """The loaded pool, loading it from disk on first use once it exists; None while not built."""
        if self._pool is None:
            with self._lock:
                found = self.located() if self._pool is None else None
                if found is not None:
                    self._pool = load_pool(self.task, found)
        return self._pool

    def info(self, session: Session) -> PoolInfo:
        """Ready, or how far its build job has got (its message, or why it failed)."""
        if self.exists():
            return PoolInfo(True, 1.0, "ready")
        job = session.exec(select(Job).where(Job.kind == "pool_build").order_by(col(Job.id).desc())).first()
        if job is None:
            return PoolInfo(False, 0.0, "no build job yet")
        msg = job.message or job.status
        if job.status == "failed":
            msg = f"the pool build failed: {(job.error or '').splitlines()[0] if job.error else 'unknown'}"
        return PoolInfo(False, float(job.progress), msg, failed=job.status in ("failed", "cancelled"))

    def ensure_build_job(self, engine: Engine) -> None:
        """On first start with no cached pool: queue its build (once)."""
        if self.exists():
            return
        with Session(engine) as s:
            pending = s.exec(
                select(Job).where(Job.kind == "pool_build", col(Job.status).in_(("queued", "running")))
            ).first()
            if pending is None:
                enqueue(s, "pool_build", {})

    def segment_ids(self, session: Session) -> list[int]:
        """Segment row ids in pool order, registering the pool's rows on first use; cached per process
        (the pool file never changes under a key), so a query draws without reading the table."""
        if self._segment_ids is None:
            pool = self.get()
            if pool is None:
                return []
            n = len(pool.segments)
            mine = (Segment.pool_key == self.key, col(Segment.checkpoint_id).is_(None))  # the pool's rows, no probe's
            have = session.exec(select(func.count()).select_from(Segment).where(*mine)).one()
            if have < n:
                known = set(session.exec(select(Segment.pool_index).where(*mine)).all())
                session.add_all(
                    [Segment(task=self.task.name, pool_key=self.key, pool_index=i) for i in range(n) if i not in known]
                )
                try:
                    session.commit()
                except IntegrityError:  # another process registered them first
                    session.rollback()
            ids = session.exec(select(col(Segment.id)).where(*mine).order_by(col(Segment.pool_index))).all()
            if len(ids) != n:
                raise RuntimeError(f"pool {self.key} has {n} segments but {len(ids)} rows")
            self._segment_ids = [i for i in ids if i is not None]  # primary keys: never NULL, all kept
        return self._segment_ids

    def first_set(self) -> list[tuple[int, int]]:
        """The pool's first pairs for a person with no model yet (queries.first_set over the pool's segments),
        as pool indices; cached per process like the ids (the pool never changes under a key)."""
        if self._first_set is None:
            pool = self.get()
            if pool is None:
                return []
            self._first_set = [(int(a), int(b)) for a, b in first_set(pool.segments.features, FIRST_SET)]
        return self._first_set

    def register_segments(self, session: Session) -> int:
        """Make sure every pool segment has its row (id <-> pool index); returns the segment count."""
        return len(self.segment_ids(session))
