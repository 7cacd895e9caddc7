"""Serving regimes: how experts are held in memory and made active (see issue 4).

``make_regime(name, backbone, adapters)`` builds ``resident``, ``disk-swap`` or ``multi-lora``;
``regime_from_pool`` builds one over an ``ExpertPool``'s adapters. See ``moira.serving.base``.

Modules: ``protocol`` (what callers see), ``stats``, ``registry``, ``base`` (what regimes share),
``batching``; adapters are read by ``peft_config`` (the folder and its config), ``packed`` (the
safetensors bytes) and ``adapters`` (validation against a backbone); one module per regime
(disk-swap's buffer ownership in ``host_buffers``, its install plans in ``swap_plan``).
"""

from moira.serving.base import RegimeBase
from moira.serving.protocol import ExpertHandle, ServingRegime, TensorPolicy
from moira.serving.registry import make_regime, regime_from_pool, regime_names, register_regime
from moira.serving.stats import RegimeStats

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
