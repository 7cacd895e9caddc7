"""Cache folders that are written whole and checked at every read (the ONNX export of MiniLM, the
dequantised SmolLM2): a marker file records each file's size and sha256, so a corrupt or truncated
file is seen and the folder rebuilt. Standard library only (``moira route`` loads it without torch)."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from moira.provenance import sha256_file

__all__ = ["folder_is_intact", "write_marker"]


def write_marker(folder: Path, marker: str, fmt: int, **extra: Any) -> None:
    """Write ``folder/marker``: the format, ``extra`` and every file of the folder (size, sha256)."""
    files = {f.name: {"size": f.stat().st_size, "sha256": sha256_file(f)} for f in sorted(folder.iterdir()) if f.is_file()}
    (folder / marker).write_text(json.dumps({"format": fmt, **extra, "files": files}, indent=1))


def folder_is_intact(folder: Path, marker: str, fmt: int, required: Iterable[str] = ()) -> bool:
    """Whether ``folder`` holds a marker of format ``fmt`` listing the ``required`` files (at least
    one file), and every listed file has the recorded size and sha256."""
    try:
        data = json.loads((folder / marker).read_text())
        files = data.get("files")
        if data.get("format") != fmt or not files or any(name not in files for name in required):
            return False
        for name, info in files.items():
            f = folder / name
            if f.stat().st_size != info["size"] or sha256_file(f) != info["sha256"]:
                return False
        return True
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False
