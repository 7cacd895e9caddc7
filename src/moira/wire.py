"""msgpack-numpy frames, interchangeable with openpi-client's ``msgpack_numpy`` (0.1.2).

An array travels as a msgpack map ``{b"__ndarray__": True, b"data": <raw bytes>, b"dtype": "<f4",
b"shape": [H, A]}`` and a numpy scalar as ``{b"__npgeneric__": True, b"data": <item>, b"dtype": ...}``
(the keys are msgpack *bin*, as openpi packs and reads them, so a user's map with a *str* key
``"__ndarray__"`` stays a map). Everything else is plain msgpack. Nothing is ever unpickled: object,
void (structured) and complex dtypes are refused both ways,
and a decoded array must describe exactly the bytes it carries.

This module needs numpy and msgpack only (the torch-free client uses it).

Usage::

    frame = packb({"observation/state": np.zeros(39, np.float32), "prompt": "push the puck"})
    obs = unpackb(frame, max_bytes=1 << 20)     # WireError (an InputError) on anything malformed
"""

from __future__ import annotations

import functools
import math
from typing import Any

import msgpack
import numpy as np

from moira.errors import InputError

__all__ = ["DEFAULT_MAX_FRAME_BYTES", "FrameTooLargeError", "WireError", "check_dtype", "packb", "unpackb"]

# Frames above this size are refused before decoding (a Meta-World observation is ~250 bytes; two
# 224×224 RGB images are ~300 kB).
DEFAULT_MAX_FRAME_BYTES = 16 * 1024 * 1024

# dtype kinds a frame may carry: bool, signed and unsigned integers, floats, fixed-width strings.
# O (object: pickle), V (void / structured) and c (complex) are refused, as openpi-client does.
_ALLOWED_KINDS = "biufUS"
# numpy accepts at most 64 dimensions; no observation needs more than a few.
_MAX_NDIM = 32


class WireError(InputError):
    """A frame that cannot be decoded or encoded (malformed msgpack, a refused dtype, a bad array)."""


class FrameTooLargeError(WireError):
    """A frame above the receiver's size limit (refused before decoding)."""


def check_dtype(dtype: np.dtype) -> np.dtype:
    """``dtype`` if a frame may carry it, else ``WireError``."""
    if dtype.kind not in _ALLOWED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise WireError(f"dtype {dtype.str!r} (kind {dtype.kind!r}) is not accepted: only bool, integer, "
                        "float and fixed-width string arrays travel (no object, void or complex dtypes)")
    if dtype.itemsize == 0:
        raise WireError(f"dtype {dtype.str!r} has zero-width items")
    return dtype


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        check_dtype(obj.dtype)
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        check_dtype(obj.dtype)
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode a {type(obj).__name__} in a frame")


def packb(obj: Any) -> bytes:
    """One frame: ``obj`` as msgpack with numpy arrays and scalars in openpi's layout.

    Raises:
        WireError: a refused dtype, or a value msgpack cannot carry.
    """
    try:
        return msgpack.packb(obj, default=_encode, use_bin_type=True)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as err:
        raise WireError(f"cannot encode the message: {err}") from None


@functools.lru_cache(maxsize=256)
def _parse_dtype(raw: str) -> np.dtype:
    try:
        dt = np.dtype(raw)
    except (TypeError, ValueError, SyntaxError):
        raise WireError(f"unknown dtype {raw!r}") from None
    return check_dtype(dt)


def _dtype(raw: Any) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    if not isinstance(raw, str) or not 0 < len(raw) <= 16:
        raise WireError(f"an array's dtype must be a short dtype string such as '<f4', got {str(raw)[:40]!r}")
    return _parse_dtype(raw)  # refusals are not cached: lru_cache keeps results only


def _decode(obj: dict) -> Any:
    # Called for every map of a frame.
    if b"__ndarray__" in obj:
        dt = _dtype(obj.get(b"dtype"))
        shape, data = obj.get(b"shape"), obj.get(b"data")
        if not isinstance(shape, list | tuple) or len(shape) > _MAX_NDIM or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
        ):
            raise WireError(f"an array's shape must be a list of at most {_MAX_NDIM} non-negative integers, got {str(shape)[:60]}")
        if not isinstance(data, bytes):
            raise WireError(f"an array's data must be raw bytes, got {type(data).__name__}")
        need = math.prod(shape) * dt.itemsize
        if need != len(data):
            raise WireError(f"an array of shape {tuple(shape)} and dtype {dt.str} needs {need} bytes, the frame holds {len(data)}")
        return np.frombuffer(data, dtype=dt).reshape(shape)
    if b"__npgeneric__" in obj:
        dt = _dtype(obj.get(b"dtype"))
        data = obj.get(b"data")
        if isinstance(data, bool | int | float | str | bytes):
            try:
                return dt.type(data)
            except (TypeError, ValueError, OverflowError):
                pass
        raise WireError(f"a numpy scalar of dtype {dt.str} cannot hold {str(data)[:40]!r}")
    return obj


def _ext(code: int, data: bytes) -> Any:
    raise WireError(f"msgpack extension type {code} is not accepted")


def unpackb(data: bytes | bytearray | memoryview, max_bytes: int | None = DEFAULT_MAX_FRAME_BYTES) -> Any:
    """Decode one frame.

    Args:
        data: the frame's bytes.
        max_bytes: refuse larger frames before decoding them (None: no limit).

    Raises:
        WireError: oversized, malformed msgpack, trailing bytes, or an array that is refused or does not
            match its own description. The message is one line.
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError(f"a frame must be bytes, got {type(data).__name__}")
    if max_bytes is not None and len(data) > max_bytes:
        raise FrameTooLargeError(f"the frame holds {len(data)} bytes, more than this server's limit of {max_bytes}")
    try:
        return msgpack.unpackb(bytes(data), object_hook=_decode, ext_hook=_ext, raw=False, strict_map_key=True)
    except WireError:
        raise
    except msgpack.ExtraData:
        raise WireError("malformed msgpack: trailing bytes after the message") from None
    except RecursionError:
        raise WireError("malformed msgpack: nested too deeply") from None
    except Exception as err:  # msgpack raises ValueError, TypeError, StackError, FormatError, UnicodeDecodeError...
        reason = str(err).splitlines()[0][:120] if str(err) else type(err).__name__
        raise WireError(f"malformed msgpack: {reason}") from None
