"""Any registered router, built on test doubles instead of real models.

``make_test_router(name, pool)`` builds ``make_router(name, pool)`` with every model the router's
constructor takes replaced by a double, found by the parameter names the built-in routers share:

- ``encoder``: ``moira.testing.hashing_encoder()`` (no sentence model);
- ``backend``: one shared ``tiny_causal_lm()`` (a random two-layer Llama: real transformers code
  paths, random routing, in milliseconds);
- ``cache``: False (no embedding cache on disk).

A plug-in router that follows the same names gets the router contract tests for free.
"""

from __future__ import annotations

import functools
import inspect
from typing import Any

from moira.experts import ExpertPool
from moira.routers.base import ROUTERS, Router, make_router

__all__ = ["make_test_router", "router_doubles", "shared_tiny_lm"]


@functools.cache
def shared_tiny_lm() -> Any:
    """One tiny random Llama per process (its prefix caches are keyed by text, so sharing is safe)."""
    from moira.testing.lm import tiny_causal_lm

    return tiny_causal_lm(seed=0)


def router_doubles(name: str) -> dict[str, Any]:
    """The keyword arguments that put test doubles into router ``name``'s constructor."""
    from moira.testing import hashing_encoder

    params = inspect.signature(ROUTERS[name]).parameters
    doubles: dict[str, Any] = {}
    if "encoder" in params:
        doubles["encoder"] = hashing_encoder()
    if "backend" in params:
        doubles["backend"] = shared_tiny_lm()
    if "cache" in params:
        doubles["cache"] = False
    return doubles


def make_test_router(name: str, pool: ExpertPool, **config: Any) -> Router:
    """``make_router(name, pool, **config)`` on test doubles (``config`` wins over a double)."""
    return make_router(name, pool, **{**router_doubles(name), **config})
