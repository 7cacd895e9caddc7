"""The ``ServingRegime`` protocol, its registry, and what every regime shares.

A regime holds one backbone (an ``nn.Module`` whose ``nn.Linear`` modules are the LoRA targets) and
the experts' PEFT adapters, and decides how they live in memory:

==============  ===========================================  ==================================
regime          memory                                       switch
==============  ===========================================  ==================================
``resident``    one merged copy of the backbone per expert   pick the copy (a dict lookup)
``disk-swap``   one backbone + the active adapter + an LRU   read the adapter file (or hit LRU)
``multi-lora``  one backbone + every adapter, stacked        set an index (a pointer change)
==============  ===========================================  ==================================

**Inputs.** A regime is model-agnostic: ``inputs`` is what the backbone's ``forward`` takes, with a
leading batch dimension on every tensor — either one tensor (``backbone(inputs)``) or a mapping of
keyword arguments (``backbone(**inputs)``; non-tensor values such as ``use_cache=False`` are passed
through unchanged). Tensors are moved to the regime's device. The output is whatever the backbone
returns (a tensor, or a dict / ``ModelOutput`` of tensors with the batch dimension first). A policy
(observation dict → tensors → action chunk) sits on top: see :class:`TensorPolicy`.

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
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from moira.errors import AdapterError, InputError, UnknownNameError
from moira.registry import Registry
from moira.serving.adapters import AdapterLayout, inspect_adapter, module_bytes

Inputs = torch.Tensor | Mapping[str, Any]
Outputs = Any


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


@runtime_checkable
class ServingRegime(Protocol):
    """How experts are held in memory and made active on the shared backbone."""

    name: str

    @property
    def expert_ids(self) -> list[str]:
        """Experts this regime can serve."""
        ...

    def activate(self, expert_id: str) -> ExpertHandle:
        """Make ``expert_id`` active and return a callable running it.

        Raises:
            UnknownNameError: for an expert the regime does not know.
            AdapterError: when its adapter cannot be loaded; the previously active expert stays active.
        """
        ...

    def infer(self, inputs: Inputs, expert_id: str) -> Outputs:
        """One forward pass of the backbone with ``expert_id``'s adapter (activating it if needed)."""
        ...

    def infer_batch(self, inputs: Inputs, expert_ids: Sequence[str]) -> Outputs:
        """One batch whose sample ``i`` runs with ``expert_ids[i]``; outputs in input order."""
        ...

    def add_expert(self, expert_id: str, adapter: str | Path, sha256: str | None = None) -> None:
        """Register one more expert at run time (validated first; a refusal changes nothing)."""
        ...

    def stats(self) -> RegimeStats:
        """Memory held and switch timings."""
        ...


class ExpertHandle:
    """The callable ``activate`` returns: runs the backbone with one expert.

    Calling it makes its expert active again if another was activated since (cheap for resident and
    multi-LoRA, a swap for disk-swap), so a handle never silently runs the wrong adapter.
    """

    def __init__(self, regime: RegimeBase, expert_id: str):
        self.regime = regime
        self.expert_id = expert_id

    def __call__(self, inputs: Inputs) -> Outputs:
        return self.regime.infer(inputs, self.expert_id)

    def __repr__(self) -> str:
        return f"ExpertHandle({self.regime.name!r}, {self.expert_id!r})"


class TensorPolicy:
    """A ``Policy`` (``infer(obs)`` / ``reset()``) over an expert handle.

    Args:
        handle: from ``regime.activate(expert_id)``.
        to_inputs: one observation dict → backbone inputs with a batch dimension of 1.
        to_actions: backbone outputs → an (H, A) float32 action chunk.
    """

    def __init__(
        self,
        handle: ExpertHandle,
        to_inputs: Callable[[dict[str, Any]], Inputs],
        to_actions: Callable[[Outputs], np.ndarray],
    ):
        self.handle, self.to_inputs, self.to_actions = handle, to_inputs, to_actions

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        t0 = time.perf_counter()
        out = self.handle(self.to_inputs(obs))
        actions = np.asarray(self.to_actions(out), dtype=np.float32)
        return {"actions": actions, "policy_timing": {"infer_ms": (time.perf_counter() - t0) * 1e3}}

    def reset(self) -> None:
        """Stateless: nothing to forget."""


# -- registry ------------------------------------------------------------------------------------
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
    adapters: Mapping[str, str | Path],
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
        adapters: expert id → PEFT adapter folder.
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
    **opts: Any,
) -> RegimeBase:
    """Build a regime over an ``ExpertPool``'s adapters (manifest sha256 checksums verified).

    Args:
        name: the regime.
        backbone: the pool's backbone module.
        pool: an ``ExpertPool``.
        device: where forward passes run.
        experts: a subset of expert ids (default: every expert that has an adapter).
        **opts: regime options.
    """
    ids = list(experts) if experts is not None else [e.id for e in pool if e.adapter is not None]
    adapters: dict[str, Path] = {}
    sums: dict[str, str | None] = {}
    for eid in ids:
        path = pool.adapter_path(eid)
        if path is None:
            raise AdapterError(f"expert {eid!r} of pool {pool.name!r} has no adapter; it cannot be served by a LoRA regime")
        adapters[eid] = path
        sums[eid] = pool[eid].adapter.sha256
    return make_regime(name, backbone, adapters, device=device, checksums=sums, **opts)


# -- batch helpers ---------------------------------------------------------------------------------
def batch_size(inputs: Inputs) -> int:
    """The leading dimension of the inputs' tensors."""
    if isinstance(inputs, torch.Tensor):
        return int(inputs.shape[0])
    for v in inputs.values():
        if isinstance(v, torch.Tensor):
            return int(v.shape[0])
    raise InputError("inputs hold no tensor; pass a tensor or a mapping of forward kwargs with batched tensors")


def to_device(inputs: Inputs, device: torch.device) -> Inputs:
    if isinstance(inputs, torch.Tensor):
        return inputs.to(device, non_blocking=True)
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in inputs.items()}


def take(inputs: Inputs, index: torch.Tensor) -> Inputs:
    """Rows ``index`` of every batched tensor."""
    if isinstance(inputs, torch.Tensor):
        return inputs.index_select(0, index.to(inputs.device))
    return {k: (v.index_select(0, index.to(v.device)) if isinstance(v, torch.Tensor) else v) for k, v in inputs.items()}


def scatter(parts: Sequence[tuple[torch.Tensor, Outputs]], n: int) -> Outputs:
    """Reassemble per-group outputs ``[(row_index, output), ...]`` into one batch of ``n`` rows."""
    first = parts[0][1]
    if isinstance(first, torch.Tensor):
        out = first.new_empty((n, *first.shape[1:]))
        for idx, o in parts:
            out.index_copy_(0, idx.to(out.device), o)
        return out
    if isinstance(first, Mapping):
        merged = {}
        for k, v in first.items():
            if isinstance(v, torch.Tensor) and v.dim() > 0 and v.shape[0] == len(parts[0][0]):
                merged[k] = scatter([(idx, o[k]) for idx, o in parts], n)
            elif v is None:
                merged[k] = None
            else:
                raise InputError(
                    f"cannot reassemble output field {k!r} ({type(v).__name__}) of a mixed-expert batch; "
                    f"return batched tensors only (e.g. pass use_cache=False to a transformers model)"
                )
        return type(first)(**merged) if hasattr(first, "to_tuple") else type(first)(merged)
    raise InputError(f"cannot reassemble outputs of type {type(first).__name__}; return a tensor or a dict of tensors")


def groups(expert_ids: Sequence[str]) -> dict[str, list[int]]:
    """Expert id → the batch rows that use it, in first-appearance order."""
    out: dict[str, list[int]] = {}
    for i, e in enumerate(expert_ids):
        out.setdefault(e, []).append(i)
    return out


# -- shared implementation -------------------------------------------------------------------------
class RegimeBase:
    """What every built-in regime shares: validation at registration, switch timing, batching.

    Subclasses implement ``_install(expert_id)`` (make it active; raise ``AdapterError`` leaving
    the previous state intact), ``_forward(inputs)`` (run with the active expert) and
    ``_held_objects()`` (what ``resident_bytes`` counts); ``multi-lora`` overrides ``infer_batch``.
    """

    name = "base"

    def __init__(
        self,
        backbone: nn.Module,
        adapters: Mapping[str, str | Path],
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
        self.layouts: dict[str, AdapterLayout] = {}
        for eid, path in adapters.items():
            self.layouts[eid] = inspect_adapter(path, self._modules_by_name, sha256=checksums.get(eid))
        self.active: str | None = None
        self._switch_ns: list[int] = []
        self._lock = threading.RLock()
        self._closed = False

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

    def add_expert(self, expert_id: str, adapter: str | Path, sha256: str | None = None) -> None:
        with self._lock:
            if self._closed:
                raise InputError(f"the {self.name} regime was closed; build a new one to serve experts")
            if expert_id in self.layouts:
                raise InputError(f"expert {expert_id!r} is already registered with the {self.name} regime")
            layout = inspect_adapter(adapter, self._modules_by_name, sha256=sha256)
            self._register(expert_id, layout)
            self.layouts[expert_id] = layout

    def stats(self) -> RegimeStats:
        with self._lock:
            sw = np.asarray(self._switch_ns, dtype=np.float64) / 1e6
            return RegimeStats(
                regime=self.name,
                device=str(self.device),
                resident_bytes=module_bytes(*self._held_objects()),
                backbone_bytes=self.backbone_bytes,
                adapter_bytes=sum(lay.nbytes for lay in self.layouts.values()),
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

    def _register(self, expert_id: str, layout: AdapterLayout) -> None:
        raise NotImplementedError

    def _held_objects(self) -> list[Any]:
        raise NotImplementedError

    def _adapters_held(self) -> int:
        return len(self.layouts)

    def _extra_stats(self) -> dict[str, Any]:
        return {}

    def _close(self) -> None:
        pass

    def __repr__(self) -> str:
        return f"{type(self).__name__}(experts={len(self.layouts)}, active={self.active!r}, device={str(self.device)!r})"


def call_backbone(module: nn.Module, inputs: Inputs) -> Outputs:
    """``module(inputs)`` for a tensor, ``module(**inputs)`` for a mapping."""
    if isinstance(inputs, torch.Tensor):
        return module(inputs)
    return module(**inputs)
