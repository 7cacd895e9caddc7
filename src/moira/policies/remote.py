"""Remote experts: an openpi-protocol websocket policy server as one expert of a pool.

MoIRA is the client (``moira serve``, openpi's ``serve_policy.py`` or anything speaking the same
frames): connect with ``Authorization: Api-Key <token>`` when a token is set, read the metadata
frame, then per request send msgpack(observation) and read msgpack({"actions": (H, A), ...}); a
text frame is the server's error.

**One connection per episode.** A remote server takes a connection as one robot: it routes the
episode at its first prompt and keeps its own records and state per connection. So every episode
gets its own :class:`RemoteSession` (``RemotePolicy.session()``), with its own connection, opened at
its first request and closed when the episode ends; robots sharing one remote expert never share a
connection, and one robot's new episode never resets another's.

**Every wait is bounded.** Connecting, the metadata frame and each reply have ``timeout_s``; frames
above ``max_frame_bytes`` are refused. A server that is down, slow, gone or answering badly fails the
requests of *its* expert with :class:`RemoteExpertError` naming the expert and the URL. When the
server itself is unreachable, hung or gone, every session of that expert fails at once for
``retry_after_s`` (a hung server would otherwise hold each request for ``timeout_s`` again); then the
next request connects again (a restarted server is picked up). A refusal of one request, a bad reply,
or an episode ended while its reply was pending fails that request alone.

Usage::

    expert = RemotePolicy("ws://10.0.0.5:8000", token="s3cret", timeout_s=5, expert_id="pi0_libero")
    episode = expert.session()
    episode.infer({"observation/state": state, "prompt": "put the bowl on the plate"})["actions"]
    episode.close()
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from moira import wire
from moira.errors import BackendError, require_package

__all__ = ["DEFAULT_MAX_FRAME_BYTES", "RemoteExpertError", "RemotePolicy", "RemoteSession"]

#: The largest reply frame a remote expert may send (an action chunk is a few kB).
DEFAULT_MAX_FRAME_BYTES = 16 * 1024 * 1024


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
    """One openpi websocket server as an expert: its address, limits and shared failure state.

    ``session()`` gives each episode its own connection. ``infer``/``reset`` use one default
    session, for a single robot (the two-method ``Policy`` interface).

    Args:
        url: ``ws://host:port`` (or ``wss://``).
        token: API key (``$NAME``: from the environment).
        timeout_s: bound on connecting, on the metadata frame and on each reply.
        expert_id: the pool's id for this expert, for messages.
        retry_after_s: after a failure, requests fail at once for this long (default: ``timeout_s``, at most 5 s).
        max_frame_bytes: refuse frames from the server above this size.
    """

    def __init__(self, url: str, token: str | None = None, timeout_s: float = 10.0, expert_id: str = "remote",
                 retry_after_s: float | None = None, max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES):
        require_package("websockets", "moira[server]", "remote experts")
        require_package("msgpack", "moira[server]", "remote experts")
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        self.url, self.timeout_s, self.expert_id = url, float(timeout_s), expert_id
        self.max_frame_bytes = int(max_frame_bytes)
        self._token = _token(token)
        self.retry_after_s = float(min(self.timeout_s, 5.0) if retry_after_s is None else retry_after_s)
        self.metadata: dict[str, Any] = {}
        self._lock = threading.Lock()
        # After a failure: (monotonic time before which requests fail at once, the failure's reason).
        self._down: tuple[float, str] | None = None
        self._default: RemoteSession | None = None

    # -- sessions ----------------------------------------------------------------------------------
    def session(self) -> RemoteSession:
        """A new episode's connection (opened at its first request)."""
        return RemoteSession(self)

    def _fail(self, reason: str, down: bool = True) -> RemoteExpertError:
        """The error for one failed request; ``down``: the server itself is unreachable or hung, so
        every session of this expert fails at once for ``retry_after_s``."""
        if down:
            with self._lock:
                self._down = (time.monotonic() + self.retry_after_s, reason)
        return RemoteExpertError(self.expert_id, self.url, reason)

    def _check_down(self) -> None:
        with self._lock:
            down = self._down
        if down is not None and time.monotonic() < down[0]:
            left = down[0] - time.monotonic()
            raise RemoteExpertError(self.expert_id, self.url, f"{down[1]}; not retried for another {left:.1f} s")

    def _up(self, metadata: Mapping[str, Any]) -> None:
        with self._lock:
            self._down = None
            self.metadata = dict(metadata)

    # -- one robot -----------------------------------------------------------------------------------
    def _session(self) -> RemoteSession:
        with self._lock:
            if self._default is None:
                self._default = RemoteSession(self)
            return self._default

    def connect(self) -> dict[str, Any]:
        """Connect the default session now (else at its first request); returns the server's metadata."""
        return self._session().connect()

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        return self._session().infer(obs)

    def reset(self) -> None:
        """End the default session's episode: its next request opens a new connection."""
        self._session().reset()

    def close(self) -> None:
        with self._lock:
            default, self._default = self._default, None
        if default is not None:
            default.close()


class RemoteSession:
    """One episode's connection to a remote expert: ``submit`` then ``result`` (or ``infer``).

    Used by one thread at a time; ``close`` may come from another (it aborts a pending ``result``).
    """

    def __init__(self, remote: RemotePolicy):
        self.remote = remote
        self._ws: Any = None
        self._deadline = 0.0
        self._pending = False
        # This side closed the connection (the episode ended): a pending reply's failure says so and
        # is no sign that the server is down.
        self._closed_here = False

    def _fail(self, reason: str, down: bool = True) -> RemoteExpertError:
        """Drop the connection; ``down`` marks the whole expert down for a while (the server is
        unreachable, hung or gone), else only this request fails (a refusal, a bad reply)."""
        self._drop()
        return self.remote._fail(reason, down=down and not self._closed_here)

    def _drop(self) -> None:
        ws, self._ws = self._ws, None
        self._pending = False
        if ws is not None:
            # The closing handshake waits on the peer: never on the caller's thread (a hung peer).
            threading.Thread(target=_close_quietly, args=(ws,), name="moira-remote-close", daemon=True).start()

    def connect(self) -> dict[str, Any]:
        if self._ws is None:
            self.remote._check_down()
            self._connect()
        return self.remote.metadata

    def _connect(self) -> None:
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        r = self.remote
        headers = {"Authorization": f"Api-Key {r._token}"} if r._token else None
        try:
            ws = connect(r.url, compression=None, max_size=r.max_frame_bytes, additional_headers=headers,
                         open_timeout=r.timeout_s, close_timeout=1, **_LEGACY)
        except InvalidStatus as err:
            raise self._fail(f"refused the connection (HTTP {err.response.status_code})") from None
        except (OSError, TimeoutError) as err:
            raise self._fail(f"unreachable ({type(err).__name__}: {err})") from None
        self._ws = ws
        meta = self._decode(self._recv("metadata frame", time.monotonic() + r.timeout_s), "metadata frame")
        r._up(meta if isinstance(meta, Mapping) else {})

    def _recv(self, what: str, deadline: float) -> bytes:
        from websockets.exceptions import ConnectionClosed, PayloadTooBig

        if self._ws is None:
            raise self._fail(f"the connection was closed before the {what}")
        try:
            frame = self._ws.recv(timeout=max(0.0, deadline - time.monotonic()))
        except TimeoutError:
            raise self._fail(f"no {what} within {self.remote.timeout_s:g} s") from None
        except PayloadTooBig:
            raise self._fail(f"the {what} exceeds the limit of {self.remote.max_frame_bytes} bytes") from None
        except ConnectionClosed as err:
            if self._closed_here:
                raise self._fail(f"the episode ended before the {what} came") from None
            if err.rcvd is not None and err.rcvd.code == 1009:
                raise self._fail(f"the {what} exceeds the limit of {self.remote.max_frame_bytes} bytes", down=False) from None
            raise self._fail(f"the server closed the connection ({err})") from None
        except (OSError, AttributeError) as err:  # AttributeError: closed from another thread meanwhile
            if self._closed_here:
                raise self._fail(f"the episode ended before the {what} came") from None
            raise self._fail(f"connection lost ({err})") from None
        if isinstance(frame, str):  # the server is up and answered: this request alone failed
            raise self._fail(f"the server refused the request: {frame}", down=False)
        return frame

    def _decode(self, frame: bytes, what: str) -> Any:
        # The server's frame, not the robot's: a bad one is this expert's failure (RemoteExpertError,
        # the connection dropped), never an InputError that a front server would blame on its client.
        try:
            return wire.unpackb(frame, max_bytes=self.remote.max_frame_bytes)
        except wire.WireError as err:
            raise self._fail(f"the {what} is not a msgpack-numpy frame ({err})", down=False) from None

    def submit(self, obs: Mapping[str, Any]) -> None:
        """Send one observation (connecting first when needed); its reply is due within ``timeout_s``."""
        from websockets.exceptions import ConnectionClosed

        self.remote._check_down()
        frame = wire.packb(dict(obs))  # a refused dtype is the caller's WireError, before anything is sent
        if self._ws is None:
            self._connect()
        try:
            self._ws.send(frame)
        except (ConnectionClosed, OSError, AttributeError) as err:
            raise self._fail(f"connection lost ({err})") from None
        self._deadline = time.monotonic() + self.remote.timeout_s
        self._pending = True

    def result(self) -> dict[str, Any]:
        """The reply to the last ``submit``: ``{"actions": float32 (H, A), ...}``."""
        if not self._pending:
            raise RuntimeError("result() without a submit()")
        t0 = self._deadline - self.remote.timeout_s
        self._pending = False
        reply = self._decode(self._recv("reply", self._deadline), "reply")
        actions = reply.get("actions") if isinstance(reply, Mapping) else None
        try:
            arr = np.asarray(actions, dtype=np.float32) if actions is not None else None
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.ndim != 2:
            got = "no 'actions'" if actions is None else "no numbers" if arr is None else arr.shape
            raise self._fail(f"the reply holds no (H, A) action chunk (got {got})", down=False)
        if not np.isfinite(arr).all():
            raise self._fail("the reply's actions hold NaN or infinite values", down=False)
        out = dict(reply)
        out["actions"] = arr
        out.setdefault("policy_timing", {})["roundtrip_ms"] = (time.monotonic() - t0) * 1e3
        return out

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        self.submit(obs)
        return self.result()

    def reset(self) -> None:
        """A new episode: the next request opens a new connection (openpi servers take one per robot)."""
        self._drop()

    def close(self) -> None:
        """End the episode's connection (a pending ``result`` fails without marking the expert down)."""
        self._closed_here = True
        self._drop()


def _legacy() -> dict[str, Any]:
    """websockets >= 17 asks long-lived connections (not a ``with`` block) to say so."""
    import inspect

    try:
        from websockets.sync.client import connect
    except ImportError:
        return {}
    return {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}


_LEGACY = _legacy()


def _close_quietly(ws: Any) -> None:
    try:
        ws.close()
    except Exception:  # noqa: BLE001 - closing a broken connection
        pass
