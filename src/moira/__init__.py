"""MoIRA: route a natural-language task to one of many specialist robot policies.

The public API is listed in ``__all__``; everything else is private and may change.
"""

from moira.errors import MoiraError
from moira.experts import ExpertPool, ExpertSpec, load_pool
from moira.types import RouteDecision

__version__ = "0.1.0"

__all__ = [
    "ExpertPool",
    "ExpertSpec",
    "MoiraError",
    "RouteDecision",
    "__version__",
    "load_pool",
]
