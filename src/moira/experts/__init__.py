"""Expert pools: the manifest format, validation and the built-in pools."""

from moira.experts.manifest import (
    AdapterRef,
    BackboneRef,
    Descriptions,
    Example,
    ExpertSpec,
    PolicyRef,
    PoolManifest,
    RoutingDefaults,
)
from moira.experts.pool import DESCRIPTION_KINDS, ExpertPool, builtin_pool_names, load_pool

__all__ = [
    "DESCRIPTION_KINDS",
    "AdapterRef",
    "BackboneRef",
    "Descriptions",
    "Example",
    "ExpertPool",
    "ExpertSpec",
    "PolicyRef",
    "PoolManifest",
    "RoutingDefaults",
    "builtin_pool_names",
    "load_pool",
]
