"""openpi's websocket protocol on one connection: metadata frame, observations in, action chunks out,
an error as one text frame and a close."""

from __future__ import annotations

import contextlib
import logging
import time
import uuid

import numpy as np
from fastapi import WebSocket
from fastapi.responses import PlainTextResponse
from starlette.websockets import WebSocketDisconnect

from moira.errors import AdapterError, BackendError, InputError, MoiraError, UnknownNameError
from moira.server import wire
from moira.server.state import ServerState, one_line
from moira.types import OBS_PROMPT

__all__ = ["serve_websocket"]

log = logging.getLogger("moira.server")

# Websocket close codes (RFC 6455): the client sent something we refuse / cannot decode / too big;
# the server failed.
_CLOSE_POLICY, _CLOSE_DATA, _CLOSE_TOO_BIG, _CLOSE_INTERNAL = 1008, 1003, 1009, 1011


async def serve_websocket(state: ServerState, ws: WebSocket) -> None:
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
                await _refuse(ws, f"{type(err).__name__}: {one_line(err)}", code)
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
            await _refuse(ws, f"internal error: {type(err).__name__}: {one_line(err)}", _CLOSE_INTERNAL)
    finally:
        state.connections -= 1
        state.batcher.poke()  # a batch waiting for this robot's observation need not wait any more
        state.batcher.call(lambda: state.engine.end(eid) if eid in state.engine.live else None)


async def _refuse(ws: WebSocket, text: str, code: int) -> None:
    with contextlib.suppress(Exception):
        await ws.send_text(text)
        await ws.close(code=code, reason=text[:120])

