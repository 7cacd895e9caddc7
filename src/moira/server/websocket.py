"""openpi's websocket protocol on one connection: metadata frame, observations in, action chunks out.

A connection is one robot. Its first observation must carry a ``prompt``; every new prompt starts a
new episode (openpi-client's ``reset()`` sends nothing, so a new prompt is the episode boundary it
gives): the previous episode ends (its record stays readable at ``GET /v1/episodes/{id}``) and the
new one is routed. Every reply names its episode, the expert serving it, the router's own best
pick and whether the instruction was out of scope (served by the fallback).

* A **refusal** (the router abstained and the pool has no fallback) is one text frame starting
  ``AbstentionError:``, and the connection **stays open**: the robot can tell its user "I can't do
  that" and send the next instruction.
* A bad frame or observation is one text frame with a one-line reason, then a close (1003 for what
  cannot be decoded, 1009 for a frame over the limit, 1008 for what the server refuses, 1013 when
  the server holds its limit of live episodes); a failing expert is a text frame, then close 1011.
"""

from __future__ import annotations

import contextlib
import logging
import time
import uuid

import numpy as np
from fastapi import WebSocket
from fastapi.responses import PlainTextResponse
from starlette.websockets import WebSocketDisconnect

from moira import wire
from moira.errors import AbstentionError, AdapterError, BackendError, CapacityError, InputError, MoiraError, UnknownNameError
from moira.server.state import ServerState, one_line
from moira.types import OBS_PROMPT

__all__ = ["serve_websocket"]

log = logging.getLogger("moira.server")

# Websocket close codes (RFC 6455): the client sent something we refuse / cannot decode / too big;
# the server failed; the server is at a limit (try again later).
_CLOSE_POLICY, _CLOSE_DATA, _CLOSE_TOO_BIG, _CLOSE_INTERNAL, _CLOSE_TRY_LATER = 1008, 1003, 1009, 1011, 1013


class _Connection:
    """One robot's episodes on one connection."""

    def __init__(self, state: ServerState):
        self.state = state
        self.id = f"ws-{uuid.uuid4().hex[:12]}"
        self.count = 0  # episodes started
        self.episode: str | None = None  # the live episode's id
        self.prompt: str | None = None  # its instruction, as sent

    def next_episode(self, prompt: str) -> str | None:
        """A new prompt: a new episode id (the engine routes it); the live episode's id, which the new
        one replaces as it begins (in one step, so a robot at the server's limit keeps its place)."""
        limit = self.state.config.max_episodes_per_connection
        if self.count >= limit:
            raise InputError(f"this connection has started its limit of {limit} episodes; open a new connection")
        old = self.episode
        self.count += 1
        self.episode, self.prompt = f"{self.id}-{self.count}", prompt
        return old

    def drop(self, episode_id: str | None) -> None:
        """End an episode of this connection if it is still live (its replacement was refused)."""
        if episode_id is not None:
            try:
                self.state.engine.end(episode_id)
            except UnknownNameError:  # ended already
                pass

    def end(self) -> None:
        """End the live episode now (its record is kept)."""
        eid, self.episode, self.prompt = self.episode, None, None
        self.drop(eid)


async def serve_websocket(state: ServerState, ws: WebSocket) -> None:
    m = state.metrics
    if not state.token_ok(ws.headers.get("authorization")):
        m.error("websocket", "Unauthorized")
        await _deny(ws, 401, "missing or wrong token: send 'Authorization: Api-Key <token>'")
        return
    if not state.connect():
        m.error("websocket", "TooManyConnections")
        await _deny(ws, 503, f"the server holds its limit of {state.config.max_connections} connections; try again later")
        return
    conn = _Connection(state)
    try:
        await ws.accept()
        m.connections.inc()
        await ws.send_bytes(wire.packb(state.metadata))
        await _serve(state, ws, conn)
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
        state.disconnect()
        conn.end()


async def _serve(state: ServerState, ws: WebSocket, conn: _Connection) -> None:
    m = state.metrics
    ws_requests = m.requests.labels("websocket", "infer")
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
            prompt = obs.get(OBS_PROMPT)
            replaced = None
            if prompt is not None and (conn.episode is None or prompt.strip() != conn.prompt):
                replaced = conn.next_episode(prompt.strip())
            elif conn.episode is None:
                raise InputError(f"the first observation of an episode must carry a {OBS_PROMPT!r} (the instruction)")
            try:
                try:
                    res = await state.scheduler.infer_async(conn.episode, obs, replaces=replaced)
                except BaseException:
                    conn.drop(replaced)  # the robot moved on: its old episode ends whatever became of the new one
                    raise
            except UnknownNameError as err:
                if err.name == conn.episode:
                    conn.episode = None
                    raise InputError(f"this connection's episode ended after {state.config.episode_timeout_s:g} s "
                                     f"without observations; send a {OBS_PROMPT!r} to start a new one") from None
                raise
        except AbstentionError as err:  # "I can't do that": the robot may send its next instruction
            m.error("websocket", err)
            conn.episode = conn.prompt = None
            await ws.send_text(f"{type(err).__name__}: {one_line(err)}")
            continue
        except MoiraError as err:
            m.error("websocket", err)
            code = _close_code(err)
            await _refuse(ws, f"{type(err).__name__}: {one_line(err)}", code)
            return
        d = res.decision
        reply = {
            "actions": np.ascontiguousarray(res.chunk, dtype=np.float32),
            "episode_id": res.episode_id,
            "expert": res.expert,
            "predicted": d.predicted_id,
            "out_of_scope": bool(d.abstained),
            "routed": bool(res.routed),
            "route_ms": float(res.timing["route_ms"]),
            "switch_ms": float(res.timing["switch_ms"]),
            "server_timing": {"infer_ms": float(res.timing["infer_ms"]),
                              "batch_size": int(res.timing["batch_size"]),
                              "server_ms": (time.perf_counter() - t0) * 1e3},
        }
        await ws.send_bytes(wire.packb(reply))


def _close_code(err: MoiraError) -> int:
    if isinstance(err, wire.FrameTooLargeError):
        return _CLOSE_TOO_BIG
    if isinstance(err, wire.WireError):
        return _CLOSE_DATA
    if isinstance(err, CapacityError):
        return _CLOSE_TRY_LATER
    if isinstance(err, AdapterError | BackendError):
        return _CLOSE_INTERNAL
    return _CLOSE_POLICY


async def _deny(ws: WebSocket, status: int, text: str) -> None:
    try:
        await ws.send_denial_response(PlainTextResponse(text, status_code=status))
    except RuntimeError:  # the ASGI server cannot send a denial body: a plain refusal (HTTP 403)
        await ws.close(code=_CLOSE_POLICY if status == 401 else _CLOSE_TRY_LATER)


async def _refuse(ws: WebSocket, text: str, code: int) -> None:
    with contextlib.suppress(Exception):
        await ws.send_text(text)
        await ws.close(code=code, reason=text[:120])
