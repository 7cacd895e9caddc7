"""A bounded LRU of routing decisions, keyed by instruction text.

A fleet repeats its instructions ("pick up the cup" is asked every shift), and a router is a
deterministic function of the text for a fixed pool: its decision for a text it has seen is the one
it gave before. Routing costs an encoder pass per new text (the Meta-World pool's router on one CPU
core: ~19 ms for a text alone, ~6.5 ms per text in a batch of 64; batching cuts it, it does not
remove it) or an LM call (~0.1-1 s); a hit costs a dict lookup. A hit returns the stored decision with ``latency_ms`` set to the lookup's own time and
the flag ``"cached"``, so what a caller reads as routing time is what routing took.

Only exact texts hit (after ``check_instruction``'s whitespace strip): a rephrasing is a new text and
is routed. The cache never outlives its engine and assumes the router's settings (threshold, top-k)
stay as they were; whoever changes them while serving calls ``clear()``. Decisions of a large pool
are large (every expert's score, twice), so the cache also keeps at most ``max_scores`` scores in
all: with 10,000 experts that is 100 decisions, not ``capacity``.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Sequence

from moira.lru import LRU
from moira.types import RouteDecision

__all__ = ["RouteCache"]


class RouteCache:
    """At most ``capacity`` decisions (and ``max_scores`` scores), least recently used evicted first.

    Args:
        capacity: how many distinct instructions to keep (at least 1).
        max_scores: how many expert scores and probabilities the kept decisions may hold in all.
    """

    def __init__(self, capacity: int, max_scores: int = 2_000_000):
        if capacity < 1 or max_scores < 1:
            raise ValueError(f"a route cache holds at least 1 decision, got capacity {capacity}, max_scores {max_scores}")
        self.capacity, self.max_scores = int(capacity), int(max_scores)
        self._items: LRU[str, RouteDecision] = LRU(capacity, weight=_size, max_weight=max_scores)
        self._lock = threading.Lock()  # the counters
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def route(self, texts: Sequence[str], route_batch: Callable[[list[str]], list[RouteDecision]]) -> list[RouteDecision]:
        """Decisions for ``texts``: stored ones where there are, else one ``route_batch`` call over the
        distinct new texts (each routed once, however often it repeats in ``texts``)."""
        t0 = time.perf_counter()
        held = self._items.take(texts)
        lookup_ms = (time.perf_counter() - t0) * 1e3
        hits = {t: dataclasses.replace(d, latency_ms=lookup_ms, flags=(*d.flags, "cached")) for t, d in held.items()}
        missing = [t for t in dict.fromkeys(texts) if t not in held]
        fresh: dict[str, RouteDecision] = {}
        if missing:
            fresh = dict(zip(missing, route_batch(missing), strict=True))
            self._items.put(fresh)
        n_hit = sum(t in hits for t in texts)
        with self._lock:
            self.hits += n_hit
            self.misses += len(texts) - n_hit
        return [hits[t] if t in hits else fresh[t] for t in texts]

    def clear(self) -> None:
        """Forget every decision (after changing the router's settings); the counters stay."""
        self._items.clear()

    def stats(self) -> dict[str, int]:
        """Texts answered from the cache (hits) and texts that needed routing (misses; a text repeated
        within one call is routed once but counts at each place), and the decisions held."""
        with self._lock:
            return {"hits": self.hits, "misses": self.misses, "size": len(self._items), "capacity": self.capacity}


def _size(d: RouteDecision) -> int:
    return len(d.scores) + len(d.probabilities)
