"""What a process keeps loaded between stages and requests: the resident cache (in practice, models).

One entry per slot (``"single"``, ``"multiview"``, ``"sam"``), found again when asked with the same
key (paths, device, dtype, options); a new key replaces the slot's entry. Each entry records its
size in bytes (measured by the caller: models/loading.py counts the parameters and buffers of a
pipeline's modules). A memory budget (``keep_gb``) bounds what stays: whenever the entries add up
to more, the least recently used ones are released first, except the one just built (it is in
use). The resident worker (job/resident.py) also releases everything after an idle timeout.

This module knows nothing of torch: releasing device memory is the ``release`` hook an entry was
stored with. :data:`RESIDENT` is the process's one cache; :func:`meshrefine_core.models.loading.cached`
is its door for models.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable, TypeVar

T = TypeVar("T")
GB = 1024**3
#: The budget when neither the job (``models.keep_gb``) nor the worker (``--keep-gb``) sets one:
#: SD 1.5 + the depth ControlNet + SAM in float32 (about 6 GB), or every model in float16.
DEFAULT_KEEP_GB = 8.0


@dataclass
class Entry:
    key: tuple
    obj: Any
    nbytes: int
    release: Callable[[], None] | None = None


@dataclass
class CacheStats:
    """Counters since the process started (a request's share is the difference of two snapshots)."""

    loads: int = 0  # entries built
    hits: int = 0  # entries found again
    evictions: int = 0  # entries released (budget, a new key, clear)

    def since(self, before: "CacheStats") -> "CacheStats":
        return CacheStats(self.loads - before.loads, self.hits - before.hits, self.evictions - before.evictions)


@dataclass
class ResidentCache:
    """Slots of built objects with sizes, least recently used first; ``keep_gb`` bounds their total."""

    keep_gb: float = DEFAULT_KEEP_GB
    stats: CacheStats = field(default_factory=CacheStats)
    _entries: "OrderedDict[str, Entry]" = field(default_factory=OrderedDict)
    _lock: threading.RLock = field(default_factory=threading.RLock)

    def get(
        self,
        slot: str,
        key: tuple,
        build: Callable[[], T],
        measure: Callable[[Any], int] = lambda obj: 0,
        release: Callable[[], None] | None = None,
    ) -> T:
        """``slot``'s object if it was built with ``key``, else ``build()``'s (stored, then the budget applied)."""
        with self._lock:
            held = self._entries.get(slot)
            if held is not None and held.key == key:
                self._entries.move_to_end(slot)
                self.stats.hits += 1
                return held.obj
            if held is not None:  # never two versions of a slot's models: drop the old one first
                self._drop(slot)
            obj = build()
            self._entries[slot] = Entry(key, obj, int(measure(obj)), release)
            self.stats.loads += 1
            self.fit(keep=slot)
            return obj

    def fit(self, keep: str | None = None) -> list[str]:
        """Release least recently used entries (never ``keep``) until the total is within ``keep_gb``;
        returns the released slots."""
        gone = []
        with self._lock:
            for slot in list(self._entries):
                if self.total_bytes() <= self.keep_gb * GB:
                    break
                if slot != keep:
                    self._drop(slot)
                    gone.append(slot)
        return gone

    def clear(self) -> list[str]:
        """Release every entry (the next use builds again); returns the released slots."""
        with self._lock:
            gone = list(self._entries)
            for slot in gone:
                self._drop(slot)
        return gone

    def total_bytes(self) -> int:
        return sum(e.nbytes for e in self._entries.values())

    def resident(self) -> dict[str, float]:
        """Slot → GB, least recently used first."""
        return {slot: round(e.nbytes / GB, 4) for slot, e in self._entries.items()}

    def _drop(self, slot: str) -> None:
        entry = self._entries.pop(slot)
        self.stats.evictions += 1
        release, entry.obj = entry.release, None
        del entry
        if release is not None:
            release()


#: The process's one cache (models/loading.py stores loaded pipelines here).
RESIDENT = ResidentCache()
