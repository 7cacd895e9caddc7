"""What a regime holds and how fast it switches: ``RegimeStats``, and how its bytes are counted."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import nn


@dataclass(frozen=True)
class RegimeStats:
    """What a regime holds and how fast it switches (``stats()``)."""

    # Registered name of the regime ("resident", "disk-swap", "multi-lora").
    regime: str
    # Device the forward passes run on.
    device: str
    # Bytes of every tensor the regime holds (device and host), shared storage counted once.
    resident_bytes: int
    # Bytes of one backbone (parameters + buffers), the unit memory is compared against.
    backbone_bytes: int
    # Bytes of all registered adapters' A/B tensors (as stored in their files).
    adapter_bytes: int
    # Experts known to the regime.
    experts: int
    # Adapters whose weights are in memory right now (all of them for resident / multi-LoRA).
    adapters_held: int
    # The expert forward passes currently run with (None before the first activation).
    active: str | None
    # How many activations changed the active expert.
    switches: int
    # Median and 99th percentile of switch times, milliseconds (NaN before any switch).
    switch_ms_p50: float
    switch_ms_p99: float
    # Regime-specific counters (LRU hits and misses, host bytes, ...).
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def module_bytes(*objs: Any) -> int:
    """Bytes of the distinct tensor storages held by modules / tensors (shared storage counted once)."""
    seen: set[tuple[str, int]] = set()
    total = 0

    def add(t: torch.Tensor) -> None:
        nonlocal total
        s = t.untyped_storage()
        key = (str(t.device), s.data_ptr())
        if key not in seen and s.nbytes():
            seen.add(key)
            total += s.nbytes()

    for o in objs:
        if isinstance(o, nn.Module):
            for t in [*o.parameters(), *o.buffers()]:
                add(t)
        elif isinstance(o, torch.Tensor):
            add(o)
        elif isinstance(o, Mapping):
            for v in o.values():
                if isinstance(v, torch.Tensor):
                    add(v)
    return total
