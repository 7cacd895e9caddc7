"""What the server's handlers share: its configuration, the engine behind its worker, the metrics, and
the checks and error mapping both transports use."""

from __future__ import annotations

import hmac
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from moira.errors import AbstentionError, AdapterError, BackendError, InputError, UnknownNameError
from moira.server import wire
from moira.server.batching import Batcher, BatchStats
from moira.server.metrics import ServerMetrics
from moira.types import OBS_PROMPT

__all__ = ["ServerConfig", "ServerState", "check_prompt", "error_status", "observation_from_json", "one_line"]


@dataclass(frozen=True)
class ServerConfig:
    """How the server batches, guards and cleans up."""

    # At most this many episodes per engine batch.
    max_batch: int = 64
    # How long the first observation of a batch waits for others (ms); a lone robot never waits.
    batch_window_ms: float = 5.0
    # When set, websocket handshakes and /v1 requests must carry ``Authorization: Api-Key <token>``.
    token: str | None = None
    # Websocket frames and HTTP bodies above this many bytes are refused.
    max_frame_bytes: int = 8 * 1024 * 1024
    # Episodes that received nothing for this long are ended (abandoned robots).
    episode_timeout_s: float = 600.0
    # How often the reaper looks for abandoned episodes.
    reap_every_s: float = 10.0

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise InputError(f"max_batch must be at least 1, got {self.max_batch}")
        if self.batch_window_ms < 0:
            raise InputError(f"batch_window_ms must be at least 0, got {self.batch_window_ms}")
        if self.max_frame_bytes < 1024:
            raise InputError(f"max_frame_bytes must be at least 1024, got {self.max_frame_bytes}")
        if self.episode_timeout_s <= 0 or self.reap_every_s <= 0:
            raise InputError(f"episode_timeout_s and reap_every_s must be positive, got "
                             f"{self.episode_timeout_s} and {self.reap_every_s}")
        if self.token is not None and not self.token.strip():
            raise InputError("the token must not be empty")



def error_status(err: BaseException) -> int:
    """The HTTP status of a MoIRA error: the client's mistakes are 4xx, a failing expert is 503."""
    if isinstance(err, UnknownNameError):
        return 404
    if isinstance(err, AbstentionError | wire.WireError):
        return 422 if isinstance(err, AbstentionError) else 400
    if isinstance(err, InputError):
        return 422
    if isinstance(err, AdapterError | BackendError):
        return 503
    return 400


def one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text[:500]


def observation_from_json(obs: dict[str, Any], spec: dict[str, Any]) -> dict[str, Any]:
    """A JSON observation (nested lists, the prompt string) as the engine's arrays.

    Raises:
        InputError: a value that is neither a string nor a (nested list of) numbers.
    """
    out: dict[str, Any] = {}
    for key, value in obs.items():
        if isinstance(value, str) or value is None:
            out[key] = value
            continue
        dtype = (spec.get(key) or {}).get("dtype")
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError):
            raise InputError(f"{key!r} must be a number or a rectangular nested list of numbers") from None
        if arr.dtype.kind not in "biuf":
            raise InputError(f"{key!r} must hold numbers only (a rectangular nested list), got {arr.dtype.kind!r} values")
        if dtype not in (None, "str"):
            try:
                arr = arr.astype(dtype)
            except (TypeError, ValueError, OverflowError):
                raise InputError(f"{key!r} cannot be read as {dtype}") from None
        out[key] = arr
    return out


def check_prompt(obs: dict[str, Any]) -> None:
    if OBS_PROMPT in obs and not isinstance(obs[OBS_PROMPT], str):
        raise InputError(f"{OBS_PROMPT!r} must be a string, got {type(obs[OBS_PROMPT]).__name__}")



class ServerState:
    """What the handlers share: the engine behind its worker, the metrics, the connection count."""

    def __init__(self, engine: Any, config: ServerConfig):
        self.engine, self.config = engine, config
        self.metrics = ServerMetrics(getattr(engine, "route_cache", None))
        self.connections = 0
        self.batch_stats = BatchStats()
        self._batcher: Batcher | None = None
        self._batcher_lock = threading.Lock()
        meta = dict(engine.metadata())
        meta.update(server="moira", protocol="openpi-websocket", max_batch=config.max_batch,
                    max_frame_bytes=config.max_frame_bytes, token_required=config.token is not None)
        self.metadata = meta
        self.spec = dict(meta.get("observation") or {})

    @property
    def batcher(self) -> Batcher:
        """The engine's worker; started on first use (and again after a lifespan shut it down)."""
        with self._batcher_lock:
            if self._batcher is None or self._batcher.closed:
                self._batcher = Batcher(self.engine, self.config.max_batch, self.config.batch_window_ms,
                                        expected=self._expected, on_batch=self.metrics.observe_batch,
                                        stats=self.batch_stats, checked=True)
            return self._batcher

    def close(self) -> None:
        with self._batcher_lock:
            if self._batcher is not None:
                self._batcher.close()

    def _expected(self) -> int:
        # Each websocket connection has at most one observation in flight.
        return self.connections

    async def call(self, fn: Callable[[], Any]) -> Any:
        return await self.batcher.call_async(fn)

    def token_ok(self, header: str | None) -> bool:
        token = self.config.token
        if token is None:
            return True
        if not header:
            return False
        scheme, _, value = header.strip().partition(" ")
        if scheme.lower() not in ("api-key", "bearer"):
            return False
        return hmac.compare_digest(value.strip().encode(), token.encode())

    def check(self, obs: Any) -> dict[str, Any]:
        if not isinstance(obs, dict) or not all(isinstance(k, str) for k in obs):
            raise InputError(f"an observation must be a map with string keys, got {type(obs).__name__}")
        check_prompt(obs)
        self.engine.backend.check_observation(obs)
        return obs

