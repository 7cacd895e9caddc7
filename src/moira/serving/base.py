"""``RegimeBase``: what every built-in regime shares (validation, switch timing, batching, locking).

A regime holds one backbone (an ``nn.Module`` whose ``nn.Linear`` modules are the LoRA targets) and
the experts' PEFT adapters, and decides how they live in memory:

==============  ===========================================  ==================================
regime          memory                                       switch
==============  ===========================================  ==================================
``resident``    one merged copy of the backbone per expert   pick the copy (a dict lookup)
``disk-swap``   one backbone + the active adapter + an LRU   read the adapter file (or hit LRU)
``multi-lora``  one backbone + every adapter, stacked        set an index (a pointer change)
==============  ===========================================  ==================================

Callers see the protocol (:mod:`moira.serving.protocol`) and build regimes through the registry
(:mod:`moira.serving.registry`); a regime module builds on :class:`RegimeBase` and imports what it
needs from here (``Inputs``, ``Outputs``, ``call_backbone``, ``register_regime``, ``scatter``,
``take``, ``to_device``).

Usage::

    regime = make_regime("multi-lora", backbone, {"open": Path("adapters/open"), ...})
    expert = regime.activate("open")          # refuses a bad adapter; the previous one stays usable
    y = expert(x)                             # == regime.infer(x, "open")
    ys = regime.infer_batch(xs, ["open", "push", "open"])   # one batch, per-sample experts
    regime.stats().switch_ms_p50

or from a pool: ``regime_from_pool("disk-swap", backbone, load_pool("metaworld"))`` (checksums from
the manifest are verified).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from moira.errors import InputError, UnknownNameError
from moira.serving.adapters import AdapterLayout, inspect_adapter
from moira.serving.tensor_batches import batch_size, call_backbone, groups, scatter, take, to_device
from moira.serving.protocol import ExpertHandle, Inputs, Outputs
from moira.serving.registry import register_regime
from moira.serving.stats import RegimeStats, module_bytes

# What a regime module needs, importable from one place.
__all__ = ["Inputs", "Outputs", "RegimeBase", "call_backbone", "register_regime", "scatter", "take", "to_device"]


class RegimeBase:
    """What every built-in regime shares: validation at registration, switch timing, batching.

    Subclasses implement ``_install(expert_id)`` (make it active; raise ``AdapterError`` leaving
    the previous state intact), ``_forward(inputs)`` (run with the active expert), ``_register``
    and ``_unregister`` (one more or one less expert at run time: a growing pool, an adapter cache
    of a Ray replica) and ``_held_objects()`` (what ``resident_bytes`` counts); ``multi-lora``
    overrides ``infer_batch``.

    ``layouts`` maps every expert id to its validated adapter, or to None for an expert that is the
    bare backbone (no adapter): every regime serves that like any other expert — ``activate``,
    ``infer``, mixed batches, ``stats`` — rather than through a side door that skips the regime.
    """

    name = "base"

    def __init__(
        self,
        backbone: nn.Module,
        adapters: Mapping[str, str | Path | None],
        device: str | torch.device = "cpu",
        checksums: Mapping[str, str | None] | None = None,
    ):
        if not isinstance(backbone, nn.Module):
            raise InputError(f"backbone must be a torch nn.Module, got {type(backbone).__name__}")
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise InputError(f"device {str(device)!r} requested but CUDA is not available; use device='cpu'")
        self.backbone_bytes = module_bytes(backbone)
        self._modules_by_name = dict(backbone.named_modules())
        checksums = dict(checksums or {})
        # Expert id → its validated adapter, or None: the bare backbone served under that id.
        self.layouts: dict[str, AdapterLayout | None] = {}
        for eid, path in adapters.items():
            self.layouts[eid] = self._inspect(eid, path, checksums.get(eid))
        self.active: str | None = None
        self._switch_ns: list[int] = []
        self._lock = threading.RLock()
        self._closed = False

    def _inspect(self, expert_id: str, adapter: str | Path | None, sha256: str | None) -> AdapterLayout | None:
        if adapter is None:
            if sha256 is not None:
                raise InputError(
                    f"expert {expert_id!r} has no adapter (it is the bare backbone) but a checksum was given for it"
                )
            return None
        return inspect_adapter(adapter, self._modules_by_name, sha256=sha256)

    # -- the protocol -------------------------------------------------------------------------------
    @property
    def expert_ids(self) -> list[str]:
        return list(self.layouts)

    def _check_known(self, expert_id: str) -> None:
        if self._closed:
            raise InputError(f"the {self.name} regime was closed; build a new one to serve experts")
        if expert_id not in self.layouts:
            raise UnknownNameError(f"expert of the {self.name} regime", expert_id, self.layouts)

    def activate(self, expert_id: str) -> ExpertHandle:
        self._switch(expert_id)
        return ExpertHandle(self, expert_id)

    def _switch(self, expert_id: str) -> None:
        with self._lock:
            if expert_id == self.active:
                return
            self._check_known(expert_id)
            t0 = time.perf_counter_ns()
            self._install(expert_id)  # raises AdapterError with the previous expert still installed
            self._switch_ns.append(time.perf_counter_ns() - t0)
            self.active = expert_id

    def infer(self, inputs: Inputs, expert_id: str) -> Outputs:
        with self._lock:
            self._check_known(expert_id)
            self._switch(expert_id)
            with torch.inference_mode():
                return self._forward(to_device(inputs, self.device))

    def _batch_groups(self, inputs: Inputs, expert_ids: Sequence[str]) -> tuple[int, dict[str, list[int]]]:
        """(batch size, expert id → its rows), after checking the ids fit the batch and are known."""
        n = batch_size(inputs)
        if len(expert_ids) != n:
            raise InputError(f"expert_ids has {len(expert_ids)} entries for a batch of {n}")
        g = groups(expert_ids)
        for e in g:
            self._check_known(e)
        return n, g

    def infer_batch(self, inputs: Inputs, expert_ids: Sequence[str]) -> Outputs:
        """Default: one forward per expert group, outputs reassembled in input order."""
        n, g = self._batch_groups(inputs, expert_ids)
        if len(g) == 1:
            return self.infer(inputs, expert_ids[0])
        inputs = to_device(inputs, self.device)
        parts = []
        for e, rows in g.items():
            idx = torch.tensor(rows, dtype=torch.long, device=self.device)
            parts.append((idx, self.infer(take(inputs, idx), e)))
        return scatter(parts, n)

    def add_expert(self, expert_id: str, adapter: str | Path | None, sha256: str | None = None) -> None:
        """Register one more expert at run time (validated first; a refusal changes nothing).

        Args:
            expert_id: the new id.
            adapter: its PEFT adapter folder, or None to serve the bare backbone under ``expert_id``.
            sha256: expected sha256 of the adapter's weights file (None: not checked).
        """
        with self._lock:
            if self._closed:
                raise InputError(f"the {self.name} regime was closed; build a new one to serve experts")
            if expert_id in self.layouts:
                raise InputError(f"expert {expert_id!r} is already registered with the {self.name} regime")
            layout = self._inspect(expert_id, adapter, sha256)
            self._register(expert_id, layout)
            self.layouts[expert_id] = layout

    def remove_expert(self, expert_id: str) -> None:
        """Unregister an expert at run time and release what the regime holds for it (a forward pass
        in progress finishes first; the expert's next request is refused as unknown).

        Raises:
            UnknownNameError: ``expert_id`` is not registered.
        """
        with self._lock:
            self._check_known(expert_id)
            self._unregister(expert_id)
            del self.layouts[expert_id]
            if self.active == expert_id:
                self.active = None

    def stats(self) -> RegimeStats:
        with self._lock:
            sw = np.asarray(self._switch_ns, dtype=np.float64) / 1e6
            return RegimeStats(
                regime=self.name,
                device=str(self.device),
                resident_bytes=module_bytes(*self._held_objects()),
                backbone_bytes=self.backbone_bytes,
                adapter_bytes=sum(lay.nbytes for lay in self.layouts.values() if lay is not None),
                experts=len(self.layouts),
                adapters_held=self._adapters_held(),
                active=self.active,
                switches=len(self._switch_ns),
                switch_ms_p50=float(np.percentile(sw, 50)) if sw.size else float("nan"),
                switch_ms_p99=float(np.percentile(sw, 99)) if sw.size else float("nan"),
                extra=self._extra_stats(),
            )

    def reset_timings(self) -> None:
        """Forget recorded switch times (benchmarks call this after warm-up)."""
        with self._lock:
            self._switch_ns.clear()

    def close(self) -> None:
        """Release what the regime holds and undo in-place changes to the backbone; afterwards
        every call raises ``InputError``. Closing twice is harmless."""
        with self._lock:
            if not self._closed:
                self._close()
                self._closed = True
                self.active = None

    # -- for subclasses -------------------------------------------------------------------------------
    def _install(self, expert_id: str) -> None:
        raise NotImplementedError

    def _forward(self, inputs: Inputs) -> Outputs:
        raise NotImplementedError

    def _register(self, expert_id: str, layout: AdapterLayout | None) -> None:
        raise NotImplementedError

    def _unregister(self, expert_id: str) -> None:
        raise NotImplementedError

    def _held_objects(self) -> list[Any]:
        raise NotImplementedError

    def _adapters_held(self) -> int:
        return sum(1 for lay in self.layouts.values() if lay is not None)

    def _extra_stats(self) -> dict[str, Any]:
        return {}

    def _close(self) -> None:
        pass

    def __repr__(self) -> str:
        return f"{type(self).__name__}(experts={len(self.layouts)}, active={self.active!r}, device={str(self.device)!r})"
