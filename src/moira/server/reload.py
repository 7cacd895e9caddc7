"""A running server grows without a restart: reload its pool from where it came from.

``POST /v1/pool/reload`` (authenticated) and SIGHUP to ``moira serve`` both run
:meth:`PoolReloader.reload` on the scheduler's control worker:

1. the manifest is read and validated again (``moira pools add-expert`` wrote it atomically);
2. the router is rebuilt over the new pool, with its calibration (``make_router``);
3. the new experts' adapters are loaded into the running regime (``add_experts``: all or none);
4. the engine swaps to the new router and pool (the route cache is emptied: no old decision answers);
5. experts that left the pool are dropped once no live episode runs on them (kept until then);
6. an expert whose weights changed (same id, another adapter) is served with the new weights when
   no live episode runs on it; while one does, the reload is refused.

Live episodes keep their expert and no connection drops: an episode holds its decision, and its
expert stays served. Any failure leaves the old pool serving exactly as before and is answered with
its reason (a manifest that does not validate, a bad adapter, another backbone, an expert whose
weights changed under a live episode). Each successful reload bumps the pool's ``version``
(``/healthz``, ``/metrics``).

Usage::

    reloader = PoolReloader(engine, PoolSource("my-pool/pool.yaml"))
    reloader.reload()     # {"version": 2, "added": ["mw_wipe"], "removed": [], ...}
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from moira.errors import ConfigError

__all__ = ["PoolReloader", "PoolSource"]


def _default_router(name: str | None, pool: Any) -> Any:
    from moira.routers import make_router

    return make_router(name, pool)


def _default_load(ref: str) -> Any:
    from moira.experts import load_pool

    return load_pool(ref)


@dataclass(frozen=True)
class PoolSource:
    """Where a server's pool comes from, and how its router is built."""

    # What ``load_pool`` takes: a pool.yaml path (or folder), or a built-in name.
    ref: str
    # The router asked for (None: the pool's recommended one).
    router: str | None = None
    # (router name, pool) → router; tests put doubles here.
    make_router: Callable[[str | None, Any], Any] = field(default=_default_router, compare=False)
    load: Callable[[str], Any] = field(default=_default_load, compare=False)


def _adapter_key(spec: Any) -> tuple:
    """What makes an expert's weights the same: its adapter (path, sha256) or its policy block."""
    a = spec.adapter
    return ("adapter", a.path, a.sha256) if a is not None else ("policy", spec.policy.model_dump() if spec.policy else None)


class PoolReloader:
    """Reloads one engine's pool from its source (see the module docstring).

    It keeps what the backend serves for each of the pool's experts (adapter path and sha256, or the
    policy block), so an expert whose weights changed is never taken for one already served, and the
    experts that left the pool while an episode ran on them, which go once none does (``collect``:
    at every reload and from the server's reaper).

    Args:
        engine: the served ``Engine``.
        source: where the pool came from.
    """

    def __init__(self, engine: Any, source: PoolSource):
        self.engine, self.source = engine, source
        self.version = 1
        self.fingerprint = engine.pool.fingerprint()
        self.last: dict[str, Any] | None = None
        self._lock = threading.Lock()
        served = set(engine.backend.expert_ids)
        # Expert id → what the backend serves under it (only the pool's own experts are tracked).
        self._served: dict[str, tuple] = {e.id: _adapter_key(e) for e in engine.pool if e.id in served}
        self._backbone = _backbone_key(engine.pool)
        # Experts that left the pool and still serve a live episode.
        self.pending: set[str] = set()

    def collect(self) -> list[str]:
        """Drop the experts that left the pool once no live episode runs on them; the ones dropped."""
        with self._lock:
            return self._collect()

    def _collect(self) -> list[str]:
        if not self.pending:
            return []
        gone = sorted(self.pending - self.engine.experts_in_use())
        if gone:
            self.engine.backend.remove_experts(gone)
            self.pending -= set(gone)
            for e in gone:
                self._served.pop(e, None)
        return gone

    def reload(self) -> dict[str, Any]:
        """Load the pool again and serve it; a report of what changed.

        Raises:
            ConfigError: the new pool cannot be served as it is (the old one serves on); the message says why.
            MoiraError: the manifest does not validate, or an adapter is refused (likewise).
        """
        with self._lock:
            t0 = time.perf_counter()
            engine, backend = self.engine, self.engine.backend
            self._collect()
            new = self.source.load(self.source.ref)
            if _backbone_key(new) != self._backbone:
                raise ConfigError(f"pool {new.name!r} names another backbone than the one served; a new backbone "
                                  f"needs a restart of the server")
            router = self.source.make_router(self.source.router, new)
            served = set(backend.expert_ids)
            added = [e for e in new.ids if e not in served]
            changed = [e for e in new.ids if e in self._served and _adapter_key(new[e]) != self._served[e]]
            untracked = [e for e in new.ids if e in served and e not in self._served]
            if untracked:
                raise ConfigError(f"expert id(s) {untracked} are served already, but not as experts of this pool "
                                  f"(the backbone alone?); give them other ids")
            live = sorted(set(changed) & engine.experts_in_use())
            if live:
                raise ConfigError(f"expert(s) {live} of pool {new.name!r} have other weights than the ones served, and "
                                  f"live episodes run on them; reload once they end, or give the new weights a new "
                                  f"expert id (moira pools add-expert)")
            if new.fallback is not None and new.fallback not in served and new.fallback not in added:
                raise ConfigError(f"the new fallback {new.fallback!r} is not an expert the server can serve")
            old = engine.pool
            # Replaced experts go first (their new weights in their place), then the new ones; any
            # failure puts back exactly what was served.
            replaced: list[str] = []
            try:
                for e in changed:
                    backend.remove_experts([e])
                    try:
                        backend.add_experts(new, [e])
                    except BaseException:
                        backend.add_experts(old, [e])
                        raise
                    replaced.append(e)
                if added:
                    backend.add_experts(new, added)
                try:
                    engine.swap(router, fallback=new.fallback)
                except BaseException:
                    if added:
                        backend.remove_experts(added)
                    raise
            except BaseException:
                for e in reversed(replaced):
                    backend.remove_experts([e])
                    backend.add_experts(old, [e])
                raise
            for e in [*changed, *added]:
                self._served[e] = _adapter_key(new[e])
            # Who runs on what, now that no new episode can pick an expert that left.
            removed = [e for e in old.ids if e not in new.ids and e in self._served]
            self.pending |= set(removed)
            dropped = self._collect()
            self.version += 1
            self.fingerprint = new.fingerprint()
            self.last = {
                "version": self.version, "fingerprint": self.fingerprint, "pool": new.name, "router": router.name,
                "experts": new.ids, "added": added, "replaced": changed, "removed": removed, "dropped": dropped,
                "kept_for_live_episodes": sorted(self.pending), "ms": (time.perf_counter() - t0) * 1e3,
            }
            return dict(self.last)


def _backbone_key(pool: Any) -> Any:
    bb = pool.manifest.backbone
    return None if bb is None else bb.model_dump(mode="json")
