"""Remote experts: an openpi-protocol websocket policy server as one expert of a pool.

MoIRA is the client (``moira serve``, openpi's ``serve_policy.py`` or anything speaking the same
frames): connect with ``Authorization: Api-Key <token>`` when a token is set, read the metadata
frame, then per request send msgpack(observation) and read msgpack({"actions": (H, A), ...}); a
text frame is the server's error. Every wait is bounded by ``timeout_s``: a server that is down,
slow or gone fails the requests of *its* expert with :class:`RemoteExpertError` naming the expert
and the URL. For ``retry_after_s`` after a failure its requests fail at once (a slow server would
otherwise hold every batch it is part of for ``timeout_s`` again); then one request tries to connect
again (a restarted server is picked up).

Usage::

    policy = RemotePolicy("ws://10.0.0.5:8000", token="s3cret", timeout_s=5, expert_id="pi0_libero")
    policy.infer({"observation/state": state, "prompt": "put the bowl on the plate"})["actions"]
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from moira.errors import BackendError, require_package

__all__ = ["RemoteExpertError", "RemotePolicy", "remote_backend"]


class RemoteExpertError(BackendError):
    """A remote expert's server is unreachable, too slow, refused a request or answered badly."""

    def __init__(self, expert_id: str, url: str, reason: str):
        self.expert_id, self.url = expert_id, url
        super().__init__(f"remote expert {expert_id!r} at {url}: {reason}")


def _token(token: str | None) -> str | None:
    """``$NAME`` reads the environment variable NAME (tokens stay out of manifests)."""
    if token and token.startswith("$"):
        return os.environ.get(token[1:]) or None
    return token


class RemotePolicy:
    """One openpi websocket server as a ``Policy`` (``infer`` / ``reset``); thread-safe, one request at a time.

    Args:
        url: ``ws://host:port`` (or ``wss://``).
        token: API key (``$NAME``: from the environment).
        timeout_s: bound on connecting, on the metadata frame and on each reply.
        expert_id: the pool's id for this expert, for messages.
        retry_after_s: after a failure, requests fail at once for this long (default: ``timeout_s``, at most 5 s).
    """

    def __init__(self, url: str, token: str | None = None, timeout_s: float = 10.0, expert_id: str = "remote",
                 retry_after_s: float | None = None):
        require_package("websockets", "moira[server]", "remote experts")
        require_package("msgpack", "moira[server]", "remote experts")
        self.url, self.timeout_s, self.expert_id = url, float(timeout_s), expert_id
        self._token = _token(token)
        self._ws: Any = None
        self._lock = threading.Lock()
        self.metadata: dict[str, Any] = {}
        self.retry_after_s = float(min(self.timeout_s, 5.0) if retry_after_s is None else retry_after_s)
        # After a failure: (monotonic time before which requests fail at once, the failure's reason).
        self._down: tuple[float, str] | None = None

    def _fail(self, reason: str) -> RemoteExpertError:
        self._drop()
        self._down = (time.monotonic() + self.retry_after_s, reason)
        return RemoteExpertError(self.expert_id, self.url, reason)

    def _check_down(self) -> None:
        if self._down is not None and time.monotonic() < self._down[0]:
            left = self._down[0] - time.monotonic()
            raise RemoteExpertError(self.expert_id, self.url, f"{self._down[1]}; not retried for another {left:.1f} s")

    def _drop(self) -> None:
        if self._ws is not None:
            try:
                self._ws.close()
            except Exception:  # noqa: BLE001 - closing a broken connection
                pass
        self._ws = None

    def _connect(self) -> None:
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        headers = {"Authorization": f"Api-Key {self._token}"} if self._token else None
        try:
            ws = connect(self.url, compression=None, max_size=None, additional_headers=headers,
                         open_timeout=self.timeout_s, close_timeout=1).__enter__()  # we close it ourselves
        except InvalidStatus as err:
            raise self._fail(f"refused the connection (HTTP {err.response.status_code})") from None
        except (OSError, TimeoutError) as err:
            raise self._fail(f"unreachable ({type(err).__name__}: {err})") from None
        self._ws = ws
        meta = self._decode(self._recv("metadata frame"), "metadata frame")
        self.metadata = dict(meta) if isinstance(meta, Mapping) else {}

    def _recv(self, what: str) -> bytes:
        from websockets.exceptions import ConnectionClosed

        try:
            frame = self._ws.recv(timeout=self.timeout_s)
        except TimeoutError:
            raise self._fail(f"no {what} within {self.timeout_s:g} s") from None
        except ConnectionClosed as err:
            raise self._fail(f"the server closed the connection ({err})") from None
        except OSError as err:
            raise self._fail(f"connection lost ({err})") from None
        if isinstance(frame, str):
            raise self._fail(f"the server refused the request: {frame}")
        return frame

    def _decode(self, frame: bytes, what: str) -> Any:
        # The server's frame, not the robot's: a bad one is this expert's failure (RemoteExpertError,
        # the connection dropped), never an InputError that a front server would blame on its client.
        from moira.server import wire

        try:
            return wire.unpackb(frame, max_bytes=None)
        except wire.WireError as err:
            raise self._fail(f"the {what} is not a msgpack-numpy frame ({err})") from None

    def connect(self) -> dict[str, Any]:
        """Connect now (else at the first request); returns the server's metadata."""
        with self._lock:
            if self._ws is None:
                self._check_down()
                self._connect()
                self._down = None
            return self.metadata

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        from websockets.exceptions import ConnectionClosed

        from moira.server import wire

        with self._lock:
            t0 = time.perf_counter()
            if self._ws is None:
                self._check_down()
                self._connect()
                self._down = None
            try:
                self._ws.send(wire.packb(obs))
            except (ConnectionClosed, OSError) as err:
                raise self._fail(f"connection lost ({err})") from None
            reply = self._decode(self._recv("reply"), "reply")
            actions = reply.get("actions") if isinstance(reply, Mapping) else None
            try:
                arr = np.asarray(actions, dtype=np.float32) if actions is not None else None
            except (TypeError, ValueError):
                arr = None
            if arr is None or arr.ndim != 2:
                got = "no 'actions'" if actions is None else "no numbers" if arr is None else arr.shape
                raise self._fail(f"the reply holds no (H, A) action chunk (got {got})")
            if not np.isfinite(arr).all():
                raise self._fail("the reply's actions hold NaN or infinite values")
            out = dict(reply)
            out["actions"] = arr
            out.setdefault("policy_timing", {})["roundtrip_ms"] = (time.perf_counter() - t0) * 1e3
            return out

    def reset(self) -> None:
        """Nothing to send: openpi servers take a changed ``prompt`` as the next episode."""

    def close(self) -> None:
        with self._lock:
            self._drop()


def remote_backend(remotes: Mapping[str, RemotePolicy], horizon: int | None = None, action_dim: int | None = None) -> Any:
    """A ``PolicyBackend`` over remote experts (expert id → its ``RemotePolicy``)."""
    from moira.engine.backends import PolicyBackend

    backend = PolicyBackend(dict(remotes), horizon=horizon, action_dim=action_dim)
    backend.close = lambda: [r.close() for r in remotes.values()]  # type: ignore[attr-defined]
    return backend
