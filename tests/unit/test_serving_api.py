"""``moira.serving``'s public names stay put when its modules are reorganised."""

from __future__ import annotations

import importlib

import moira.serving

PUBLIC = {
    "ExpertHandle", "RegimeBase", "RegimeStats", "ServingRegime", "TensorPolicy",
    "make_regime", "regime_from_pool", "regime_names", "register_regime",
}  # fmt: skip
# What a regime module (built-in or a plugin) imports from moira.serving.base.
FOR_REGIMES = {"Inputs", "Outputs", "RegimeBase", "call_backbone", "register_regime", "scatter", "take", "to_device"}


def test_public_names_are_held():
    assert set(moira.serving.__all__) == PUBLIC
    for name in PUBLIC:
        assert getattr(moira.serving, name) is not None


def test_regime_helpers_importable_from_base():
    base = importlib.import_module("moira.serving.base")
    assert FOR_REGIMES <= set(base.__all__)
    for name in FOR_REGIMES:
        assert getattr(base, name) is not None


def test_builtin_regimes_are_registered():
    assert {"resident", "disk-swap", "multi-lora"} <= set(moira.serving.regime_names())
