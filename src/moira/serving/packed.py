"""A safetensors file as packed bytes: header parsing, one-``readinto`` reads, zero-copy views.

The weights file is parsed from its documented layout (8-byte little-endian header length, a JSON
header, then the raw tensor bytes) so that a swap is one ``readinto`` of the whole file into one
(optionally pinned) buffer and zero-copy tensor views into it — no per-tensor allocations. Every
inconsistency in the header (offsets outside the file, sizes that disagree with shapes, overlaps,
non-float dtypes) is an ``AdapterError`` naming the file.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from pathlib import Path

import torch

from moira.errors import AdapterError

_DTYPES: dict[str, torch.dtype] = {
    "F64": torch.float64,
    "F32": torch.float32,
    "F16": torch.float16,
    "BF16": torch.bfloat16,
}


@dataclass(frozen=True)
class TensorEntry:
    """Where one tensor lies in a safetensors file (offsets are absolute, from the file's start)."""

    dtype: torch.dtype
    shape: tuple[int, ...]
    start: int
    end: int


def parse_header(path: Path, head: bytes | memoryview, file_bytes: int) -> tuple[bytes, dict[str, TensorEntry]]:
    """Parse a safetensors header from the file's first bytes; every inconsistency is an AdapterError.

    Args:
        path: the file, for messages.
        head: at least the first ``8 + header_len`` bytes of the file.
        file_bytes: the file's size.

    Returns:
        (the raw JSON header bytes, name → entry with absolute offsets).
    """
    if file_bytes < 8 or len(head) < 8:
        raise AdapterError(f"{path}: corrupt safetensors file (only {file_bytes} bytes, no header)")
    (n,) = struct.unpack("<Q", bytes(head[:8]))
    if n == 0 or 8 + n > file_bytes or n > 100_000_000:
        raise AdapterError(f"{path}: corrupt safetensors file (header length {n} does not fit a {file_bytes}-byte file)")
    if len(head) < 8 + n:
        raise AdapterError(f"{path}: corrupt safetensors file (truncated header)")
    header = bytes(head[8 : 8 + n])
    try:
        meta = json.loads(header)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise AdapterError(f"{path}: corrupt safetensors file (header is not valid JSON)") from None
    if not isinstance(meta, dict):
        raise AdapterError(f"{path}: corrupt safetensors file (header is not a JSON object)")
    base = 8 + n
    entries: dict[str, TensorEntry] = {}
    spans = []
    for name, info in meta.items():
        if name == "__metadata__":
            continue
        try:
            dtype_name, shape, (lo, hi) = info["dtype"], tuple(int(s) for s in info["shape"]), info["data_offsets"]
            lo, hi = int(lo), int(hi)
        except (KeyError, TypeError, ValueError):
            raise AdapterError(f"{path}: corrupt safetensors file (bad header entry for {name!r})") from None
        if dtype_name not in _DTYPES:
            raise AdapterError(f"{path}: tensor {name!r} has dtype {dtype_name}; LoRA factors must be floating point")
        dtype = _DTYPES[dtype_name]
        size = math.prod(shape) * dtype.itemsize
        if lo < 0 or hi < lo or hi - lo != size or base + hi > file_bytes:
            raise AdapterError(
                f"{path}: corrupt safetensors file (tensor {name!r} of shape {list(shape)} has offsets "
                f"[{lo}, {hi}] that do not fit its size or the {file_bytes}-byte file; truncated?)"
            )
        entries[name] = TensorEntry(dtype, shape, base + lo, base + hi)
        spans.append((lo, hi))
    spans.sort()
    for (_, h1), (l2, _) in zip(spans, spans[1:], strict=False):
        if l2 < h1:
            raise AdapterError(f"{path}: corrupt safetensors file (tensor data overlaps)")
    return header, entries


def read_head(path: Path) -> tuple[bytes, int]:
    """(the file's first ``8 + header length`` bytes, at most, and the file's size)."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        first = f.read(8)
        if len(first) < 8:
            return first, size
        (n,) = struct.unpack("<Q", first)
        rest = f.read(min(n, max(size - 8, 0), 100_000_000))
    return first + rest, size


def empty_buffer(nbytes: int, pin: bool = False) -> torch.Tensor:
    """A flat uint8 host buffer (page-locked when ``pin`` and CUDA is available)."""
    pin = pin and torch.cuda.is_available()
    return torch.empty(nbytes, dtype=torch.uint8, pin_memory=pin)


def read_into(path: Path, buffer: torch.Tensor) -> int:
    """Read a whole file into the front of a preallocated uint8 host buffer with one ``readinto``."""
    view = memoryview(buffer.numpy()).cast("B")
    with open(path, "rb", buffering=0) as f:
        got = 0
        while got < len(view):
            n = f.readinto(view[got:])
            if not n:
                break
            got += n
    return got


def tensor_view(buffer: torch.Tensor, entry: TensorEntry, dtype: torch.dtype | None = None) -> torch.Tensor:
    """A tensor over ``buffer`` bytes (zero-copy when aligned and of the wanted dtype, else a copy)."""
    raw = buffer[entry.start : entry.end]
    if entry.start % entry.dtype.itemsize == 0:
        t = raw.view(entry.dtype).view(entry.shape)
    else:  # unaligned data: copy out (never happens with files written by safetensors)
        t = raw.clone().view(entry.dtype).view(entry.shape)
    return t if dtype is None or dtype == entry.dtype else t.to(dtype)
