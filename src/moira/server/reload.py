"""A running server grows without a restart: reload its pool from where it came from.

``POST /v1/pool/reload`` (authenticated) and SIGHUP to ``moira serve`` both run
:meth:`PoolReloader.reload` on the scheduler's control worker:

1. the manifest is read and validated again (``moira pools add-expert`` wrote it atomically);
2. the router is rebuilt over the new pool, with its calibration (``make_router``);
3. the new experts' adapters are loaded into the running regime (``add_experts``: all or none);
4. the engine swaps to the new router and pool (the route cache is emptied: no old decision answers);
5. experts that left the pool are dropped when no live episode runs on them (kept until then).

Live episodes keep their expert and no connection drops: an episode holds its decision, and its
expert stays served. Any failure before the swap leaves the old pool serving exactly as before and
is answered with its reason (a manifest that does not validate, a bad adapter, an expert whose
adapter changed under a live episode). Each successful reload bumps the pool's ``version``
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

    def reload(self) -> dict[str, Any]:
        """Load the pool again and serve it; a report of what changed.

        Raises:
            ConfigError: the new pool cannot be served as it is (the old one serves on); the message says why.
            MoiraError: the manifest does not validate, or an adapter is refused (likewise).
        """
        with self._lock:
            t0 = time.perf_counter()
            engine = self.engine
            old = engine.pool
            new = self.source.load(self.source.ref)
            router = self.source.make_router(self.source.router, new)
            served = set(engine.backend.expert_ids)
            added = [e for e in new.ids if e not in served]
            removed = [e for e in old.ids if e not in new.ids]
            in_use = {engine.decision(e).expert_id for e in engine.live}
            changed = [e for e in new.ids if e in old.ids and _adapter_key(new[e]) != _adapter_key(old[e])]
            if changed:
                live = sorted(set(changed) & in_use)
                raise ConfigError(
                    f"expert(s) {sorted(changed)} of pool {new.name!r} have other weights than the ones served"
                    + (f" (and live episodes run on {live})" if live else "")
                    + "; give a retrained adapter a new expert id (moira pools add-expert), or restart the server")
            if new.fallback is not None and new.fallback not in served and new.fallback not in added:
                raise ConfigError(f"the new fallback {new.fallback!r} is not an expert the server can serve")
            if added:
                engine.backend.add_experts(new, added)
            try:
                engine.swap(router, fallback=new.fallback)
            except BaseException:
                if added:
                    engine.backend.remove_experts(added)
                raise
            drop = [e for e in removed if e not in in_use and e in served]
            if drop:
                engine.backend.remove_experts(drop)
            self.version += 1
            self.fingerprint = new.fingerprint()
            self.last = {
                "version": self.version, "fingerprint": self.fingerprint, "pool": new.name, "router": router.name,
                "experts": new.ids, "added": added, "removed": removed,
                "kept_for_live_episodes": sorted(set(removed) & in_use), "ms": (time.perf_counter() - t0) * 1e3,
            }
            return dict(self.last)
