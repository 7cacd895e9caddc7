"""Who owns each host buffer of the disk-swap regime.

Every host buffer (a flat uint8 tensor holding one adapter file's bytes) has exactly one owner:

==================  ========================================================================
owner               meaning
==================  ========================================================================
an LRU entry        a recently used (or prefetched) adapter's bytes, keyed by expert id
the active expert   the bytes the backbone's swap slots point into right now (CPU) or were
                    copied from (CUDA); never in the LRU, so nothing evicts it
a claim             taken out of the LRU (a hit) or out of the spares (a miss, to read into)
                    by an activation that has not committed yet; nobody else can reach it
an in-flight read   taken out of the spares by the prefetch thread, read without any lock
a spare             free memory kept for reuse (faulted-in pages, pinned on CUDA): at most one
==================  ========================================================================

A buffer moves between owners only inside one method of :class:`HostBuffers`, so a lookup and the
move to the next owner are one step. The class holds no lock itself: ``DiskSwapRegime`` calls it
only with its buffer lock held, and never holds that lock while reading a file or waiting.

``lru_size`` counts the active expert's bytes too. One exception keeps ``prefetch`` useful with
``lru_size=1``: a prefetched entry never evicts itself, so it may sit beside the active bytes.
"""

from __future__ import annotations

import struct
from collections import OrderedDict
from concurrent.futures import Future

import torch

from moira.serving.adapters import AdapterLayout


def holds_file(buf: torch.Tensor, layout: AdapterLayout) -> bool:
    """Whether ``buf`` starts with ``layout``'s validated file header.

    A cheap sanity check, not an identity check: adapters with the same targets, ranks and dtypes
    have byte-identical headers, so it cannot tell one such expert's bytes from another's (buffer
    ownership is what keeps them apart); it catches a buffer holding another layout or overwritten.
    """
    n = len(layout.header)
    if buf.numel() < layout.file_bytes:
        return False
    head = bytes(buf[: 8 + n].numpy())
    return struct.unpack("<Q", head[:8])[0] == n and head[8:] == layout.header


class HostBuffers:
    """The LRU, the active bytes, the spare and the reads in flight of one disk-swap regime.

    Args:
        lru_size: how many adapters' bytes stay in host memory, the active one included.
    """

    def __init__(self, lru_size: int):
        self.lru_size = lru_size
        # expert id → its file's bytes, least recently used first. Never holds the active expert.
        self.lru: OrderedDict[str, torch.Tensor] = OrderedDict()
        # Free buffers for reuse, largest first (at most one).
        self.spares: list[torch.Tensor] = []
        # The active expert and its bytes (None bytes: the bare backbone, or nothing active yet).
        self.active_id: str | None = None
        self.active: torch.Tensor | None = None
        # The expert an activation has claimed but not committed yet.
        self.claimed: str | None = None
        # expert id → future of a prefetch read in flight. A read removes its own entry when it
        # files its bytes (or fails), so a finished future is never handed out for an entry that
        # has since left the LRU.
        self.reads: dict[str, Future] = {}
        self.hits = self.misses = self.rejected = 0

    def resize(self, lru_size: int) -> None:
        """A new bound; entries over it are evicted (least recently used first) at once."""
        self.lru_size = lru_size
        self._evict()

    # -- spares -----------------------------------------------------------------------------------
    def take_spare(self, nbytes: int) -> torch.Tensor | None:
        """A spare of at least ``nbytes`` (now owned by the caller), or None."""
        for i, buf in enumerate(self.spares):
            if buf.numel() >= nbytes:
                return self.spares.pop(i)
        return None

    def give_spare(self, buf: torch.Tensor | None) -> None:
        """Take back a buffer the caller owned and no longer needs (only the largest is kept)."""
        if buf is None:
            return
        if not self.spares or buf.numel() > self.spares[0].numel():
            self.spares = [buf]

    # -- the LRU ----------------------------------------------------------------------------------
    def _file(self, expert_id: str, buf: torch.Tensor, keep: bool) -> None:
        """Make ``buf`` (owned by the caller) the LRU entry of ``expert_id``, then evict down to the
        bound; with ``keep`` the new entry itself is never the one evicted."""
        if self.lru_size == 0 or expert_id in self.lru or expert_id in (self.active_id, self.claimed):
            self.give_spare(buf)  # already held elsewhere: one owner per expert's bytes as well
            return
        self.lru[expert_id] = buf
        self._evict(keep=expert_id if keep else None)

    def _evict(self, keep: str | None = None) -> None:
        held = 1 if self.active is not None else 0
        while len(self.lru) + held > self.lru_size:
            victim = next((k for k in self.lru if k != keep), None)
            if victim is None:
                return
            self.give_spare(self.lru.pop(victim))

    # -- an activation ----------------------------------------------------------------------------
    def claim(self, expert_id: str, layout: AdapterLayout) -> tuple[torch.Tensor | None, bool]:
        """Take ``expert_id``'s bytes out of the LRU, or a spare to read them into.

        Call only when no read of ``expert_id`` is in flight (wait for ``reads[expert_id]`` first).

        Returns:
            (buffer now owned by the caller or None, whether it already holds the file). An LRU
            entry whose header is not the file's is not trusted: it becomes the buffer to read into.
        """
        self.claimed = expert_id
        buf = self.lru.pop(expert_id, None)
        if buf is not None:
            if holds_file(buf, layout):
                self.hits += 1
                return buf, True
            self.rejected += 1
        self.misses += 1
        if buf is not None and buf.numel() >= layout.file_bytes:
            return buf, False
        self.give_spare(buf)
        return self.take_spare(layout.file_bytes), False

    def unclaim(self, expert_id: str, buf: torch.Tensor | None, holds: bool) -> None:
        """An activation failed: its buffer goes back to the LRU (it still holds the file) or spares."""
        self.claimed = None
        if holds and buf is not None:
            self._file(expert_id, buf, keep=False)
        else:
            self.give_spare(buf)

    def commit(self, expert_id: str, buf: torch.Tensor | None) -> None:
        """``expert_id`` is installed from ``buf`` (None: the bare backbone); the previously active
        bytes become the most recent LRU entry (or a spare when there is no LRU)."""
        prev_id, prev = self.active_id, self.active
        self.claimed = None
        self.active_id, self.active = expert_id, buf
        if prev is not None and prev_id is not None:
            self._file(prev_id, prev, keep=False)
        self._evict()

    # -- prefetch ---------------------------------------------------------------------------------
    def needs_read(self, expert_id: str) -> bool:
        """Whether a prefetch of ``expert_id`` has anything to do (no bytes held, no read running)."""
        return not (
            expert_id in self.lru or expert_id in self.reads or expert_id in (self.active_id, self.claimed)
        )

    def finish_read(self, expert_id: str, buf: torch.Tensor | None) -> None:
        """A prefetch read ended: its bytes (None: it failed) become the newest LRU entry."""
        self.reads.pop(expert_id, None)
        if buf is not None:
            self._file(expert_id, buf, keep=True)

    def forget(self, expert_id: str) -> None:
        """``expert_id`` is no longer served: its bytes (LRU entry, or active) become the spare."""
        buf = self.lru.pop(expert_id, None)
        if self.active_id == expert_id:
            buf, self.active_id, self.active = self.active, None, None
        self.give_spare(buf)

    # -- accounting -------------------------------------------------------------------------------
    def held(self) -> list[torch.Tensor]:
        """Every buffer held between operations (reads in flight are not counted)."""
        return [*self.lru.values(), *self.spares, *([self.active] if self.active is not None else [])]

    def adapters_held(self) -> int:
        return len(self.lru) + (1 if self.active is not None else 0)

    def clear(self) -> None:
        self.lru.clear()
        self.spares.clear()
        self.active_id = self.active = self.claimed = None
