"""``disk-swap``: one backbone, the active adapter read from its safetensors file on demand.

A swap is one ``readinto`` of the whole weights file into a reused (pinned, on CUDA) host buffer,
a header check against the validated layout, and zero-copy tensor views into that buffer — on
CUDA one host→device copy of the packed bytes. So it costs about one raw read of the file, which
``moira bench serving`` measures beside it. A bounded host-memory LRU keeps recently used
adapters' bytes, so returning to one of them skips the disk; ``prefetch(expert_id)`` reads an
adapter into the LRU in a background thread while the current one keeps serving (the router
decides before the episode starts, so the next expert is often known early).
"""

from __future__ import annotations

import hashlib
import re
import threading
from collections import OrderedDict
from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from moira.errors import AdapterError, InputError
from moira.provenance import sha256_file
from moira.serving.adapters import AdapterLayout, read_packed, tensor_view
from moira.serving.base import Inputs, Outputs, RegimeBase, call_backbone, register_regime
from moira.serving.packed import TensorEntry
from moira.serving.stats import module_bytes
from moira.serving.multi_lora import set_submodule


class Factors:
    """The active adapter's factors at one layer, a plain object so that a swap is a few attribute
    writes (``nn.Module.__setattr__`` costs microseconds per write).

    ``a`` and ``b`` are stacks of same-shaped factors (views into the packed file, one strided view
    for all layers whose factors are evenly spaced in it) and ``ia`` / ``ib`` this layer's index in
    them: a swap then creates a handful of views instead of two per layer.
    """

    __slots__ = ("a", "b", "ia", "ib", "scaling")

    def __init__(self) -> None:
        # (n, r, in) and (n, out, r) stacks in PEFT's layout, or None when no adapter targets the layer.
        self.a: torch.Tensor | None = None
        self.b: torch.Tensor | None = None
        self.ia = self.ib = 0
        self.scaling = 0.0


class SwapLoraLinear(nn.Module):
    """An ``nn.Linear`` plus at most one adapter's factors, set by reference."""

    def __init__(self, base: nn.Linear):
        super().__init__()
        self.base = base
        self.factors = Factors()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.base(x)
        f = self.factors
        if f.a is None:
            return y
        return y + F.linear(F.linear(x, f.a[f.ia]), f.b[f.ib]) * f.scaling  # PEFT: lora_B(lora_A(x)) * scaling


@dataclass(frozen=True)
class _Group:
    """Same-shaped factors evenly spaced in the file: one strided view serves them all."""

    # (n, rows, cols) of the view, its strides and its start, in elements of the plan's dtype.
    shape: tuple[int, int, int]
    stride: tuple[int, int, int]
    offset: int
    # (factors, index) of the layers reading their A (or B) from this view.
    a_members: tuple[tuple[Factors, int], ...]
    b_members: tuple[tuple[Factors, int], ...]


@dataclass(frozen=True)
class _Plan:
    """How to install one adapter: where its factors lie in the packed file, grouped into views."""

    # Strided views to create (fast path: one dtype, aligned), else empty.
    groups: tuple[_Group, ...]
    # Slow path (mixed dtypes, unaligned data): (factors, a entry, b entry, dtype) per layer.
    singles: tuple[tuple[Factors, TensorEntry, TensorEntry, torch.dtype], ...]
    # (factors, scaling) per targeted layer.
    scales: tuple[tuple[Factors, float], ...]
    # Layers the adapter does not target (cleared at install).
    clears: tuple[Factors, ...]
    # dtype of the fast path's views (None: slow path).
    dtype: torch.dtype | None


def _runs(items: list[tuple[int, Factors]]) -> list[list[tuple[int, Factors]]]:
    """Split (start, factors) sorted by start into maximal runs with constant spacing."""
    runs: list[list[tuple[int, Factors]]] = []
    for item in items:
        run = runs[-1] if runs else None
        if run is not None and (len(run) == 1 or item[0] - run[-1][0] == run[1][0] - run[0][0]):
            run.append(item)
        else:
            runs.append([item])
    return runs


def _make_plan(layout: AdapterLayout, layers: dict[str, SwapLoraLinear]) -> _Plan:
    targeted = {m.module for m in layout.modules}
    clears = tuple(layer.factors for name, layer in layers.items() if name not in targeted)
    scales = tuple((layers[m.module].factors, m.scaling) for m in layout.modules)
    dtypes = {layers[m.module].base.weight.dtype for m in layout.modules}
    one = dtypes.pop() if len(dtypes) == 1 else None
    entries = [e for m in layout.modules for e in (m.a, m.b)]
    if one is None or layout.file_bytes % one.itemsize or any(e.dtype != one or e.start % one.itemsize for e in entries):
        singles = tuple(
            (layers[m.module].factors, m.a, m.b, layers[m.module].base.weight.dtype) for m in layout.modules
        )
        return _Plan((), singles, scales, clears, None)
    size = one.itemsize
    # The same module of every layer ("layers.#.self_attn.q_proj") is evenly spaced in a PEFT file.
    by_kind: dict[tuple[str, str, tuple[int, ...]], list[tuple[int, Factors]]] = {}
    for m in layout.modules:
        f = layers[m.module].factors
        kind = re.sub(r"\.\d+(?=\.|$)", ".#", m.module)
        by_kind.setdefault(("a", kind, m.a.shape), []).append((m.a.start // size, f))
        by_kind.setdefault(("b", kind, m.b.shape), []).append((m.b.start // size, f))
    groups = []
    for (which, _, shape), items in by_kind.items():
        for run in _runs(sorted(items, key=lambda t: t[0])):
            step = run[1][0] - run[0][0] if len(run) > 1 else shape[0] * shape[1]
            members = tuple((f, i) for i, (_, f) in enumerate(run))
            groups.append(
                _Group(
                    (len(run), shape[0], shape[1]), (step, shape[1], 1), run[0][0],
                    members if which == "a" else (), members if which == "b" else (),
                )
            )  # fmt: skip
    return _Plan(tuple(groups), (), scales, clears, one)


@register_regime("disk-swap")
class DiskSwapRegime(RegimeBase):
    """One backbone and one active adapter, loaded from disk on demand.

    Args:
        backbone: wrapped in place (every module any adapter targets gets a swap slot).
        adapters: expert id → PEFT adapter folder.
        device: where the backbone and the active adapter live.
        checksums: expert id → sha256 of the weights file (checked at registration).
        lru_size: how many recently used adapters' bytes stay in host memory (0: every switch reads
            the file). The bound counts the active adapter too.
        verify: ``"header"`` (a swap checks size and header against the validated file) or
            ``"sha256"`` (also hashes the bytes read, catching silent corruption of tensor data).
        pin_memory: page-locked host buffers on CUDA (ignored on CPU).
    """

    def __init__(
        self,
        backbone: nn.Module,
        adapters: Mapping[str, str | Path],
        device: str | torch.device = "cpu",
        checksums: Mapping[str, str | None] | None = None,
        lru_size: int = 4,
        verify: str = "header",
        pin_memory: bool = True,
    ):
        if lru_size < 0:
            raise InputError(f"lru_size must be >= 0, got {lru_size}")
        if verify not in ("header", "sha256"):
            raise InputError(f"verify must be 'header' or 'sha256', got {verify!r}")
        super().__init__(backbone, adapters, device=device, checksums=checksums)
        self.lru_size, self.verify = lru_size, verify
        self.pin = pin_memory and self.device.type == "cuda"
        self.backbone = backbone.to(self.device).eval()
        self.layers: dict[str, SwapLoraLinear] = {}
        self._originals: dict[str, nn.Linear] = {}
        self._digests: dict[str, str] = {}
        # Per expert, how to install it (computed at first use; reset when layers are added).
        self._plans: dict[str, _Plan] = {}
        for eid, lay in self.layouts.items():
            self._register(eid, lay)
        self._cache: OrderedDict[str, torch.Tensor] = OrderedDict()
        self._spares: list[torch.Tensor] = []
        self._active_host: torch.Tensor | None = None
        self._active_dev: torch.Tensor | None = None
        self._pending: dict[str, Future] = {}
        # Guards the LRU and the spare buffers only, never held while waiting: the prefetch thread
        # takes it to file what it read while an activation (holding the regime lock) waits for it.
        self._cache_lock = threading.Lock()
        self._pool: ThreadPoolExecutor | None = None
        self.hits = self.misses = self.prefetches = 0

    # -- registration ----------------------------------------------------------------------------
    def _register(self, expert_id: str, layout: AdapterLayout) -> None:
        self._plans.clear()
        for m in layout.modules:
            if m.module not in self.layers:
                base = self.backbone.get_submodule(m.module)
                layer = SwapLoraLinear(base)
                set_submodule(self.backbone, m.module, layer)
                self.layers[m.module] = layer
                self._originals[m.module] = base
        if self.verify == "sha256":
            self._digests[expert_id] = sha256_file(layout.weights)

    # -- host buffers -------------------------------------------------------------------------------
    def _spare(self, nbytes: int) -> torch.Tensor | None:
        with self._cache_lock:
            for i, buf in enumerate(self._spares):
                if buf.numel() >= nbytes and buf is not self._active_host:
                    return self._spares.pop(i)
            return None

    def _retire(self, buf: torch.Tensor | None) -> None:
        """Keep one retired buffer for reuse (reusing touched memory avoids page faults).

        Called with ``_cache_lock`` held, or from ``_read`` before the buffer was shared.
        """
        if buf is None or any(buf is c for c in self._cache.values()) or buf is self._active_host:
            return
        self._spares = sorted([*self._spares, buf], key=lambda t: -t.numel())[:1]

    def _read(self, expert_id: str) -> torch.Tensor:
        layout = self.layouts[expert_id]
        buf = self._spare(layout.file_bytes)
        try:
            buf = read_packed(layout, buffer=buf, pin=self.pin)
        except AdapterError:
            with self._cache_lock:
                self._retire(buf)
            raise
        if self.verify == "sha256":
            got = hashlib.sha256(memoryview(buf[: layout.file_bytes].numpy())).hexdigest()
            if got != self._digests[expert_id]:
                with self._cache_lock:
                    self._retire(buf)
                raise AdapterError(f"{layout.weights}: checksum changed since registration; the file is corrupt — refusing it")
        return buf

    def _remember(self, expert_id: str, buf: torch.Tensor) -> None:
        """File a buffer in the LRU, evicting the least recently used (``_cache_lock`` held)."""
        if self.lru_size == 0:
            return
        self._cache[expert_id] = buf
        self._cache.move_to_end(expert_id)
        while len(self._cache) > self.lru_size:
            _, old = self._cache.popitem(last=False)
            self._retire(old)

    def _host_bytes(self, expert_id: str) -> torch.Tensor:
        """The adapter's file bytes in host memory: from the LRU, a finished prefetch, or disk."""
        fut = self._pending.pop(expert_id, None)
        if fut is not None:
            try:
                fut.result()
            except AdapterError:
                pass  # read it again below and refuse with the message of this activation
        with self._cache_lock:
            if expert_id in self._cache:
                self.hits += 1
                self._cache.move_to_end(expert_id)
                return self._cache[expert_id]
        self.misses += 1
        return self._read(expert_id)

    # -- the regime -------------------------------------------------------------------------------
    def _plan(self, expert_id: str) -> _Plan:
        plan = self._plans.get(expert_id)
        if plan is None:
            plan = self._plans[expert_id] = _make_plan(self.layouts[expert_id], self.layers)
        return plan

    def _install(self, expert_id: str) -> None:
        layout = self.layouts[expert_id]
        plan = self._plan(expert_id)
        host = self._host_bytes(expert_id)  # raises AdapterError before anything changes
        if self.device.type == "cuda":
            dev = torch.empty(layout.file_bytes, dtype=torch.uint8, device=self.device)
            dev.copy_(host[: layout.file_bytes], non_blocking=self.pin)
            torch.cuda.current_stream(self.device).synchronize()  # the switch is over when the bytes are there
        else:
            dev = host
        for f in plan.clears:
            f.a = f.b = None
        if plan.dtype is not None:
            flat = dev[: layout.file_bytes].view(plan.dtype)
            for g in plan.groups:
                view = flat.as_strided(g.shape, g.stride, g.offset)
                for f, i in g.a_members:
                    f.a, f.ia = view, i
                for f, i in g.b_members:
                    f.b, f.ib = view, i
        else:
            for f, ea, eb, dtype in plan.singles:
                f.a, f.b = tensor_view(dev, ea, dtype)[None], tensor_view(dev, eb, dtype)[None]
                f.ia = f.ib = 0
        for f, scaling in plan.scales:
            f.scaling = scaling
        with self._cache_lock:
            previous = self._active_host
            self._active_host, self._active_dev = host, (dev if dev is not host else None)
            self._remember(expert_id, host)
            self._retire(previous)

    def _forward(self, inputs: Inputs) -> Outputs:
        return call_backbone(self.backbone, inputs)

    def prefetch(self, expert_id: str) -> Future:
        """Read ``expert_id``'s adapter into the host LRU in a background thread.

        The current expert keeps serving meanwhile; a later ``activate`` waits for the read if it is
        still running. A refused file surfaces at that ``activate`` (or from the returned future).

        Raises:
            InputError: when ``lru_size`` is 0 (there is nowhere to keep the bytes).
        """
        self._check_known(expert_id)
        if self.lru_size == 0:
            raise InputError("prefetch needs a host LRU; build the disk-swap regime with lru_size >= 1")
        with self._lock, self._cache_lock:
            if expert_id in self._cache or expert_id in self._pending:
                fut: Future = Future()
                fut.set_result(None)
                return self._pending.get(expert_id, fut)
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="moira-prefetch")
            self.prefetches += 1
            layout = self.layouts[expert_id]

            def job() -> None:
                buf = read_packed(layout, pin=self.pin)
                with self._cache_lock:
                    self._remember(expert_id, buf)

            fut = self._pool.submit(job)
            self._pending[expert_id] = fut
            return fut

    def _held_objects(self) -> list[Any]:
        with self._cache_lock:
            held: list[Any] = [self.backbone, *self._cache.values(), *self._spares]
        if self._active_host is not None:
            held.append(self._active_host)
        if self._active_dev is not None:
            held.append(self._active_dev)
        return held

    def _adapters_held(self) -> int:
        with self._cache_lock:
            return len(set(self._cache) | ({self.active} if self.active else set()))

    def _extra_stats(self) -> dict[str, Any]:
        with self._cache_lock:
            host = [*self._cache.values(), *self._spares]
            host += [self._active_host] if self._active_host is not None else []
        return {
            "lru_size": self.lru_size,
            "lru_hits": self.hits,
            "lru_misses": self.misses,
            "prefetches": self.prefetches,
            "host_buffer_bytes": module_bytes(*host),
            "pinned": self.pin,
        }

    def _close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        for name, base in self._originals.items():
            set_submodule(self.backbone, name, base)
        self._originals.clear()
        self.layers.clear()
        self._cache.clear()
        self._spares.clear()
        self._active_host = self._active_dev = None
