"""Where a result came from: every benchmark's result file records the code revision it ran."""

from __future__ import annotations

import subprocess
from pathlib import Path


def git_revision(short: bool = False) -> str:
    """The checkout's HEAD commit, or "unknown" outside a git checkout (an installed wheel)."""
    cmd = ["git", "rev-parse", *(["--short"] if short else []), "HEAD"]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=5, cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"
