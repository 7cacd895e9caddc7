"""Where a result or a file came from: the code revision a run used, and the sha256 of a file.

Imports nothing of moira, so every layer (experts, policies, serving, train, benchmarks) can use it:
there is one way to hash a file in the project, and a checksum written by ``train`` is always
verified the same way by ``serving``.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
from pathlib import Path

# Bytes hashed per read: large enough that hashing is not dominated by Python calls, small enough
# that a multi-gigabyte backbone is never held in memory at once.
_CHUNK = 1 << 22


def git_revision(short: bool = False) -> str:
    """The checkout's HEAD commit, or "unknown" outside a git checkout (an installed wheel)."""
    cmd = ["git", "rev-parse", *(["--short"] if short else []), "HEAD"]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=5, cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def load_average(ndigits: int | None = None) -> list[float] | None:
    """The machine's 1-, 5- and 15-minute load averages (what every result file records beside its
    revision: other work on the machine moves wall-clock figures), or None where the OS has none."""
    try:
        loads = os.getloadavg()
    except (AttributeError, OSError):
        return None
    return [round(x, ndigits) for x in loads] if ndigits is not None else list(loads)


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in chunks.

    Args:
        path: the file.

    Returns:
        The lowercase hex digest (what pool manifests record).

    Raises:
        OSError: when the file cannot be read.
    """
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(_CHUNK):
            h.update(block)
    return h.hexdigest()
