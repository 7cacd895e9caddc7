"""The policy server: the episode engine behind openpi's websocket protocol and an HTTP API.

**Websocket at ``/``** (openpi's protocol, for ``openpi_client.WebsocketClientPolicy`` and
``moira.client.WebsocketClient``): on connect the server sends one msgpack metadata frame (pool,
experts, action horizon and dimension, observation keys); then every binary frame from the client is
a msgpack-numpy observation dict and every reply is ``{"actions": float32[H, A], "expert": ...,
"routed": bool, "route_ms": ..., "switch_ms": ..., "server_timing": {"infer_ms", "batch_size",
"server_ms"}}``. A connection is one robot: its episode is routed at its first observation (which
must carry a ``prompt``) and again whenever the prompt changes (openpi-client's ``reset()`` sends
nothing, so a new prompt is the episode boundary it gives). An error is one text frame with a
one-line reason (openpi-client raises ``RuntimeError`` with it), then a close.

**HTTP**: ``POST /v1/route``, ``POST /v1/episodes``, ``POST /v1/episodes/{id}/act``,
``DELETE /v1/episodes/{id}``, ``GET /v1/experts``, ``GET /healthz``, ``GET /metrics``; arrays are
nested JSON lists; the schema is at ``/openapi.json``.

A token, when set, is read from ``Authorization: Api-Key <token>`` (what openpi-client sends) on the
websocket handshake and on every ``/v1`` request. Every engine call runs in one worker thread
(``moira.server.batching``): concurrent observations form mixed-expert batches and the asyncio loop
never waits on torch.

Usage::

    app = build_app(Engine(router, backend), ServerConfig(token="s3cret"))
    serve(app, host="127.0.0.1", port=8000)         # or: moira serve --pool metaworld
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import http
import logging
import socket
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from fastapi import Depends, FastAPI, Header, Path, Request, WebSocket
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.websockets import WebSocketDisconnect

from moira.errors import (
    AbstentionError,
    AdapterError,
    BackendError,
    InputError,
    MoiraError,
    UnknownNameError,
)
from moira.server import wire
from moira.server.batching import Batcher, BatchStats
from moira.server.metrics import CONTENT_TYPE, ServerMetrics
from moira.types import OBS_PROMPT

__all__ = ["ServerConfig", "build_app", "error_status", "observation_from_json", "serve"]

log = logging.getLogger("moira.server")

# Websocket close codes (RFC 6455): the client sent something we refuse / cannot decode / too big;
# the server failed.
_CLOSE_POLICY, _CLOSE_DATA, _CLOSE_TOO_BIG, _CLOSE_INTERNAL = 1008, 1003, 1009, 1011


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


# -- HTTP bodies -------------------------------------------------------------------------------------
class RouteRequest(BaseModel):
    instruction: str = Field(description="The task in words.", max_length=4096)


class Decision(BaseModel):
    expert: str
    scores: dict[str, float]
    probabilities: dict[str, float]
    confidence: float
    abstained: bool
    latency_ms: float
    router: str
    instruction: str
    predicted_id: str
    raw_output: str | None = None
    flags: list[str] = []


class EpisodeCreate(BaseModel):
    instruction: str = Field(description="The task in words; routed unless expert_id is given.", max_length=4096)
    expert_id: str | None = Field(None, description="Serve this expert without routing.", max_length=256)
    episode_id: str | None = Field(None, description="The caller's id (default: a new one).",
                                   min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.:-]+$")


class EpisodeCreated(BaseModel):
    episode_id: str
    decision: Decision


class ActRequest(BaseModel):
    observation: dict[str, Any] = Field(description="Observation keys → nested lists of numbers, or the prompt string.")


class Timing(BaseModel):
    infer_ms: float
    batch_size: int
    server_ms: float


class ActResponse(BaseModel):
    episode_id: str
    expert: str
    routed: bool
    actions: list[list[float]] = Field(description="(H, A) action chunk.")
    route_ms: float
    switch_ms: float
    server_timing: Timing


class EpisodeEnded(BaseModel):
    episode_id: str
    decisions: list[dict[str, Any]]
    steps: int
    queries: int
    started_s: float
    ended_s: float | None
    expert: str | None
    meta: dict[str, Any]


class ExpertInfo(BaseModel):
    id: str
    name: str | None = None
    descriptions: dict[str, str] = {}
    tasks: list[str] = []


class ExpertsResponse(BaseModel):
    pool: str
    fallback: str | None
    router: str
    action_horizon: int
    action_dim: int
    observation: dict[str, Any]
    experts: list[ExpertInfo]


class ErrorBody(BaseModel):
    error: str
    detail: str = Field(description="One line saying what is wrong.")
    # For a request that does not validate: pydantic's error list.
    errors: list[dict[str, Any]] | None = None


_ERRORS = {400: {"model": ErrorBody}, 401: {"model": ErrorBody}, 404: {"model": ErrorBody},
           413: {"model": ErrorBody}, 422: {"model": ErrorBody}, 503: {"model": ErrorBody}}


_STATUSES = {s.value for s in http.HTTPStatus}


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


def _one_line(err: BaseException) -> str:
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


def _check_prompt(obs: dict[str, Any]) -> None:
    if OBS_PROMPT in obs and not isinstance(obs[OBS_PROMPT], str):
        raise InputError(f"{OBS_PROMPT!r} must be a string, got {type(obs[OBS_PROMPT]).__name__}")


EpisodeId = Annotated[str, Path(min_length=1, max_length=128, description="The episode's id.")]


class _State:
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
        _check_prompt(obs)
        self.engine.backend.check_observation(obs)
        return obs


class _BodyLimit:
    """Refuse HTTP bodies above ``limit`` bytes with 413 (Content-Length, or while streaming)."""

    class _TooBig(Exception):
        pass

    def __init__(self, app: Any, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    n = int(value)
                except ValueError:
                    n = -1
                if n < 0 or n > self.limit:
                    await self._refuse(scope, receive, send, n)
                    return
        seen = 0
        started = False

        async def counting_receive() -> dict:
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.limit:
                    raise self._TooBig()
            return msg

        async def tracking_send(msg: dict) -> None:
            nonlocal started
            started = started or msg["type"] == "http.response.start"
            await send(msg)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except self._TooBig:
            if not started:
                await self._refuse(scope, receive, send, seen)

    async def _refuse(self, scope: dict, receive: Callable, send: Callable, n: int) -> None:
        detail = (f"the request body ({n} bytes) exceeds this server's limit of {self.limit} bytes" if n >= 0
                  else "the Content-Length header is not a byte count")
        resp = JSONResponse({"error": "PayloadTooLarge" if n >= 0 else "BadRequest", "detail": detail},
                            status_code=413 if n >= 0 else 400)
        await resp(scope, receive, send)


def build_app(engine: Any, config: ServerConfig | None = None) -> FastAPI:
    """The FastAPI application serving ``engine`` (an ``Engine``).

    The batcher's worker thread starts on first use; the app's lifespan runs the reaper and stops the
    worker at shutdown.
    """
    config = config or ServerConfig()
    state = _State(engine, config)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        reaper = asyncio.create_task(_reap_forever(state))
        try:
            yield
        finally:
            reaper.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await reaper
            state.close()

    app = FastAPI(title="MoIRA policy server", version="1", lifespan=lifespan,
                  description="Routes robot task instructions to specialist experts and serves their action chunks. "
                              "The websocket at / speaks openpi's msgpack-numpy protocol.")
    app.state.moira = state
    app.add_middleware(_BodyLimit, limit=config.max_frame_bytes)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, err: StarletteHTTPException) -> JSONResponse:
        state.metrics.error("http", f"HTTP{err.status_code}")
        phrase = http.HTTPStatus(err.status_code).phrase.replace(" ", "") if err.status_code in _STATUSES else "Error"
        return JSONResponse({"error": phrase, "detail": str(err.detail)}, status_code=err.status_code,
                            headers=getattr(err, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, err: RequestValidationError) -> JSONResponse:
        state.metrics.error("http", "ValidationError")
        errs = jsonable_encoder(err.errors(), custom_encoder={bytes: lambda b: b.decode("utf-8", "replace")})
        first = errs[0] if errs else {}
        where = ".".join(str(x) for x in first.get("loc", []))
        detail = f"{where}: {first.get('msg', 'invalid request')}" + (f" (and {len(errs) - 1} more)" if len(errs) > 1 else "")
        return JSONResponse({"error": "ValidationError", "detail": detail, "errors": errs}, status_code=422)

    @app.exception_handler(MoiraError)
    async def _moira_error(request: Request, err: MoiraError) -> JSONResponse:
        state.metrics.error("http", err)
        return JSONResponse({"error": type(err).__name__, "detail": _one_line(err)}, status_code=error_status(err))

    async def auth(authorization: Annotated[str | None, Header(description="Api-Key <token>, when the server has one")] = None) -> None:
        if not state.token_ok(authorization):
            state.metrics.error("http", "Unauthorized")
            raise _Unauthorized()

    @app.exception_handler(_Unauthorized)
    async def _unauthorized(request: Request, err: Exception) -> JSONResponse:
        return JSONResponse({"error": "Unauthorized", "detail": "missing or wrong token: send 'Authorization: Api-Key <token>'"},
                            status_code=401, headers={"WWW-Authenticate": "Api-Key"})

    v1 = [Depends(auth)]

    @app.get("/healthz")
    async def healthz() -> dict[str, Any]:
        cache = getattr(engine, "route_cache", None)
        return {"status": "ok", "pool": state.metadata["pool"], "connections": state.connections,
                "route_cache": cache.stats() if cache is not None else None}

    @app.get("/metrics")
    async def metrics() -> Response:
        return Response(state.metrics.exposition(), media_type=CONTENT_TYPE)

    @app.get("/v1/experts", dependencies=v1, responses=_ERRORS)
    async def experts() -> ExpertsResponse:
        state.metrics.requests.labels("http", "experts").inc()
        pool = engine.pool
        rows = [ExpertInfo(id=e.id, name=getattr(e, "name", None),
                           descriptions={k: str(v) for k, v in _descriptions(e).items()},
                           tasks=list(getattr(e, "tasks", []) or [])) for e in pool]
        m = state.metadata
        return ExpertsResponse(pool=m["pool"], fallback=m["fallback"], router=str(m["router"]),
                               action_horizon=int(m["action_horizon"]), action_dim=int(m["action_dim"]),
                               observation=state.spec, experts=rows)

    @app.post("/v1/route", dependencies=v1, responses=_ERRORS)
    async def route(body: RouteRequest) -> Decision:
        state.metrics.requests.labels("http", "route").inc()
        from moira.routers.base import check_instruction

        text = check_instruction(body.instruction)
        d = (await state.call(lambda: engine.route([text])))[0]  # the fallback rule applied, as for an episode
        return Decision(**d.to_dict())

    @app.post("/v1/episodes", dependencies=v1, responses={**_ERRORS, 409: {"model": ErrorBody}}, status_code=201)
    async def start_episode(body: EpisodeCreate) -> EpisodeCreated:
        state.metrics.requests.labels("http", "start").inc()
        eid = body.episode_id or f"http-{uuid.uuid4().hex[:16]}"

        def start() -> Any:
            if eid in engine.live:
                raise _Conflict(f"episode {eid!r} is live; end it first or pick another id")
            return engine.start(body.instruction, episode_id=eid, expert_id=body.expert_id)

        d = await state.call(start)
        return EpisodeCreated(episode_id=eid, decision=Decision(**d.to_dict()))

    @app.exception_handler(_Conflict)
    async def _conflict(request: Request, err: Exception) -> JSONResponse:
        return JSONResponse({"error": "Conflict", "detail": str(err)}, status_code=409)

    @app.post("/v1/episodes/{episode_id}/act", dependencies=v1, responses=_ERRORS)
    async def act(episode_id: EpisodeId, body: ActRequest) -> ActResponse:
        t0 = time.perf_counter()
        state.metrics.requests.labels("http", "act").inc()
        obs = state.check(observation_from_json(body.observation, state.spec))

        def live() -> bool:
            return episode_id in engine.live

        if not await state.call(live):
            raise UnknownNameError("live episode", episode_id, [])
        res = await state.batcher.infer_async(episode_id, obs)
        return ActResponse(
            episode_id=episode_id, expert=res.expert, routed=res.routed, actions=np.asarray(res.chunk).tolist(),
            route_ms=res.timing["route_ms"], switch_ms=res.timing["switch_ms"],
            server_timing=Timing(infer_ms=res.timing["infer_ms"], batch_size=int(res.timing["batch_size"]),
                                 server_ms=(time.perf_counter() - t0) * 1e3),
        )

    @app.delete("/v1/episodes/{episode_id}", dependencies=v1, responses=_ERRORS)
    async def end_episode(episode_id: EpisodeId) -> EpisodeEnded:
        state.metrics.requests.labels("http", "end").inc()
        rec = await state.call(lambda: engine.end(episode_id))
        return EpisodeEnded(**rec.to_dict())

    @app.websocket("/")
    async def websocket_policy(ws: WebSocket) -> None:
        await _serve_websocket(state, ws)

    return app


class _Unauthorized(Exception):
    pass


class _Conflict(Exception):
    pass


def _descriptions(expert: Any) -> dict[str, Any]:
    d = getattr(expert, "descriptions", None)
    if d is None:
        return {}
    if hasattr(d, "model_dump"):
        d = d.model_dump()
    return {k: v for k, v in dict(d).items() if isinstance(v, str)}


async def _reap_forever(state: _State) -> None:
    while True:
        await asyncio.sleep(state.config.reap_every_s)
        try:
            ended = await state.call(lambda: state.engine.reap(state.config.episode_timeout_s))
        except Exception:  # noqa: BLE001 - the reaper never stops the server
            log.exception("reaping abandoned episodes failed")
            continue
        if ended:
            log.info("ended %d abandoned episode(s): %s", len(ended), [r.episode_id for r in ended])


async def _serve_websocket(state: _State, ws: WebSocket) -> None:
    m = state.metrics
    if not state.token_ok(ws.headers.get("authorization")):
        m.error("websocket", "Unauthorized")
        resp = PlainTextResponse("missing or wrong token: send 'Authorization: Api-Key <token>'", status_code=401)
        try:
            await ws.send_denial_response(resp)
        except RuntimeError:  # the ASGI server cannot send a denial body: a plain refusal (HTTP 403)
            await ws.close(code=_CLOSE_POLICY)
        return
    await ws.accept()
    m.connections.inc()
    state.connections += 1
    state.batcher.poke()
    eid = f"ws-{uuid.uuid4().hex[:16]}"
    started = False
    ws_requests = m.requests.labels("websocket", "infer")
    try:
        await ws.send_bytes(wire.packb(state.metadata))
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                return
            t0 = time.perf_counter()
            ws_requests.inc()
            data = msg.get("bytes")
            try:
                if data is None:
                    raise wire.WireError("expected a binary msgpack frame, got a text frame")
                obs = state.check(wire.unpackb(data, max_bytes=state.config.max_frame_bytes))
                if not started and obs.get(OBS_PROMPT) is None:
                    raise InputError(f"the first observation of an episode must carry a {OBS_PROMPT!r} (the instruction)")
                try:
                    res = await state.batcher.infer_async(eid, obs)
                except UnknownNameError as err:
                    if err.name == eid:
                        raise InputError(f"this connection's episode ended after {state.config.episode_timeout_s:g} s "
                                         f"without observations; send a {OBS_PROMPT!r} to start a new one") from None
                    raise
            except MoiraError as err:
                m.error("websocket", err)
                code = _CLOSE_TOO_BIG if isinstance(err, wire.FrameTooLargeError) else _CLOSE_DATA if isinstance(err, wire.WireError) else (
                    _CLOSE_INTERNAL if isinstance(err, AdapterError | BackendError) else _CLOSE_POLICY)
                await _refuse(ws, f"{type(err).__name__}: {_one_line(err)}", code)
                return
            started = True
            reply = {
                "actions": np.ascontiguousarray(res.chunk, dtype=np.float32),
                "expert": res.expert,
                "routed": bool(res.routed),
                "route_ms": float(res.timing["route_ms"]),
                "switch_ms": float(res.timing["switch_ms"]),
                "server_timing": {"infer_ms": float(res.timing["infer_ms"]),
                                  "batch_size": int(res.timing["batch_size"]),
                                  "server_ms": (time.perf_counter() - t0) * 1e3},
            }
            await ws.send_bytes(wire.packb(reply))
    except (WebSocketDisconnect, ConnectionError):
        pass  # the robot went away (mid-request too): its episode ends below
    except Exception as err:  # noqa: BLE001 - one connection's failure never takes the server down
        if "disconnect" in str(err).lower() or "close message has been sent" in str(err).lower():
            return
        log.exception("websocket connection failed")
        m.error("websocket", err)
        with contextlib.suppress(Exception):
            await _refuse(ws, f"internal error: {type(err).__name__}: {_one_line(err)}", _CLOSE_INTERNAL)
    finally:
        state.connections -= 1
        state.batcher.poke()  # a batch waiting for this robot's observation need not wait any more
        state.batcher.call(lambda: state.engine.end(eid) if eid in state.engine.live else None)


async def _refuse(ws: WebSocket, text: str, code: int) -> None:
    with contextlib.suppress(Exception):
        await ws.send_text(text)
        await ws.close(code=code, reason=text[:120])


# -- running it ---------------------------------------------------------------------------------------
def bind(host: str, port: int) -> socket.socket:
    """A listening TCP socket (``port`` 0: a free one; read it back with ``getsockname()``)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        socket.getaddrinfo(host, None, family)
    except socket.gaierror as err:
        raise InputError(f"cannot listen on {host}:{port}: unknown host ({err.strerror})") from None
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except (OSError, OverflowError) as err:  # busy, not ours, or not a port number
        sock.close()
        reason = getattr(err, "strerror", None) or str(err)
        raise InputError(f"cannot listen on {host}:{port}: {reason}") from None
    sock.listen(2048)
    sock.set_inheritable(True)
    return sock


def serve(app: FastAPI, sock: socket.socket, log_level: str = "warning") -> None:
    """Run ``app`` with uvicorn on a socket from ``bind`` until interrupted."""
    import uvicorn

    limit = app.state.moira.config.max_frame_bytes
    cfg = uvicorn.Config(
        app, log_level=log_level, access_log=False, lifespan="on",
        # Frames a little above our limit still arrive, so the app can answer them with a text frame;
        # far larger ones are cut off by the protocol (close 1009).
        ws_max_size=limit + 64 * 1024, ws_per_message_deflate=False,
    )
    uvicorn.Server(cfg).run(sockets=[sock])
