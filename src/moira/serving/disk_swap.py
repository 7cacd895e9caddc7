"""``disk-swap``: one backbone, the active adapter read from its safetensors file on demand.

A swap is one ``readinto`` of the whole weights file into a reused (pinned, on CUDA) host buffer,
a header check against the validated layout, and zero-copy tensor views into that buffer — on
CUDA one host→device copy of the packed bytes. So it costs about one raw read of the file, which
``moira bench serving`` measures beside it. A bounded host-memory LRU keeps recently used
adapters' bytes, so returning to one of them skips the disk; ``prefetch(expert_id)`` reads an
adapter into the LRU in a background thread while the current one keeps serving (the router
decides before the episode starts, so the next expert is often known early).

**Buffer ownership** (see :mod:`moira.serving.host_buffers`): every host buffer belongs to exactly
one of an LRU entry, the active expert, an activation's claim, a read in flight, or the spare. An
activation claims its bytes (LRU hit) or a spare (miss) in one step under the buffer lock, so the
prefetch thread can never evict or recycle bytes an activation is about to install; the prefetch
thread reads into a buffer it owns without holding any lock and files it in one step. Two locks:
the regime lock (activations and forward passes, one at a time) and the buffer lock (held only for
bookkeeping, never while reading or waiting), always taken in that order.

An expert with no adapter (``None`` in ``adapters``) is the bare backbone: installing it clears
every swap slot.
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import torch
from torch import nn

from moira.errors import AdapterError, InputError
from moira.provenance import sha256_file
from moira.serving.adapters import AdapterLayout, read_packed
from moira.serving.base import Inputs, Outputs, RegimeBase, call_backbone, register_regime
from moira.serving.host_buffers import HostBuffers
from moira.serving.multi_lora import set_submodule
from moira.serving.stats import module_bytes
from moira.serving.swap_plan import SwapLoraLinear, SwapPlan, apply_plan, clear_all, make_plan

@register_regime("disk-swap")
class DiskSwapRegime(RegimeBase):
    """One backbone and one active adapter, loaded from disk on demand.

    Args:
        backbone: wrapped in place (every module any adapter targets gets a swap slot).
        adapters: expert id → PEFT adapter folder (None: the bare backbone under that id).
        device: where the backbone and the active adapter live.
        checksums: expert id → sha256 of the weights file (checked at registration).
        lru_size: how many adapters' bytes stay in host memory, the active one included (0: every
            switch reads the file). A prefetched entry may sit beside the active one when it is 1.
        verify: ``"header"`` (a swap checks size and header against the validated file) or
            ``"sha256"`` (also hashes the bytes read, catching silent corruption of tensor data).
        pin_memory: page-locked host buffers on CUDA (ignored on CPU).
    """

    def __init__(
        self,
        backbone: nn.Module,
        adapters: Mapping[str, str | Path | None],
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
        self.verify = verify
        self.pin = pin_memory and self.device.type == "cuda"
        self.backbone = backbone.to(self.device).eval()
        self.layers: dict[str, SwapLoraLinear] = {}
        self._originals: dict[str, nn.Linear] = {}
        self._digests: dict[str, str] = {}
        # Per expert, how to install it (computed at first use; reset when layers are added).
        self._plans: dict[str, SwapPlan] = {}
        for eid, lay in self.layouts.items():
            self._register(eid, lay)
        self._buffers = HostBuffers(lru_size)  # the one copy of the bound: see ``lru_size``
        # The active adapter's bytes on the device (CUDA only; on CPU the host buffer is used).
        self._active_dev: torch.Tensor | None = None
        # Guards ``_buffers`` only, and is never held while reading a file or waiting: the prefetch
        # thread takes it to file what it read while an activation (holding the regime lock) waits.
        self._cache_lock = threading.Lock()
        self._pool: ThreadPoolExecutor | None = None
        self._closing = False
        self.prefetches = 0
        # Experts removed at run time (guarded by the buffer lock): a prefetch of one, started before
        # its removal, files nothing, and no new prefetch of it starts.
        self._gone: set[str] = set()

    @property
    def lru_size(self) -> int:
        """How many adapters' bytes stay in host memory, the active one included."""
        return self._buffers.lru_size

    @lru_size.setter
    def lru_size(self, n: int) -> None:
        # The bound lives in ``HostBuffers`` alone: a copy on the regime that the buffers never saw
        # would make a resized LRU read every switch from disk while reporting hits' size.
        if n < 0:
            raise InputError(f"lru_size must be >= 0, got {n}")
        with self._cache_lock:
            self._buffers.resize(n)

    # -- registration ----------------------------------------------------------------------------
    def _register(self, expert_id: str, layout: AdapterLayout | None) -> None:
        if getattr(self, "_cache_lock", None) is not None:  # (after construction: an expert added at run time)
            with self._cache_lock:
                self._gone.discard(expert_id)
        if layout is None:
            return  # the bare backbone needs no slots and no checksum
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

    def _unregister(self, expert_id: str) -> None:
        # A prefetch of it still reading sees it gone and files nothing (it takes only the buffer
        # lock); the layers stay wrapped (they add nothing while empty).
        with self._cache_lock:
            self._gone.add(expert_id)
            fut = self._buffers.reads.get(expert_id)
        if fut is not None:
            try:
                fut.result()
            except Exception:  # noqa: BLE001 - a failed read filed nothing
                pass
        if self.active == expert_id:
            clear_all(self.layers)
            self._active_dev = None
        with self._cache_lock:
            self._buffers.forget(expert_id)
        self._plans.pop(expert_id, None)
        self._digests.pop(expert_id, None)

    # -- reading ----------------------------------------------------------------------------------
    def _read(self, expert_id: str, layout: AdapterLayout, buf: torch.Tensor | None) -> torch.Tensor:
        """Read the file into ``buf`` (or a new buffer); called without any lock held."""
        buf = read_packed(layout, buffer=buf, pin=self.pin)
        if self.verify == "sha256":
            got = hashlib.sha256(memoryview(buf[: layout.file_bytes].numpy())).hexdigest()
            if got != self._digests[expert_id]:
                raise AdapterError(f"{layout.weights}: checksum changed since registration; the file is corrupt — refusing it")
        return buf

    def _claim_bytes(self, expert_id: str, layout: AdapterLayout) -> torch.Tensor:
        """The adapter's file bytes in a host buffer this activation owns: from the LRU, a finished
        prefetch, or disk. Raises ``AdapterError`` (owning nothing) before anything changes."""
        while True:
            with self._cache_lock:
                fut = self._buffers.reads.get(expert_id)
                if fut is None:
                    buf, holds = self._buffers.claim(expert_id, layout)
                    break
            # A prefetch of this expert is reading: wait for it without the buffer lock (it needs
            # the lock to file its bytes). A failed read is retried below, refused with this
            # activation's own message.
            try:
                fut.result()
            except Exception:  # read again below; a refusal then carries this activation's message
                pass
        if holds:
            return buf
        try:
            return self._read(expert_id, layout, buf)
        except BaseException:
            with self._cache_lock:
                self._buffers.unclaim(expert_id, buf, holds=False)
            raise

    # -- the regime -------------------------------------------------------------------------------
    def _plan(self, expert_id: str, layout: AdapterLayout) -> SwapPlan:
        plan = self._plans.get(expert_id)
        if plan is None:
            plan = self._plans[expert_id] = make_plan(layout, self.layers)
        return plan

    def _install(self, expert_id: str) -> None:
        layout = self.layouts[expert_id]
        if layout is None:  # the bare backbone: no adapter at any layer
            clear_all(self.layers)
            with self._cache_lock:
                self._buffers.commit(expert_id, None)
            self._active_dev = None
            return
        plan = self._plan(expert_id, layout)
        host = self._claim_bytes(expert_id, layout)  # owned by this activation from here on
        try:
            if self.device.type == "cuda":
                dev = torch.empty(layout.file_bytes, dtype=torch.uint8, device=self.device)
                dev.copy_(host[: layout.file_bytes], non_blocking=self.pin)
                torch.cuda.current_stream(self.device).synchronize()  # the switch is over when the bytes are there
            else:
                dev = host
        except BaseException:  # e.g. out of device memory: the previous expert stays installed
            with self._cache_lock:
                self._buffers.unclaim(expert_id, host, holds=True)
            raise
        apply_plan(plan, dev, layout.file_bytes)
        with self._cache_lock:
            self._buffers.commit(expert_id, host)
        self._active_dev = dev if dev is not host else None

    def _forward(self, inputs: Inputs) -> Outputs:
        return call_backbone(self.backbone, inputs)

    def prefetch(self, expert_id: str) -> Future:
        """Read ``expert_id``'s adapter into the host LRU in a background thread.

        The current expert keeps serving meanwhile (this call does not wait for a running forward
        pass); a later ``activate`` waits for the read if it is still running. A refused file
        surfaces at that ``activate`` (or from the returned future).

        Returns:
            The read's future; an already finished one when the bytes are held already (in the
            LRU, or active) or the expert is the bare backbone.

        Raises:
            InputError: when ``lru_size`` is 0 (there is nowhere to keep the bytes).
        """
        self._check_known(expert_id)
        if self.lru_size == 0:
            raise InputError("prefetch needs a host LRU; build the disk-swap regime with lru_size >= 1")
        with self._cache_lock:
            if self._closing:
                raise InputError(f"the {self.name} regime was closed; build a new one to serve experts")
            # Looked up again under the buffer lock: an expert removed (or replaced) since the check
            # above is not read with its old layout.
            layout = self.layouts.get(expert_id) if expert_id not in self._gone else None
            if expert_id in self._gone or expert_id not in self.layouts:
                from moira.errors import UnknownNameError

                raise UnknownNameError(f"expert of the {self.name} regime", expert_id, self.layouts)
            running = self._buffers.reads.get(expert_id)
            if running is not None:
                return running
            if layout is None or not self._buffers.needs_read(expert_id):
                done: Future = Future()
                done.set_result(None)
                return done
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="moira-prefetch")
            self.prefetches += 1
            fut = Future()
            self._buffers.reads[expert_id] = fut
            self._pool.submit(self._prefetch_job, expert_id, layout, fut)
            return fut

    def _prefetch_job(self, expert_id: str, layout: AdapterLayout, fut: Future) -> None:
        with self._cache_lock:
            spare = self._buffers.take_spare(layout.file_bytes)  # owned by this read from here on
        try:
            buf = self._read(expert_id, layout, spare)  # no lock held: serving goes on meanwhile
        except Exception as err:
            with self._cache_lock:
                self._buffers.finish_read(expert_id, None)
                self._buffers.give_spare(spare)
            fut.set_exception(err)
            return
        with self._cache_lock:
            stale = self._closing or expert_id in self._gone or self.layouts.get(expert_id) is not layout
            self._buffers.finish_read(expert_id, None if stale else buf)
            if stale:
                self._buffers.give_spare(buf)
        fut.set_result(None)

    # -- accounting -------------------------------------------------------------------------------
    def _held_objects(self) -> list[Any]:
        with self._cache_lock:
            held: list[Any] = [self.backbone, *self._buffers.held()]
        if self._active_dev is not None:
            held.append(self._active_dev)
        return held

    def _adapters_held(self) -> int:
        with self._cache_lock:
            return self._buffers.adapters_held()

    def _extra_stats(self) -> dict[str, Any]:
        with self._cache_lock:
            b = self._buffers
            return {
                "lru_size": self.lru_size,
                "lru_hits": b.hits,
                "lru_misses": b.misses,
                # LRU entries whose bytes did not start with their file's header (re-read instead).
                "lru_rejected": b.rejected,
                "prefetches": self.prefetches,
                "host_buffer_bytes": module_bytes(*b.held()),
                "pinned": self.pin,
            }

    def _close(self) -> None:
        with self._cache_lock:
            self._closing = True
        if self._pool is not None:
            self._pool.shutdown(wait=True)  # queued reads run and see ``_closing``: nothing is filed
            self._pool = None
        for name, base in self._originals.items():
            set_submodule(self.backbone, name, base)
        self._originals.clear()
        self.layers.clear()
        with self._cache_lock:
            self._buffers.clear()
        self._active_dev = None
