"""Where a segment row's arrays live (issue 19 part 1: a person is asked about the gaits the traversal produced):
a pool segment in the loaded pool, a probe segment in its checkpoint's stored probe file
(``probes/probe_WWWW.npz`` in its traversal's directory). No web imports: the worker and the request handlers
both read segments through here."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sqlalchemy import Engine, func
from sqlmodel import Session, col, select

from curripo_core.data import Segments
from curripo_core.probes import PROBE_DIR, load_probe, probe_index, probe_path, stored_indices

from .models import Checkpoint, Segment
from .pool_state import PoolState
from .settings import Settings
from .store import fetch, key_of, stored_keys

PROBE_CACHE = 32
"""probe files kept loaded per process (each a few hundred segments: about 1 MB)."""


def stored_probes(
    engine: Engine | None, settings: Settings, traversal_id: int, session: Session | None = None
) -> set[int]:
    """The wake indices of traversal ``traversal_id`` whose probe segments are stored: in the artifact store
    (wherever the worker that ran it was), or in this process's directory (a traversal from before the store).
    ``session``: a request's own, read with it (store.fetch)."""
    d = settings.traversal_dir(traversal_id)
    here = set(stored_indices(d))
    if engine is None:
        return here
    found = (probe_index(k) for k in stored_keys(engine, key_of(settings, d / PROBE_DIR) + "/", session))
    return here | {i for i in found if i is not None}


@dataclass(frozen=True)
class SegmentSet:
    """The pool's segments, then probe segments: what a training fits on and a prepared list is drawn from."""

    segments: Segments
    ids: list[int]
    """segment row id of each of ``segments``, in order (pool order first)."""
    index: dict[int, int]
    """segment row id -> its place in ``segments``."""


def segment_ref(seg: Segment) -> str:
    """A segment's short name in a cache key: its pool index, or c<checkpoint>p<probe index>."""
    return str(seg.pool_index) if seg.checkpoint_id is None else f"c{seg.checkpoint_id}p{seg.probe_index}"


class SegmentSource:
    def __init__(self, settings: Settings, pool: PoolState, engine: Engine | None = None):
        """``engine``: the database whose artifact store holds the probe files of traversals run elsewhere."""
        self.settings, self.pool, self.engine = settings, pool, engine
        self._probes: OrderedDict[tuple[int, int], Segments] = OrderedDict()
        self._lock = threading.Lock()

    def probe(self, traversal_id: int, wake_index: int, session: Session | None = None) -> Segments:
        """A checkpoint's stored probe segments (cached; the files never change once written); ``session``: a
        request's own, read with it (store.fetch)."""
        key = (traversal_id, wake_index)
        with self._lock:
            if key in self._probes:
                self._probes.move_to_end(key)
                return self._probes[key]
        d = self.settings.traversal_dir(traversal_id)
        if self.engine is not None:  # a copy here first, from the store, if a worker elsewhere wrote it
            fetch(self.engine, self.settings, key_of(self.settings, probe_path(d, wake_index)), session=session)
        seg, _alive = load_probe(d, wake_index)
        with self._lock:
            self._probes[key] = seg
            while len(self._probes) > PROBE_CACHE:
                self._probes.popitem(last=False)
        return seg

    def _probe_places(self, session: Session, segs: Iterable[Segment]) -> dict[int, tuple[int, int]]:
        """checkpoint id -> (traversal id, wake index) for the probe segments among ``segs``."""
        cks = {s.checkpoint_id for s in segs if s.checkpoint_id is not None}
        if not cks:
            return {}
        rows = session.exec(
            select(Checkpoint.id, Checkpoint.traversal_id, Checkpoint.wake_index).where(col(Checkpoint.id).in_(cks))
        ).all()
        return {c: (t, w) for c, t, w in rows if c is not None}

    def take(self, session: Session, segs: list[Segment]) -> Segments:
        """The arrays of ``segs`` (rows of the loaded pool, pool or probe), in that order. KeyError naming a
        segment of another pool; FileNotFoundError for a probe file that is gone."""
        pool = self.pool.get()
        if pool is None:
            raise RuntimeError("the behaviour pool is not loaded yet")
        places = self._probe_places(session, segs)
        groups: dict[tuple[int, int] | None, list[int]] = {}  # source (None: the pool) -> places in ``segs``
        for j, s in enumerate(segs):
            if s.pool_key != self.pool.key:
                raise KeyError(f"segment {s.id} is of pool {s.pool_key}, not the loaded {self.pool.key}")
            groups.setdefault(None if s.checkpoint_id is None else places[s.checkpoint_id], []).append(j)
        parts, order = [], []
        for src, js in groups.items():
            rows = np.array([segs[j].pool_index if src is None else segs[j].probe_index for j in js], np.int64)
            parts.append((pool.segments if src is None else self.probe(*src, session=session)).take(rows))
            order += js
        out = _concat(parts)
        return out.take(np.argsort(np.array(order), kind="stable")) if len(parts) > 1 else out

    def newest_probe_rows(self, session: Session) -> list[Segment]:
        """The probe segments of the newest traversal that registered any on the loaded pool (its alive probe
        segments, every checkpoint of its wake): the gaits a person can be asked about next."""
        newest = session.exec(
            select(func.max(Checkpoint.traversal_id))
            .join(Segment, col(Segment.checkpoint_id) == Checkpoint.id)
            .where(Segment.pool_key == self.pool.key)
        ).one()
        if newest is None:
            return []
        return list(
            session.exec(
                select(Segment)
                .join(Checkpoint, col(Checkpoint.id) == Segment.checkpoint_id)
                .where(Checkpoint.traversal_id == newest, Segment.pool_key == self.pool.key)
                .order_by(col(Segment.id))
            ).all()
        )

    def segment_set(self, session: Session, probe_ids: Iterable[int] = ()) -> SegmentSet:
        """The loaded pool's segments, then the newest traversal's probe segments (newest_probe_rows), then any
        other probe segments ``probe_ids`` of this pool (those a training's labels name), each once; probe
        segments whose file is gone (a traversal directory removed by hand) are left out, and so are labels on
        them."""
        pool = self.pool.get()
        if pool is None:
            raise RuntimeError("the behaviour pool is not loaded yet")
        ids = list(self.pool.segment_ids(session))
        probes = self.newest_probe_rows(session)
        have = {pk for s in probes if (pk := s.id) is not None}
        more = sorted(set(probe_ids) - have)
        if more:
            probes += list(
                session.exec(
                    select(Segment)
                    .where(col(Segment.id).in_(more), col(Segment.checkpoint_id).is_not(None))
                    .where(Segment.pool_key == self.pool.key)
                    .order_by(col(Segment.id))
                ).all()
            )
        places = self._probe_places(session, probes)
        stored = {t: stored_probes(self.engine, self.settings, t) for t in {t for t, _ in places.values()}}
        files = {c: w in stored[t] for c, (t, w) in places.items()}
        probes = [p for p in probes if p.checkpoint_id is not None and files.get(p.checkpoint_id, False)]
        seg = pool.segments if not probes else _concat([_core(pool.segments), self.take(session, probes)])
        ids += [int(s.id) for s in probes if s.id is not None]
        return SegmentSet(seg, ids, {sid: i for i, sid in enumerate(ids)})

    def register_probes(self, session: Session, checkpoint: Checkpoint, out_dir: Path) -> int:
        """Rows for the alive probe segments of ``checkpoint`` (stored in ``out_dir``, its traversal's
        directory), in the caller's transaction; none when its probes were stored without qpos (nothing to
        replay on screen) or not at all. Idempotent. Returns the rows added."""
        try:
            seg, alive = load_probe(out_dir, checkpoint.wake_index)
        except FileNotFoundError:
            return 0
        if seg.qpos is None:
            return 0
        known = set(session.exec(select(Segment.probe_index).where(Segment.checkpoint_id == checkpoint.id)).all())
        rows = [
            Segment(task=self.pool.task.name, pool_key=self.pool.key, checkpoint_id=checkpoint.id, probe_index=int(i))
            for i in np.flatnonzero(alive)
            if int(i) not in known
        ]
        session.add_all(rows)
        return len(rows)


def _core(s: Segments) -> Segments:
    """The arrays every segment has (a pool's extra columns, source and start state, are the pool's alone)."""
    return Segments(s.obs, s.act, s.features, s.qpos)


def _concat(parts: list[Segments]) -> Segments:
    if len(parts) == 1:
        return _core(parts[0])
    qpos = None if any(p.qpos is None for p in parts) else np.concatenate([p.qpos for p in parts])
    return Segments(
        np.concatenate([p.obs for p in parts]),
        np.concatenate([p.act for p in parts]),
        np.concatenate([p.features.astype(np.float32) for p in parts]),
        qpos,
    )
