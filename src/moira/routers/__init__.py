"""Routers: choose an expert from text alone. ``make_router(name, pool, **config)`` builds one."""

from moira.routers.base import (
    Router,
    RouterOptions,
    ScoringRouter,
    check_instruction,
    make_router,
    register_router,
    router_names,
)

__all__ = ["Router", "RouterOptions", "ScoringRouter", "check_instruction", "make_router", "register_router",
           "router_names"]
