"""The episode engine: one path from instructions and observations to actions, for one robot or a fleet.

See ``moira.engine.episodes`` (the engine) and ``moira.engine.backends`` (what runs the experts).
"""

from moira.engine.backends import (
    BACKBONE_EXPERT,
    ExpertBackend,
    PolicyBackend,
    RegimeBackend,
    backend_for_pool,
    check_state,
)
from moira.engine.episodes import Engine, EpisodeRecord, StepResult, fixed_decision
from moira.engine.mixed import CompositeBackend, backend_for_mixed_pool
from moira.engine.route_cache import RouteCache

__all__ = [
    "BACKBONE_EXPERT",
    "CompositeBackend",
    "Engine",
    "EpisodeRecord",
    "ExpertBackend",
    "PolicyBackend",
    "RegimeBackend",
    "RouteCache",
    "StepResult",
    "backend_for_mixed_pool",
    "backend_for_pool",
    "check_state",
    "fixed_decision",
]
