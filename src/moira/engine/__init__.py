"""The episode engine: one path from instructions and observations to actions, for one robot or a fleet.

See ``moira.engine.episodes`` (the engine), ``moira.engine.backends`` (the backend protocol, and
the module of each backend kind) and ``moira.engine.pool_backend`` (a pool's backend from its
manifest).
"""

from moira.engine.backends import BACKBONE_EXPERT, Backend, BatchRowErrors, ExpertBackend, check_state
from moira.engine.composite import CompositeBackend
from moira.engine.episodes import Engine, EpisodeRecord, Job, Plan, StepResult, fixed_decision
from moira.engine.policy_backend import ExpertBusyError, PolicyBackend
from moira.engine.pool_backend import backend_for_pool, is_mixed_pool
from moira.engine.regime_backend import RegimeBackend
from moira.engine.route_cache import RouteCache

__all__ = [
    "BACKBONE_EXPERT",
    "Backend",
    "BatchRowErrors",
    "CompositeBackend",
    "Engine",
    "EpisodeRecord",
    "ExpertBackend",
    "ExpertBusyError",
    "Job",
    "Plan",
    "PolicyBackend",
    "RegimeBackend",
    "RouteCache",
    "StepResult",
    "backend_for_pool",
    "check_state",
    "fixed_decision",
    "is_mixed_pool",
]
