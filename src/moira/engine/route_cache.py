"""A bounded LRU of routing decisions, keyed by instruction text.

A fleet repeats its instructions ("pick up the cup" is asked every shift), and a router is a
deterministic function of the text for a fixed pool: its decision for a text it has seen is the one
it gave before. Routing costs an encoder pass per new text (the Meta-World pool's router on one CPU
core: ~19 ms for a text alone, ~6.5 ms per text in a batch of 64; batching cuts it, it does not
remove it) or an LM call (~0.1-1 s); a hit costs a dict lookup. A hit returns a copy of the stored
decision with ``latency_ms`` set to the lookup's own time and the flag ``"cached"``, so what a
caller reads as routing time is what routing took, and no two episodes share a mutable score map.

Only exact texts hit (after ``check_instruction``'s whitespace strip): a rephrasing is a new text and
is routed. Each call names the router state its decisions came from (``key``: the router object and
its settings); a call with another key empties the cache first, so a changed router or threshold
never answers with old decisions. The cache is bounded in entries and in bytes: a decision weighs
its text and its scores (two per expert), so a 10,000-expert pool or 4,000-character prompts keep
fewer decisions, never more memory than ``max_bytes``.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
from collections.abc import Callable, Hashable, Sequence

from moira.lru import LRU
from moira.types import RouteDecision

__all__ = ["DEFAULT_ROUTE_CACHE_BYTES", "RouteCache"]

#: The most memory the route cache takes by default.
DEFAULT_ROUTE_CACHE_BYTES = 64 * 1024 * 1024


class RouteCache:
    """At most ``capacity`` decisions (and ``max_bytes`` of them), least recently used evicted first.

    Args:
        capacity: how many distinct instructions to keep (at least 1).
        max_bytes: how much memory the kept texts and decisions may take.
    """

    def __init__(self, capacity: int, max_bytes: int = DEFAULT_ROUTE_CACHE_BYTES):
        if capacity < 1 or max_bytes < 1:
            raise ValueError(f"a route cache holds at least 1 decision, got capacity {capacity}, max_bytes {max_bytes}")
        self.capacity, self.max_bytes = int(capacity), int(max_bytes)
        self._items: LRU[str, RouteDecision] = LRU(capacity, weight=decision_bytes, max_weight=self.max_bytes)
        self._lock = threading.Lock()  # the counters and the key
        self._key: Hashable = None
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def route(self, texts: Sequence[str], route_batch: Callable[[list[str]], list[RouteDecision]],
              key: Hashable = None) -> list[RouteDecision]:
        """Decisions for ``texts``: stored ones where there are, else one ``route_batch`` call over the
        distinct new texts (each routed once, however often it repeats in ``texts``).

        Args:
            key: the router state ``route_batch`` decides with; another key than the last call's
                forgets every stored decision first.
        """
        with self._lock:
            if key != self._key:
                self._items.clear()
                self._key = key
        t0 = time.perf_counter()
        held = self._items.take(texts)
        hits = {t: _copy(d, (time.perf_counter() - t0) * 1e3) for t, d in held.items()}
        missing = [t for t in dict.fromkeys(texts) if t not in held]
        fresh: dict[str, RouteDecision] = {}
        if missing:
            fresh = dict(zip(missing, route_batch(missing), strict=True))
            with self._lock:
                if key == self._key:  # not cleared for another router meanwhile
                    self._items.put(fresh)
        n_hit = sum(t in hits for t in texts)
        with self._lock:
            self.hits += n_hit
            self.misses += len(texts) - n_hit
        return [hits[t] if t in hits else fresh[t] for t in texts]

    def lookup(self, text: str, key: Hashable = None) -> RouteDecision | None:
        """The stored decision for ``text`` made under ``key`` (a copy; counted as a hit), or None
        (nothing counted: the caller routes it, through ``route``)."""
        with self._lock:
            if key != self._key:
                return None
        t0 = time.perf_counter()
        held = self._items.take([text])
        if text not in held:
            return None
        with self._lock:
            self.hits += 1
        return _copy(held[text], (time.perf_counter() - t0) * 1e3)

    def clear(self) -> None:
        """Forget every decision (and the router state they were made under); the counters stay."""
        with self._lock:
            self._key = object()  # a decision a call in flight stores meanwhile is never answered
        self._items.clear()

    @property
    def nbytes(self) -> int:
        """The memory the kept decisions weigh."""
        return self._items.weight

    def stats(self) -> dict[str, int]:
        """Texts answered from the cache (hits) and texts that needed routing (misses; a text repeated
        within one call is routed once but counts at each place), and the decisions held."""
        with self._lock:
            return {"hits": self.hits, "misses": self.misses, "size": len(self._items), "capacity": self.capacity,
                    "bytes": self._items.weight, "max_bytes": self.max_bytes}


def _copy(d: RouteDecision, lookup_ms: float) -> RouteDecision:
    return dataclasses.replace(d, scores=dict(d.scores), probabilities=dict(d.probabilities), latency_ms=lookup_ms,
                               flags=(*d.flags, "cached"))


def decision_bytes(d: RouteDecision) -> int:
    """A decision's memory, as held in the cache: its text (as key and field) and its two score maps
    (the expert ids are the pool's own strings and not counted; each float is)."""
    floats = 24 * (len(d.scores) + len(d.probabilities))
    return (2 * sys.getsizeof(d.instruction) + sys.getsizeof(d.scores) + sys.getsizeof(d.probabilities) + floats
            + sys.getsizeof(d.raw_output or "") + 200)
