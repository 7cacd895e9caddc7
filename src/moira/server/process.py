"""``moira serve`` in a child process on a loopback port: for the server benchmark, the tests and the
examples (one way of starting one).

The child's output is read by a daemon thread for as long as it runs, so a server that logs a lot
never blocks on a full pipe; its last lines are kept for error messages. Standard library only.

Usage::

    with ServerProcess(["--pool", "metaworld", "--token", "s3cret"]) as srv:
        ...  # ws://127.0.0.1:<srv.port>
"""

from __future__ import annotations

import collections
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

from moira.errors import InputError

__all__ = ["ServerProcess"]

_LISTEN = re.compile(r"listening on ws://(\S+):(\d+)")


class ServerProcess:
    """``moira serve --host 127.0.0.1 --port 0 ARGS`` with this interpreter; stops when the block ends.

    Args:
        args: ``moira serve`` options (``--pool``, ``--regime``, ...).
        timeout_s: how long to wait for it to listen.
        env: variables added to this process's environment.
        module: what ``python -m`` runs (a stand-in such as ``moira.testing.tiny_server`` speaks the same banner).

    Attributes:
        port: the port it listens on.
        banner: its first two lines (where it listens; what it serves).
    """

    def __init__(self, args: Sequence[str], timeout_s: float = 180.0, env: dict[str, str] | None = None,
                 module: Sequence[str] = ("moira.cli.main", "serve")):
        self.args, self.timeout_s, self.module = list(args), timeout_s, list(module)
        self.env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", **(env or {})}
        self.proc: subprocess.Popen | None = None
        self.port = 0
        self.banner: list[str] = []
        self._tail: collections.deque[str] = collections.deque(maxlen=200)
        self._listening = threading.Event()

    def start(self) -> ServerProcess:
        cmd = [sys.executable, "-m", *self.module, "--host", "127.0.0.1", "--port", "0", *self.args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=self.env)
        threading.Thread(target=self._read, name="moira-serve-output", daemon=True).start()
        deadline = time.monotonic() + self.timeout_s
        while not self._listening.wait(0.05):
            if self.proc.poll() is not None:
                self._listening.wait(1.0)  # the reader may still be on the last lines
                if self._listening.is_set():
                    break
                raise InputError(f"moira serve exited with code {self.proc.returncode} before listening: {self.output[-2000:]}")
            if time.monotonic() > deadline:
                self.stop()
                raise InputError(f"moira serve did not listen within {self.timeout_s:.0f} s: {self.output[-2000:]}")
        return self

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self._tail.append(line)
            if self._listening.is_set():
                continue
            m = _LISTEN.search(line)
            if m and not self.banner:
                self.port = int(m.group(2))
                self.banner.append(line)
            elif self.banner and line.startswith("moira serve:"):  # the next banner line: what it serves
                self.banner.append(line)
                self._listening.set()
        if self.banner:  # it listened and then ended: start() sees the exit
            self._listening.set()

    @property
    def output(self) -> str:
        """The child's last lines of output."""
        return "\n".join(self._tail)

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 15.0) -> int | None:
        """Terminate it (kill it if it does not exit in time); its exit code."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()
