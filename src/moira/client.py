"""A small client for a MoIRA server, for a robot's own Python: numpy, msgpack, websockets, httpx.

It imports neither torch nor transformers (nor FastAPI nor the CLI); a test holds it to that.

* :class:`WebsocketClient` — openpi's protocol (the same frames as ``openpi_client``'s
  ``WebsocketClientPolicy``): ``metadata`` after connecting, ``infer(obs)`` per step; the episode is
  routed at its first observation and again when ``obs["prompt"]`` changes.
* :class:`HttpClient` — the ``/v1`` API: ``route``, ``start``, ``act``, ``end``, ``experts``.

Both raise :class:`ServerError` (a ``RuntimeError``, as openpi-client raises) with the server's reason.

Usage::

    from moira.client import WebsocketClient

    with WebsocketClient("127.0.0.1", 8000, token="s3cret") as policy:
        policy.metadata["experts"]
        out = policy.infer({"observation/state": state, "prompt": "push the puck to the goal"})
        out["actions"], out["expert"], out["server_timing"]["infer_ms"]
"""

from __future__ import annotations

from typing import Any

import numpy as np

from moira.errors import MoiraError
from moira import wire

__all__ = ["HttpClient", "RefusedError", "ServerError", "WebsocketClient"]


class ServerError(MoiraError, RuntimeError):
    """The server refused or failed a request; ``status`` is the HTTP status (None on a websocket)."""

    def __init__(self, message: str, status: int | None = None):
        super().__init__(message)
        self.status = status


def _auth(token: str | None) -> dict[str, str]:
    return {"Authorization": f"Api-Key {token}"} if token else {}


class RefusedError(ServerError):
    """The server's router found no expert for the instruction and the pool has no fallback: the
    robot should tell its user it cannot do that. The connection stays open for the next prompt."""


class WebsocketClient:
    """One robot's connection to ``moira serve``'s websocket (one episode per prompt).

    Every wait is bounded: connecting and the metadata frame by ``open_timeout``, each reply by
    ``timeout``; replies above ``max_frame_bytes`` are refused.

    Args:
        host: a host name, or a full ``ws://`` URI.
        port: the server's port (ignored when ``host`` is a URI that has one).
        token: sent as ``Authorization: Api-Key <token>``.
        open_timeout: seconds to wait for the connection and the metadata frame.
        timeout: seconds to wait for each reply.
        max_frame_bytes: the largest frame the server may send.
    """

    def __init__(self, host: str = "127.0.0.1", port: int | None = 8000, token: str | None = None,
                 open_timeout: float = 30.0, timeout: float = 30.0, max_frame_bytes: int = 16 * 1024 * 1024):
        import inspect

        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}"
        if port is not None and not host.startswith(("ws://", "wss://")):
            uri += f":{port}"
        self.uri, self.timeout, self.max_frame_bytes = uri, float(timeout), int(max_frame_bytes)
        # websockets >= 17 asks long-lived connections (not a `with` block) to say so.
        legacy = {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}
        try:
            self._ws = connect(uri, compression=None, max_size=self.max_frame_bytes, additional_headers=_auth(token) or None,
                               open_timeout=open_timeout, **legacy)
        except InvalidStatus as err:
            body = (err.response.body or b"").decode("utf-8", "replace").strip()
            raise ServerError(f"{uri} refused the connection (HTTP {err.response.status_code}): {body}",
                              err.response.status_code) from None
        except (OSError, TimeoutError) as err:
            raise ServerError(f"cannot connect to {uri}: {err}") from None
        first = self._recv(open_timeout, "the metadata frame")
        if isinstance(first, str):
            self._ws.close()
            raise ServerError(first)
        self.metadata: dict[str, Any] = wire.unpackb(first, max_bytes=self.max_frame_bytes)

    def _recv(self, timeout: float, what: str) -> Any:
        from websockets.exceptions import ConnectionClosed

        try:
            return self._ws.recv(timeout=timeout)
        except TimeoutError:
            # The late reply would answer the next request: the connection is of no more use.
            self._ws.close()
            raise ServerError(f"{self.uri}: no {what} within {timeout:g} s; the connection is closed (its late "
                              f"reply would answer the next request): open a new client") from None
        except ConnectionClosed as err:
            raise ServerError(f"{self.uri} closed the connection ({err})") from None

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """Send one observation; the reply (``actions`` (H, A) float32, ``episode_id``, ``expert``,
        ``out_of_scope``, timings).

        Raises:
            RefusedError: no expert fits the instruction (the connection stays open).
            ServerError: the server answered with another error (and closed the connection), or no
                reply came within ``timeout``.
        """
        from websockets.exceptions import ConnectionClosed

        try:
            self._ws.send(wire.packb(obs))
        except ConnectionClosed as err:
            raise ServerError(f"{self.uri}: the connection is closed ({err}); open a new client") from None
        reply = self._recv(self.timeout, "reply")
        if isinstance(reply, str):
            raise (RefusedError if reply.startswith("AbstentionError:") else ServerError)(reply)
        return wire.unpackb(reply, max_bytes=self.max_frame_bytes)

    def reset(self) -> None:
        """Nothing to send: a changed ``prompt`` is the next episode's boundary (as in openpi)."""

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> WebsocketClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class HttpClient:
    """The ``/v1`` HTTP API.

    Args:
        base_url: e.g. ``http://127.0.0.1:8000``.
        token: sent as ``Authorization: Api-Key <token>``.
        timeout: seconds per request.
    """

    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 30.0):
        import httpx

        self._http = httpx.Client(base_url=base_url.rstrip("/"), headers=_auth(token), timeout=timeout)

    def _call(self, method: str, path: str, body: Any = None) -> Any:
        import httpx

        try:
            r = self._http.request(method, path, json=body)
        except httpx.HTTPError as err:
            raise ServerError(f"{method} {path}: {err}") from None
        if r.status_code >= 400:
            try:
                detail = r.json().get("detail", r.text)
            except ValueError:
                detail = r.text
            raise ServerError(f"{method} {path}: HTTP {r.status_code}: {detail}", r.status_code)
        return r.json()

    def healthz(self) -> dict[str, Any]:
        return self._call("GET", "/healthz")

    def experts(self) -> dict[str, Any]:
        return self._call("GET", "/v1/experts")

    def route(self, instruction: str) -> dict[str, Any]:
        """The route decision for ``instruction`` (no episode is started)."""
        return self._call("POST", "/v1/route", {"instruction": instruction})

    def start(self, instruction: str, expert_id: str | None = None, episode_id: str | None = None) -> dict[str, Any]:
        """Begin an episode: ``{"episode_id", "decision"}``."""
        body: dict[str, Any] = {"instruction": instruction}
        if expert_id is not None:
            body["expert_id"] = expert_id
        if episode_id is not None:
            body["episode_id"] = episode_id
        return self._call("POST", "/v1/episodes", body)

    def act(self, episode_id: str, obs: dict[str, Any]) -> dict[str, Any]:
        """A fresh action chunk for the episode; ``actions`` comes back as a float32 (H, A) array."""
        body = {k: (np.asarray(v).tolist() if isinstance(v, np.ndarray | np.generic) else v) for k, v in obs.items()}
        out = self._call("POST", f"/v1/episodes/{episode_id}/act", {"observation": body})
        out["actions"] = np.asarray(out["actions"], dtype=np.float32)
        return out

    def end(self, episode_id: str) -> dict[str, Any]:
        """End the episode; its record (decisions, steps)."""
        return self._call("DELETE", f"/v1/episodes/{episode_id}")

    def record(self, episode_id: str) -> dict[str, Any]:
        """The record of a live or recently ended episode (websocket episodes too: their replies name them)."""
        return self._call("GET", f"/v1/episodes/{episode_id}")

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> HttpClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
