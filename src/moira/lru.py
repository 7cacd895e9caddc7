"""A thread-safe bounded LRU map: what the route cache and the instruction-embedding cache keep.

Bounded by a number of entries and, optionally, by a total weight (e.g. the expert scores held);
least recently used entries go first. ``take`` reads many keys under one lock, so a concurrent
``put`` evicting them afterwards changes nothing for the caller.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable, Hashable, Iterable, Mapping
from typing import Any, Generic, TypeVar

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")

__all__ = ["LRU"]


class LRU(Generic[K, V]):
    """At most ``capacity`` entries (and ``max_weight`` total ``weight``), least recent evicted first.

    Args:
        capacity: how many entries to keep (at least 1).
        weight: an entry's weight (default: none counted).
        max_weight: the most total weight kept (with ``weight``).
    """

    def __init__(self, capacity: int, weight: Callable[[Any], int] | None = None, max_weight: int | None = None):
        if capacity < 1 or (max_weight is not None and max_weight < 1):
            raise ValueError(f"an LRU holds at least 1 entry, got capacity {capacity}, max_weight {max_weight}")
        self.capacity, self.max_weight = int(capacity), max_weight
        self._weight = weight if weight is not None else (lambda v: 0)
        self._items: collections.OrderedDict[K, V] = collections.OrderedDict()
        self._total = 0
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._items)

    @property
    def weight(self) -> int:
        """The total weight of the held entries."""
        with self._lock:
            return self._total

    def take(self, keys: Iterable[K]) -> dict[K, V]:
        """The held values of ``keys`` (each marked most recently used); absent keys are left out."""
        out: dict[K, V] = {}
        with self._lock:
            for k in keys:
                v = self._items.get(k)
                if v is not None:
                    self._items.move_to_end(k)
                    out[k] = v
        return out

    def put(self, items: Mapping[K, V]) -> None:
        """Insert or replace ``items`` as the most recent, then evict down to the bounds."""
        with self._lock:
            for k, v in items.items():
                old = self._items.pop(k, None)
                if old is not None:
                    self._total -= self._weight(old)
                self._items[k] = v
                self._total += self._weight(v)
            while self._items and (len(self._items) > self.capacity
                                   or (self.max_weight is not None and self._total > self.max_weight)):
                self._total -= self._weight(self._items.popitem(last=False)[1])

    def values(self) -> list[V]:
        """The held values, least recent first (a snapshot)."""
        with self._lock:
            return list(self._items.values())

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._total = 0
