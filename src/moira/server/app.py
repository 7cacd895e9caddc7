"""The policy server: the episode engine behind openpi's websocket protocol and an HTTP API.

**Websocket at ``/``** (openpi's protocol, for ``openpi_client.WebsocketClientPolicy`` and
``moira.client.WebsocketClient``): on connect the server sends one msgpack metadata frame (pool,
experts, action horizon and dimension, observation keys); then every binary frame from the client is
a msgpack-numpy observation dict and every reply is ``{"actions": float32[H, A], "episode_id",
"expert", "predicted", "out_of_scope": bool, "routed": bool, "route_ms", "switch_ms",
"server_timing": {"infer_ms", "batch_size", "server_ms"}}``. A connection is one robot: its first
observation must carry a ``prompt``, and each new prompt starts a new episode (openpi-client's
``reset()`` sends nothing, so a new prompt is the episode boundary it gives). A refusal (no expert
fits and no fallback) is a text frame and the connection stays open; any other error is one text
frame with a one-line reason (openpi-client raises ``RuntimeError`` with it), then a close.

**HTTP**: ``POST /v1/route``, ``POST /v1/episodes``, ``POST /v1/episodes/{id}/act``,
``GET /v1/episodes/{id}`` (a live or recently ended episode's record, websocket episodes too),
``POST /v1/pool/reload`` (serve the pool's manifest as it is now: ``moira.server.reload``),
``DELETE /v1/episodes/{id}``, ``GET /v1/experts``, ``GET /healthz``, ``GET /metrics``; arrays are
nested JSON lists; the schema is at ``/openapi.json``.

A token, when set, is read from ``Authorization: Api-Key <token>`` (what openpi-client sends) on the
websocket handshake and on every ``/v1`` request. Engine work runs on the scheduler's workers
(``moira.server.scheduler``: continuous batching per lane, routing on its own worker), never on the
asyncio loop; every limit (``ServerConfig``) is checked before a request is queued.

Usage::

    app = build_app(Engine(router, backend), ServerConfig(token="s3cret"))
    serve(app, host="127.0.0.1", port=8000)         # or: moira serve --pool metaworld
"""


from __future__ import annotations

import asyncio
import contextlib
import http
import logging
import signal
import socket
import time
import uuid
from collections.abc import Callable
from typing import Annotated, Any

import numpy as np
from fastapi import Depends, FastAPI, Header, Path, Request, WebSocket
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from moira.errors import InputError, MoiraError, UnknownNameError
from moira.server.metrics import CONTENT_TYPE
from moira.server.models import (
    ERRORS,
    ActRequest,
    ActResponse,
    Decision,
    EpisodeCreate,
    EpisodeCreated,
    EpisodeEnded,
    ErrorBody,
    ExpertInfo,
    ExpertsResponse,
    RouteRequest,
    Timing,
)
from moira.server.reload import PoolReloader, PoolSource
from moira.server.state import ServerConfig, ServerState, error_status, observation_from_json, one_line
from moira.server.websocket import serve_websocket

__all__ = ["ServerConfig", "build_app", "error_status", "observation_from_json", "serve"]

log = logging.getLogger("moira.server")

_STATUSES = {s.value for s in http.HTTPStatus}


EpisodeId = Annotated[str, Path(min_length=1, max_length=128, description="The episode's id.")]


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


def build_app(engine: Any, config: ServerConfig | None = None, source: PoolSource | None = None) -> FastAPI:
    """The FastAPI application serving ``engine`` (an ``Engine``).

    The scheduler's workers start on first use; the app's lifespan runs the reaper and stops the
    workers at shutdown.

    Args:
        engine: what serves the robots.
        config: limits, batching, the token.
        source: where the pool came from: ``POST /v1/pool/reload`` (and SIGHUP to ``moira serve``)
            reload it from there (``moira.server.reload``); None: the pool cannot be reloaded.
    """
    config = config or ServerConfig()
    state = ServerState(engine, config)
    from moira.routers.calibration import calibration_warning

    state.reloader = PoolReloader(engine, source) if source is not None else None

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        reaper = asyncio.create_task(_reap_forever(state))
        hup = _reload_on_sighup(state) if state.reloader is not None else False
        try:
            yield
        finally:
            if hup:
                asyncio.get_running_loop().remove_signal_handler(signal.SIGHUP)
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
        return JSONResponse({"error": type(err).__name__, "detail": one_line(err)}, status_code=error_status(err))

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
        cfg = state.config
        reloader = state.reloader
        return {"status": "ok", "pool": state.metadata["pool"], "router": str(state.metadata["router"]),
                "pool_version": reloader.version if reloader is not None else 1,
                "pool_fingerprint": reloader.fingerprint if reloader is not None else engine.pool.fingerprint(),
                # A pool whose router cannot abstain sends "make me a sandwich" to some expert: say so.
                "calibration_warning": calibration_warning(engine.pool, engine.router),
                "connections": state.connections, "live_episodes": len(engine.live),
                "route_cache": cache.stats() if cache is not None else None,
                "backend": engine.backend.stats() if hasattr(engine.backend, "stats") else None,
                "limits": {"max_connections": cfg.max_connections, "max_episodes": cfg.max_episodes,
                           "max_prompt_chars": cfg.max_prompt_chars, "max_frame_bytes": cfg.max_frame_bytes,
                           "max_episodes_per_connection": cfg.max_episodes_per_connection}}

    @app.get("/metrics")
    async def metrics() -> Response:
        return Response(state.metrics.exposition(), media_type=CONTENT_TYPE)

    @app.get("/v1/experts", dependencies=v1, responses=ERRORS)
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

    @app.post("/v1/route", dependencies=v1, responses=ERRORS)
    async def route(body: RouteRequest) -> Decision:
        state.metrics.requests.labels("http", "route").inc()
        from moira.routers.base import check_instruction

        text = check_instruction(state.check_text(body.instruction))
        d = await state.scheduler.route_async(text)  # the fallback rule applied, as for an episode
        return _decision(d)

    @app.post("/v1/episodes", dependencies=v1, responses={**ERRORS, 409: {"model": ErrorBody}}, status_code=201)
    async def start_episode(body: EpisodeCreate) -> EpisodeCreated:
        state.metrics.requests.labels("http", "start").inc()
        from moira.engine import fixed_decision
        from moira.routers.base import check_instruction

        text = check_instruction(state.check_text(body.instruction))
        eid = body.episode_id or f"http-{uuid.uuid4().hex[:16]}"
        if eid in engine.live:
            raise _Conflict(f"episode {eid!r} is live; end it first or pick another id")
        if body.expert_id is not None:
            if body.expert_id not in engine.backend.expert_ids:
                raise UnknownNameError("expert of this server", body.expert_id, engine.backend.expert_ids)
            d = await state.call(lambda: engine.begin(eid, fixed_decision(text, body.expert_id)))
        else:
            d = await state.scheduler.start_async(text, eid)
        return EpisodeCreated(episode_id=eid, decision=_decision(d))

    @app.exception_handler(_Conflict)
    async def _conflict(request: Request, err: Exception) -> JSONResponse:
        return JSONResponse({"error": "Conflict", "detail": str(err)}, status_code=409)

    @app.post("/v1/episodes/{episode_id}/act", dependencies=v1, responses=ERRORS)
    async def act(episode_id: EpisodeId, body: ActRequest) -> ActResponse:
        t0 = time.perf_counter()
        state.metrics.requests.labels("http", "act").inc()
        obs = state.check(observation_from_json(body.observation, state.spec))
        if episode_id not in engine.live:  # a prompt must not start an episode here: POST /v1/episodes does
            raise UnknownNameError("live episode", episode_id, [])
        res = await state.scheduler.infer_async(episode_id, obs)
        return ActResponse(
            episode_id=episode_id, expert=res.expert, predicted=res.decision.predicted_id,
            out_of_scope=bool(res.decision.abstained), routed=res.routed, actions=np.asarray(res.chunk).tolist(),
            route_ms=res.timing["route_ms"], switch_ms=res.timing["switch_ms"],
            server_timing=Timing(infer_ms=res.timing["infer_ms"], batch_size=int(res.timing["batch_size"]),
                                 server_ms=(time.perf_counter() - t0) * 1e3),
        )

    @app.get("/v1/episodes/{episode_id}", dependencies=v1, responses=ERRORS)
    async def episode_record(episode_id: EpisodeId) -> EpisodeEnded:
        state.metrics.requests.labels("http", "record").inc()
        rec = engine.record(episode_id)
        return EpisodeEnded(**rec.to_dict())

    @app.delete("/v1/episodes/{episode_id}", dependencies=v1, responses=ERRORS)
    async def end_episode(episode_id: EpisodeId) -> EpisodeEnded:
        state.metrics.requests.labels("http", "end").inc()
        rec = await state.call(lambda: engine.end(episode_id))
        return EpisodeEnded(**rec.to_dict())

    @app.post("/v1/pool/reload", dependencies=v1, responses={**ERRORS, 409: {"model": ErrorBody}})
    async def reload_pool() -> dict[str, Any]:
        """Load the pool again from its manifest and serve it; live episodes keep their experts."""
        state.metrics.requests.labels("http", "reload").inc()
        report = await state.reload()
        return report

    @app.websocket("/")
    async def websocket_policy(ws: WebSocket) -> None:
        await serve_websocket(state, ws)

    return app


class _Unauthorized(Exception):
    pass


class _Conflict(Exception):
    pass


def _decision(d: Any) -> Decision:
    return Decision(**d.to_dict(), outcome=d.outcome, reason=d.reason)


def _descriptions(expert: Any) -> dict[str, Any]:
    d = getattr(expert, "descriptions", None)
    if d is None:
        return {}
    if hasattr(d, "model_dump"):
        d = d.model_dump()
    return {k: v for k, v in dict(d).items() if isinstance(v, str)}


def _reload_on_sighup(state: ServerState) -> bool:
    """SIGHUP reloads the pool (where the loop runs in the main thread, as under ``moira serve``)."""
    loop = asyncio.get_running_loop()

    async def reload() -> None:
        try:
            report = await state.reload()
        except Exception as err:  # noqa: BLE001 - the old pool serves on; say why
            print(f"moira serve: pool reload failed, the old pool serves on: {type(err).__name__}: {one_line(err)}",
                  flush=True)
            return
        print(f"moira serve: pool reloaded (version {report['version']}; added {report['added'] or 'none'}, "
              f"removed {report['removed'] or 'none'})", flush=True)

    try:
        loop.add_signal_handler(signal.SIGHUP, lambda: asyncio.ensure_future(reload()))
    except (RuntimeError, ValueError, NotImplementedError, AttributeError):  # not the main thread, or no SIGHUP
        return False
    return True


async def _reap_forever(state: ServerState) -> None:
    while True:
        await asyncio.sleep(state.config.reap_every_s)
        try:
            ended = await state.call(lambda: state.engine.reap(state.config.episode_timeout_s))
        except Exception:  # noqa: BLE001 - the reaper never stops the server
            log.exception("reaping abandoned episodes failed")
            continue
        if ended:
            log.info("ended %d abandoned episode(s): %s", len(ended), [r.episode_id for r in ended])
        if state.reloader is not None and state.reloader.pending:
            try:  # experts that left the pool go once no episode runs on them
                await state.call(state.reloader.collect)
            except Exception:  # noqa: BLE001
                log.exception("dropping experts that left the pool failed")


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
