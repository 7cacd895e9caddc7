"""Prometheus metrics of one server: requests, errors, batch sizes, per-expert latencies.

Each app has its own ``CollectorRegistry`` (several apps in one process, as in tests, never clash).
Latencies are in seconds, as Prometheus names them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client import CONTENT_TYPE_LATEST as CONTENT_TYPE  # noqa: N811

__all__ = ["CONTENT_TYPE", "ServerMetrics"]

# From a pointer change (multi-LoRA, ~µs) to a cold disk swap or a routing LM call (~s).
_LATENCY_BUCKETS = (0.0001, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


class _RouteCacheCollector:
    """The engine's route cache, read at each scrape (its counters live in the engine)."""

    def __init__(self, cache: Any):
        self.cache = cache

    def collect(self) -> Any:
        s = self.cache.stats()
        hits = CounterMetricFamily("moira_route_cache_hits", "Instructions answered from the route cache.")
        hits.add_metric([], s["hits"])
        misses = CounterMetricFamily("moira_route_cache_misses", "Instructions the router had to route.")
        misses.add_metric([], s["misses"])
        size = GaugeMetricFamily("moira_route_cache_size", "Decisions held by the route cache.")
        size.add_metric([], s["size"])
        return [hits, misses, size]


class ServerMetrics:
    """The server's counters and histograms, and their text exposition.

    Args:
        route_cache: the engine's ``RouteCache`` (its hits and misses are exported), or None.
    """

    def __init__(self, route_cache: Any = None) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        if route_cache is not None:
            r.register(_RouteCacheCollector(route_cache))
        self.requests = Counter("moira_requests", "Requests served or refused.", ["transport", "endpoint"], registry=r)
        self.errors = Counter("moira_errors", "Requests answered with an error.", ["transport", "kind"], registry=r)
        self.batch_size = Histogram("moira_batch_size", "Episodes per engine batch.", buckets=_BATCH_BUCKETS, registry=r)
        self.route = Histogram("moira_route_seconds", "Routing time charged to a request.", ["expert"],
                               buckets=_LATENCY_BUCKETS, registry=r)
        self.switch = Histogram("moira_switch_seconds", "Expert switch time charged to a request.", ["expert"],
                                buckets=_LATENCY_BUCKETS, registry=r)
        self.infer = Histogram("moira_infer_seconds", "Batched forward pass a request took part in.", ["expert"],
                               buckets=_LATENCY_BUCKETS, registry=r)
        self.connections = Counter("moira_websocket_connections", "Websocket connections accepted.", registry=r)
        self.reloads = Counter("moira_pool_reloads", "Pool reloads, by outcome.", ["outcome"], registry=r)
        self.pool_version = Gauge("moira_pool_version", "The served pool's version (1, then one more per reload).",
                                  registry=r)
        self.pool_version.set(1)
        self._per_expert: dict[str, tuple[Any, Any, Any]] = {}

    def _children(self, expert: str) -> tuple[Any, Any, Any]:
        kids = self._per_expert.get(expert)
        if kids is None:  # labels() costs a lock and a dict lookup per call: once per expert is enough
            kids = self._per_expert[expert] = (self.route.labels(expert), self.switch.labels(expert),
                                               self.infer.labels(expert))
        return kids

    def observe_batch(self, results: Mapping[str, Any], n: int) -> None:
        """Record one engine batch (called by the batcher's worker)."""
        self.batch_size.observe(n)
        for res in results.values():
            t = res.timing
            route, switch, infer = self._children(res.expert)
            if res.routed:
                # A decision from the route cache is counted there (moira_route_cache_hits), not as routing.
                if "cached" not in res.decision.flags:
                    route.observe(t["route_ms"] / 1e3)
                switch.observe(t["switch_ms"] / 1e3)
            infer.observe(t["infer_ms"] / 1e3)

    def error(self, transport: str, err: BaseException | str) -> None:
        kind = err if isinstance(err, str) else type(err).__name__
        self.errors.labels(transport, kind).inc()

    def exposition(self) -> bytes:
        return generate_latest(self.registry)
