"""What the server's handlers share: its configuration and limits, the engine behind its scheduler,
the metrics, and the checks and error mapping both transports use."""

from __future__ import annotations

import hmac
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from moira import wire
from moira.errors import AbstentionError, AdapterError, BackendError, ConfigError, InputError, UnknownNameError
from moira.server.metrics import ServerMetrics
from moira.server.scheduler import BatchStats, Scheduler
from moira.types import OBS_PROMPT

__all__ = ["ServerConfig", "ServerState", "check_prompt", "error_status", "observation_from_json", "one_line"]


@dataclass(frozen=True)
class ServerConfig:
    """How the server batches, guards and cleans up. Every limit is on something a client controls."""

    # At most this many episodes per lane batch.
    max_batch: int = 64
    # How long the first request of a batch waits for others (ms). 0: continuous batching, a batch
    # is whatever is queued when the lane is free (no robot waits for robots that have not sent).
    batch_window_ms: float = 0.0
    # When set, websocket handshakes and /v1 requests must carry ``Authorization: Api-Key <token>``.
    token: str | None = None
    # Websocket frames and HTTP bodies above this many bytes are refused.
    max_frame_bytes: int = 8 * 1024 * 1024
    # Prompts (instructions) longer than this many characters are refused, on every transport,
    # before any model sees them.
    max_prompt_chars: int = 4096
    # Websocket connections open at once (one per robot); more are refused at the handshake.
    max_connections: int = 256
    # Live episodes at once, of every transport; more are refused.
    max_episodes: int = 4096
    # Episodes one websocket connection may start (each new prompt starts one).
    max_episodes_per_connection: int = 100_000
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
        for name in ("max_prompt_chars", "max_connections", "max_episodes", "max_episodes_per_connection"):
            if getattr(self, name) < 1:
                raise InputError(f"{name} must be at least 1, got {getattr(self, name)}")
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
    if isinstance(err, InputError | ConfigError):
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


def check_prompt(obs: dict[str, Any], max_chars: int | None = None) -> None:
    """A prompt, when present, must be a string of at most ``max_chars`` characters."""
    if OBS_PROMPT not in obs:
        return
    check_text(obs[OBS_PROMPT], max_chars, OBS_PROMPT)


def check_text(text: Any, max_chars: int | None, what: str = "instruction") -> str:
    if not isinstance(text, str):
        raise InputError(f"{what!r} must be a string, got {type(text).__name__}")
    if max_chars is not None and len(text) > max_chars:
        raise InputError(f"the {what} has {len(text)} characters, more than this server's limit of {max_chars} "
                         f"(moira serve --max-prompt-chars)")
    return text


class ServerState:
    """What the handlers share: the engine behind its scheduler, the metrics, the connection count."""

    def __init__(self, engine: Any, config: ServerConfig):
        self.engine, self.config = engine, config
        if getattr(engine, "max_episodes", 0) is None:  # the limit is the engine's, checked as episodes begin
            engine.max_episodes = config.max_episodes
        self.metrics = ServerMetrics(getattr(engine, "route_cache", None))
        self.connections = 0
        self.batch_stats = BatchStats()
        self._scheduler: Scheduler | None = None
        self._scheduler_lock = threading.Lock()
        self._conn_lock = threading.Lock()
        # Set by build_app when the pool can be reloaded (``moira.server.reload``).
        self.reloader: Any = None
        self.refresh()

    def refresh(self) -> None:
        """Recompute the metadata frame from the engine (after its pool changed)."""
        config = self.config
        meta = dict(self.engine.metadata())
        meta.update(server="moira", protocol="openpi-websocket", max_batch=config.max_batch,
                    max_frame_bytes=config.max_frame_bytes, max_prompt_chars=config.max_prompt_chars,
                    token_required=config.token is not None,
                    pool_version=self.reloader.version if self.reloader is not None else 1)
        self.metadata = meta
        self.spec = dict(meta.get("observation") or {})

    async def reload(self) -> dict[str, Any]:
        """Reload the pool on the control worker; the metadata and metrics follow.

        Raises:
            ConfigError: the server cannot reload (no source), or the new pool cannot be served.
        """
        if self.reloader is None:
            raise ConfigError("this server was built without its pool's source, so it cannot reload it; "
                              "moira serve passes it")
        try:
            report = await self.call(self.reloader.reload)
        except Exception:
            self.metrics.reloads.labels("failed").inc()
            raise
        self.refresh()
        self.metrics.reloads.labels("ok").inc()
        self.metrics.pool_version.set(self.reloader.version)
        return report

    @property
    def scheduler(self) -> Scheduler:
        """The engine's workers; started on first use (and again after a lifespan shut them down)."""
        with self._scheduler_lock:
            if self._scheduler is None or self._scheduler.closed:
                self._scheduler = Scheduler(self.engine, self.config.max_batch, self.config.batch_window_ms,
                                            on_batch=self.metrics.observe_batch, stats=self.batch_stats, checked=True)
            return self._scheduler

    def close(self) -> None:
        with self._scheduler_lock:
            if self._scheduler is not None:
                self._scheduler.close()

    async def call(self, fn: Callable[[], Any]) -> Any:
        return await self.scheduler.call_async(fn)

    def connect(self) -> bool:
        """Count a new websocket connection; False when the server holds its limit."""
        with self._conn_lock:
            if self.connections >= self.config.max_connections:
                return False
            self.connections += 1
            return True

    def disconnect(self) -> None:
        with self._conn_lock:
            self.connections -= 1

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

    def check_text(self, text: Any, what: str = "instruction") -> str:
        return check_text(text, self.config.max_prompt_chars, what)

    def check(self, obs: Any) -> dict[str, Any]:
        if not isinstance(obs, dict) or not all(isinstance(k, str) for k in obs):
            raise InputError(f"an observation must be a map with string keys, got {type(obs).__name__}")
        check_prompt(obs, self.config.max_prompt_chars)
        self.engine.backend.check_observation(obs)
        return obs
