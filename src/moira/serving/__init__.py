"""Serving regimes: how experts are held in memory and made active (see issue 4).

``make_regime(name, backbone, adapters)`` builds ``resident``, ``disk-swap`` or ``multi-lora``;
``regime_from_pool`` builds one over an ``ExpertPool``'s adapters. See ``moira.serving.base``.
"""

from moira.serving.base import (
    ExpertHandle,
    RegimeBase,
    RegimeStats,
    ServingRegime,
    TensorPolicy,
    make_regime,
    regime_from_pool,
    regime_names,
    register_regime,
)

__all__ = [
    "ExpertHandle",
    "RegimeBase",
    "RegimeStats",
    "ServingRegime",
    "TensorPolicy",
    "make_regime",
    "regime_from_pool",
    "regime_names",
    "register_regime",
]
