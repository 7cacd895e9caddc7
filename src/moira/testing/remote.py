"""A remote expert double: an openpi-protocol websocket server on loopback that answers late, or never.

Metadata on connect, then one reply per request: a constant (H, A) chunk (the request count of its
connection, so a test can tell connections apart) after ``delay_s`` seconds, or never while
``delay_s`` is None (a hung server that accepted the connection). ``hold`` pauses every reply until
``release`` is set. It records each connection's prompts. Used by the remote-expert tests and the
fleet benchmark's slow and hung remote scenarios.

Usage::

    stub = StubRemote(horizon=4, action_dim=2)
    ...  # an expert with policy: {kind: remote, url: stub.url}
    stub.delay_s = None        # from now on it never answers
    stub.stop()
"""

from __future__ import annotations

import threading
import time

import numpy as np

__all__ = ["StubRemote"]


class StubRemote:
    """See the module docstring.

    Args:
        horizon, action_dim: the chunk shape it answers with.
        delay_s: seconds before each reply (None: never).
        hold: start with replies paused until ``release`` is set.
    """

    def __init__(self, horizon: int = 4, action_dim: int = 2, delay_s: float | None = 0.0, hold: bool = False):
        from websockets.sync.server import serve

        from moira import wire

        self.horizon, self.action_dim, self.delay_s = horizon, action_dim, delay_s
        self.release = threading.Event()
        if not hold:
            self.release.set()
        self.received = threading.Event()
        self.connections: list[list[str]] = []
        self.closed = 0
        self._stopping = threading.Event()

        def handler(ws) -> None:  # type: ignore[no-untyped-def]
            mine: list[str] = []
            self.connections.append(mine)
            ws.send(wire.packb({"action_horizon": horizon, "action_dim": action_dim}))
            try:
                for msg in ws:
                    mine.append(str(wire.unpackb(msg).get("prompt")))
                    self.received.set()
                    if not self._answer_when_due():
                        return
                    ws.send(wire.packb({"actions": np.full((horizon, action_dim), len(mine), np.float32)}))
            except Exception:  # noqa: BLE001 - the client went away
                pass
            finally:
                self.closed += 1

        self.server = serve(handler, "127.0.0.1", 0)
        threading.Thread(target=self.server.serve_forever, name="stub-remote", daemon=True).start()
        self.url = f"ws://127.0.0.1:{self.server.socket.getsockname()[1]}"

    def _answer_when_due(self) -> bool:
        """Wait for the reply's time; False when the server stops first (a hung one never answers).
        Blocking waits, no polling: the stub may share a process with a load generator."""
        self.release.wait()
        if self._stopping.is_set():
            return False
        delay = self.delay_s
        if delay is None:
            self._stopping.wait()
            return False
        return not self._stopping.wait(delay)

    def stop(self) -> None:
        self._stopping.set()
        self.release.set()
        self.server.shutdown()
