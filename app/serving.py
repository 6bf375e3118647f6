"""Serving: assigned checkpoints loaded once and kept in an LRU keyed by checkpoint id; numpy inference."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

from curripo_core.policy import ServedPolicy, load_checkpoint


class PolicyCache:
    def __init__(self, capacity: int = 64, resolve: Callable[[str], Path] = Path):
        """``resolve``: a checkpoint's stored name -> a local file (``app.store.fetch``: from the artifact store
        when this process has no copy)."""
        self.capacity, self.resolve = capacity, resolve
        self._items: OrderedDict[int, ServedPolicy] = OrderedDict()
        self._lock = threading.Lock()
        self.loads = 0

    def peek(self, checkpoint_id: int) -> ServedPolicy | None:
        """The policy if it is loaded (memory alone: safe on the event loop), else None."""
        with self._lock:
            pol = self._items.get(checkpoint_id)
            if pol is not None:
                self._items.move_to_end(checkpoint_id)
            return pol

    def get(self, checkpoint_id: int, path: str) -> ServedPolicy:
        """The policy, read from its checkpoint (a stored name) on a miss (blocking: a worker thread)."""
        pol = self.peek(checkpoint_id)
        if pol is not None:
            return pol
        pol = ServedPolicy(load_checkpoint(self.resolve(path))[0])  # outside the lock: a slow read never blocks others
        with self._lock:
            self.loads += 1
            self._items[checkpoint_id] = pol
            self._items.move_to_end(checkpoint_id)
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)
        return pol
