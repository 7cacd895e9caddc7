"""A real ``moira serve`` process on loopback, for tests that need a remote policy server.

Usage::

    with moira_serve("--pool", "metaworld", "--token", "s3cret") as (proc, port):
        ...  # ws://127.0.0.1:<port>
"""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator

__all__ = ["moira_serve", "start_moira_serve", "stop_process"]


def start_moira_serve(*args: str, timeout_s: float = 180.0) -> tuple[subprocess.Popen, int]:
    """Start ``moira serve --port 0 ARGS`` with this interpreter; (process, the port it listens on)."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "moira.cli.main", "serve", "--port", "0", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    seen = []
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
        seen.append(line)
        m = re.search(r"listening on ws://\S+:(\d+)", line)
        if m:
            return proc, int(m.group(1))
    stop_process(proc)
    raise RuntimeError("moira serve did not start:\n" + "".join(seen))


def stop_process(proc: subprocess.Popen, timeout_s: float = 20.0) -> None:
    """Terminate ``proc`` (kill it if it does not exit in time)."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@contextlib.contextmanager
def moira_serve(*args: str) -> Iterator[tuple[subprocess.Popen, int]]:
    proc, port = start_moira_serve(*args)
    try:
        yield proc, port
    finally:
        stop_process(proc)
