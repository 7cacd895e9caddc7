"""The regime registry: ``register_regime`` (where a regime is defined), ``make_regime`` and
``regime_from_pool`` (how callers build one), ``regime_names`` (what contract tests iterate)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from moira.errors import AdapterError, InputError
from moira.registry import Registry

if TYPE_CHECKING:
    from moira.serving.base import RegimeBase

#: Regime name → regime class. Built-in regimes register themselves when their module is imported.
REGIMES: Registry[type[RegimeBase]] = Registry(
    "serving regime", builtin=("moira.serving.resident", "moira.serving.disk_swap", "moira.serving.multi_lora")
)


def register_regime(name: str) -> Callable[[type[RegimeBase]], type[RegimeBase]]:
    """Class decorator: make a regime constructible by ``make_regime(name, ...)``."""

    def deco(cls: type[RegimeBase]) -> type[RegimeBase]:
        REGIMES.register(name, cls)
        cls.name = name
        return cls

    return deco


def regime_names() -> list[str]:
    """Names of the registered regimes."""
    return sorted(REGIMES.names())


def make_regime(
    name: str,
    backbone: nn.Module,
    adapters: Mapping[str, str | Path | None],
    device: str | torch.device = "cpu",
    checksums: Mapping[str, str | None] | None = None,
    **opts: Any,
) -> RegimeBase:
    """Build a registered regime.

    Args:
        name: ``resident`` | ``disk-swap`` | ``multi-lora`` (or any registered name).
        backbone: the base model. ``disk-swap`` and ``multi-lora`` wrap its targeted ``nn.Linear``
            modules in place (weights shared, not copied); ``close()`` restores them. ``resident``
            deep-copies it per expert and leaves it untouched.
        adapters: expert id → PEFT adapter folder, or None: serve the bare backbone under that id
            (resident: an unmerged copy; disk-swap: every swap slot cleared; multi-lora: a slot of
            zero factors), so "the backbone alone" is an expert like any other, batches included.
        device: where forward passes run ("cpu", "cuda", "cuda:1", ...). The backbone is moved there.
        checksums: expert id → expected sha256 of ``adapter_model.safetensors`` (None: not checked).
        **opts: regime options (e.g. ``lru_size`` for disk-swap).

    Raises:
        UnknownNameError: for an unknown regime name (with "did you mean").
        AdapterError: when any adapter is refused.
    """
    key = name.strip().lower().replace("_", "-")
    return REGIMES[key](backbone, adapters, device=device, checksums=checksums, **opts)


def regime_from_pool(
    name: str,
    backbone: nn.Module,
    pool: Any,
    device: str | torch.device = "cpu",
    experts: Sequence[str] | None = None,
    bare_expert: str | None = None,
    **opts: Any,
) -> RegimeBase:
    """Build a regime over an ``ExpertPool``'s adapters (manifest sha256 checksums verified).

    Args:
        name: the regime.
        backbone: the pool's backbone module.
        pool: an ``ExpertPool``.
        device: where forward passes run.
        experts: a subset of expert ids (default: every expert that has an adapter).
        bare_expert: also serve the backbone without any adapter under this id (None: not served).
        **opts: regime options.

    Raises:
        AdapterError: an expert asked for has no adapter, or an adapter is refused.
        InputError: ``bare_expert`` is already the id of one of the pool's served experts.
    """
    ids = list(experts) if experts is not None else [e.id for e in pool if e.adapter is not None]
    adapters: dict[str, Path | None] = {}
    sums: dict[str, str | None] = {}
    for eid in ids:
        path = pool.adapter_path(eid)
        if path is None:
            raise AdapterError(f"expert {eid!r} of pool {pool.name!r} has no adapter; it cannot be served by a LoRA regime")
        adapters[eid] = path
        sums[eid] = pool[eid].adapter.sha256
    if bare_expert is not None:
        if bare_expert in adapters:
            raise InputError(
                f"bare_expert {bare_expert!r} is already an expert of pool {pool.name!r} with an adapter; "
                f"pick another id for the backbone alone"
            )
        adapters[bare_expert] = None
    return make_regime(name, backbone, adapters, device=device, checksums=sums, **opts)
