"""The server over test doubles: HTTP and websocket paths, every bad input, limits, isolation,
reaping, metrics, episodes and their records, continuous batching across connections. No real
model: tiny policies whose actions depend on the expert and the observation, so a reply from the
wrong expert or the wrong robot shows."""

import threading
import time

import msgpack
import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from starlette.testclient import WebSocketDenialResponse
from starlette.websockets import WebSocketDisconnect

from moira.engine import Engine, PolicyBackend, check_state
from moira.errors import AdapterError, BackendError, InputError
from moira.routers import make_router
from moira import wire
from moira.server.app import ServerConfig, build_app
from moira.server.scheduler import Scheduler
from moira.testing import hashing_encoder, tiny_pool
from moira.testing.processes import serve_in_thread

STATE = "observation/state"
DRAWER, BOWL = "open the top drawer", "put the black bowl on the plate"


class LinearPolicy:
    """actions (4, 2) = W_expert @ state: depends on both the expert and the observation."""

    stateless = True

    def __init__(self, seed: int):
        self.w = np.random.default_rng(seed).normal(size=(8, 3)).astype(np.float32)
        self.broken = False

    def infer(self, obs):
        if self.broken:
            raise AdapterError("adapters/x/adapter_model.safetensors: checksum changed since registration; refusing it")
        return {"actions": (self.w @ np.asarray(obs[STATE], np.float32)).reshape(4, 2)}

    def reset(self):
        pass


class Backend(PolicyBackend):
    def lane(self, expert_id):
        return "local"  # one lane, as adapters on one backbone: a batch mixes experts

    def check_observation(self, obs):
        check_state(obs, STATE, 3)

    def observation_spec(self):
        return {STATE: {"shape": [3], "dtype": "float32"}, "prompt": {"shape": [], "dtype": "str"}}


def make_engine():
    pool = tiny_pool()
    policies = {eid: LinearPolicy(i) for i, eid in enumerate(pool.ids)}
    router = make_router("embedding", pool, encoder=hashing_encoder(512), descriptions="examples", cache=False)
    engine = Engine(router, Backend(policies, horizon=4, action_dim=2))
    return engine, policies


def expected(policies, expert, state):
    return policies[expert].infer({STATE: state})["actions"]


@pytest.fixture
def server():
    engine, policies = make_engine()
    app = build_app(engine, ServerConfig(token=None, max_frame_bytes=4096))
    with TestClient(app) as client:
        yield client, engine, policies, app


def obs(state=(0.1, 0.2, 0.3), prompt=None):
    o = {STATE: np.asarray(state, np.float32)}
    if prompt is not None:
        o["prompt"] = prompt
    return o


# -- HTTP -------------------------------------------------------------------------------------------
def test_http_episode_life(server):
    c, engine, policies, _ = server
    assert c.get("/healthz").json()["status"] == "ok"
    ex = c.get("/v1/experts").json()
    assert [e["id"] for e in ex["experts"]] == ["drawer", "bowl", "generalist"] and ex["action_horizon"] == 4
    d = c.post("/v1/route", json={"instruction": DRAWER}).json()
    assert d["expert"] == "drawer" and set(d["probabilities"]) == {"drawer", "bowl", "generalist"}
    r = c.post("/v1/episodes", json={"instruction": DRAWER, "episode_id": "robot-1"})
    assert r.status_code == 201 and r.json()["episode_id"] == "robot-1" and r.json()["decision"]["expert"] == "drawer"
    a = c.post("/v1/episodes/robot-1/act", json={"observation": {STATE: [1.0, 2.0, 3.0]}}).json()
    np.testing.assert_allclose(a["actions"], expected(policies, "drawer", np.array([1, 2, 3], np.float32)), rtol=1e-6)
    assert a["routed"] is True and a["server_timing"]["batch_size"] == 1
    # a prompt change re-routes the episode
    a = c.post("/v1/episodes/robot-1/act", json={"observation": {STATE: [1, 2, 3], "prompt": BOWL}}).json()
    assert a["expert"] == "bowl" and a["routed"] is True
    rec = c.delete("/v1/episodes/robot-1").json()
    assert rec["steps"] == 2 and [x["expert"] for x in rec["decisions"]] == ["drawer", "bowl"]
    assert engine.live == []


def test_healthz_says_when_the_pool_cannot_abstain():
    engine, _ = make_engine()  # the tiny pool has no calibration: the router never abstains
    with TestClient(build_app(engine)) as c:
        warn = c.get("/healthz").json()["calibration_warning"]
        assert "no calibration" in warn and "moira calibrate" in warn
    router = make_router("embedding", tiny_pool(), encoder=hashing_encoder(512), descriptions="examples", cache=False,
                         score_threshold=0.5)  # a given (or calibrated) score threshold: nothing to say
    with TestClient(build_app(Engine(router, engine.backend))) as c:
        assert c.get("/healthz").json()["calibration_warning"] is None


def test_http_fixed_expert_and_generated_ids(server):
    c, *_ = server
    r = c.post("/v1/episodes", json={"instruction": "anything", "expert_id": "bowl"}).json()
    assert r["decision"]["router"] == "fixed" and r["episode_id"].startswith("http-")
    assert c.post("/v1/episodes", json={"instruction": "x", "episode_id": r["episode_id"]}).status_code == 409


@pytest.mark.parametrize(
    ("method", "path", "body", "status", "match"),
    [
        ("post", "/v1/episodes", {"instruction": "x", "expert_id": "nope"}, 404, "unknown expert"),
        ("post", "/v1/episodes/ghost/act", {"observation": {STATE: [1, 2, 3]}}, 404, "ghost"),
        ("delete", "/v1/episodes/ghost", None, 404, "ghost"),
        ("post", "/v1/route", {"instruction": "   "}, 422, "empty"),
        ("post", "/v1/episodes", {"instruction": ""}, 422, "empty"),
        ("post", "/v1/episodes", {"instruction": "x", "episode_id": "bad id!"}, 422, None),
        ("post", "/v1/route", {"text": "x"}, 422, None),
    ],
)
def test_http_bad_requests_are_clear_4xx(server, method, path, body, status, match):
    c, *_ = server
    r = getattr(c, method)(path, **({"json": body} if body is not None else {}))
    assert r.status_code == status, r.text
    if match:
        assert match in r.json()["detail"]


@pytest.mark.parametrize(
    ("observation", "match"),
    [
        ({STATE: [1, 2]}, "shape"),
        ({"state": [1, 2, 3]}, "no 'observation/state'"),
        ({STATE: [1, "a", 3]}, "numbers only"),
        ({STATE: [[1, 2], [3]]}, "rectangular"),
        ('{"observation/state": [1e400, 0, 0]}', "NaN or infinite"),
        ('{"observation/state": [NaN, 0, 0]}', "NaN or infinite"),
        ({STATE: [1, 2, 3], "prompt": 5}, "must be a string"),
        ({STATE: "abc"}, "must"),
    ],
)
def test_http_bad_observations(server, observation, match):
    c, *_ = server
    c.post("/v1/episodes", json={"instruction": DRAWER, "episode_id": "r"})
    if isinstance(observation, str):  # JSON text that Python's encoder would not write
        r = c.post("/v1/episodes/r/act", content='{"observation": %s}' % observation,
                   headers={"content-type": "application/json"})
    else:
        r = c.post("/v1/episodes/r/act", json={"observation": observation})
    assert r.status_code == 422, r.text
    assert match in r.json()["detail"]
    # the episode and the server are unharmed
    assert c.post("/v1/episodes/r/act", json={"observation": {STATE: [0, 0, 0]}}).status_code == 200


def test_http_malformed_json_and_oversized_bodies(server):
    c, *_ = server
    r = c.post("/v1/route", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    r = c.post("/v1/route", content=b"x" * 5000, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "limit of 4096" in r.json()["detail"]


def test_http_token():
    engine, _ = make_engine()
    with TestClient(build_app(engine, ServerConfig(token="s3cret"))) as c:
        assert c.get("/healthz").status_code == 200
        assert c.get("/v1/experts").status_code == 401
        assert c.get("/v1/experts", headers={"Authorization": "Api-Key wrong"}).status_code == 401
        r = c.post("/v1/route", json={"instruction": DRAWER}, headers={"Authorization": "Api-Key s3cret"})
        assert r.status_code == 200


def test_metrics(server):
    c, *_ = server
    c.post("/v1/episodes", json={"instruction": DRAWER, "episode_id": "m"})
    c.post("/v1/episodes/m/act", json={"observation": {STATE: [1, 2, 3]}})
    c.post("/v1/episodes/m/act", json={"observation": {STATE: [1, 2]}})
    text = c.get("/metrics").text
    assert 'moira_requests_total{endpoint="act",transport="http"} 2.0' in text
    assert 'moira_errors_total{kind="InputError",transport="http"} 1.0' in text
    assert "moira_batch_size_count 1.0" in text
    assert 'moira_infer_seconds_count{expert="drawer"} 1.0' in text
    assert 'moira_route_seconds_count{expert="drawer"} 1.0' in text


def test_route_cache_counts_in_metrics_and_healthz():
    engine, _ = make_engine()
    engine = Engine(engine.router, engine.backend, route_cache=8)
    with TestClient(build_app(engine, ServerConfig())) as c:
        for eid in ("r1", "r2"):  # the same instruction twice: routed once
            c.post("/v1/episodes", json={"instruction": DRAWER, "episode_id": eid})
            assert c.post(f"/v1/episodes/{eid}/act", json={"observation": {STATE: [1, 2, 3]}}).status_code == 200
        text = c.get("/metrics").text
        assert "moira_route_cache_hits_total 1.0" in text and "moira_route_cache_misses_total 1.0" in text
        # the cached decision's microsecond lookup is not counted as routing time
        assert 'moira_route_seconds_count{expert="drawer"} 1.0' in text
        rc = c.get("/healthz").json()["route_cache"]
        assert {k: rc[k] for k in ("hits", "misses", "size", "capacity")} == {"hits": 1, "misses": 1, "size": 1, "capacity": 8}
        assert 0 < rc["bytes"] <= rc["max_bytes"]


def test_openapi_schema_is_served(server):
    c, *_ = server
    paths = c.get("/openapi.json").json()["paths"]
    assert {"/v1/route", "/v1/episodes", "/v1/episodes/{episode_id}/act", "/v1/episodes/{episode_id}", "/v1/experts"} <= set(paths)


# -- websocket --------------------------------------------------------------------------------------
def test_websocket_metadata_routing_and_reroute(server):
    c, engine, policies, _ = server
    with c.websocket_connect("/") as ws:
        meta = wire.unpackb(ws.receive_bytes())
        assert meta["pool"] == "tiny" and meta["experts"] == ["drawer", "bowl", "generalist"]
        assert meta["action_horizon"] == 4 and meta["action_dim"] == 2 and STATE in meta["observation"]
        ws.send_bytes(wire.packb(obs((1, 2, 3), DRAWER)))
        r = wire.unpackb(ws.receive_bytes())
        assert r["expert"] == "drawer" and r["routed"] and r["actions"].dtype == np.float32
        np.testing.assert_allclose(r["actions"], expected(policies, "drawer", np.float32([1, 2, 3])), rtol=1e-6)
        assert set(r["server_timing"]) >= {"infer_ms", "batch_size"} and "route_ms" in r and "switch_ms" in r
        ws.send_bytes(wire.packb(obs((1, 2, 3))))  # the prompt may be left out after the first step
        assert wire.unpackb(ws.receive_bytes())["routed"] is False
        ws.send_bytes(wire.packb(obs((1, 2, 3), BOWL)))
        r = wire.unpackb(ws.receive_bytes())
        assert r["expert"] == "bowl" and r["routed"]
        assert len(engine.live) == 1
    _wait(lambda: engine.live == [])  # the connection's episode ends with it


def _refusal(ws):
    """The text frame of a refusal, then the close."""
    text = ws.receive_text()
    with pytest.raises(WebSocketDisconnect) as info:
        ws.receive_bytes()
    return text, info.value.code


def _raw_array(dtype, data=b"\0" * 12, shape=(3,)):
    return msgpack.packb({STATE: {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)},
                          "prompt": DRAWER}, use_bin_type=True)


@pytest.mark.parametrize(
    ("frame", "match", "code"),
    [
        (b"\xc1\xc1", "malformed msgpack", 1003),
        (wire.packb([1, 2, 3]), "map with string keys", 1008),
        (msgpack.packb({1: 2}, use_bin_type=True, strict_types=False), "malformed msgpack", 1003),
        (wire.packb(obs((1, 2, 3))), "first observation of an episode must carry a 'prompt'", 1008),
        (wire.packb({"state": [1, 2, 3], "prompt": DRAWER}), "no 'observation/state'", 1008),
        (wire.packb(obs((1, 2), DRAWER)), "shape (3,), got (2,)", 1008),
        (wire.packb(obs((np.nan, 0, 0), DRAWER)), "NaN or infinite", 1008),
        (wire.packb(obs((np.inf, 0, 0), DRAWER)), "NaN or infinite", 1008),
        (wire.packb({STATE: np.array(["a", "b", "c"]), "prompt": DRAWER}), "real numbers", 1008),
        (wire.packb({STATE: np.zeros(3, np.float32), "prompt": 7}), "must be a string", 1008),
        (wire.packb({STATE: np.zeros(3, np.float32), "prompt": "  "}), "empty", 1008),
        (_raw_array("|O", b"\0" * 24), "not accepted", 1003),
        (_raw_array("|V4"), "not accepted", 1003),
        (_raw_array("<c8", b"\0" * 24), "not accepted", 1003),
        (_raw_array("<f4", b"\0" * 11), "needs 12 bytes", 1003),
        (b"\x00" * 5000, "limit of 4096", 1009),
    ],
)
def test_websocket_bad_input_is_a_text_frame_then_close(server, frame, match, code):
    c, engine, *_ = server
    with c.websocket_connect("/") as ws, c.websocket_connect("/") as other:
        ws.receive_bytes()
        other.receive_bytes()
        ws.send_bytes(frame)
        text, got = _refusal(ws)
        assert match in text and "\n" not in text and got == code
        # every other client keeps being served
        other.send_bytes(wire.packb(obs((1, 2, 3), BOWL)))
        assert wire.unpackb(other.receive_bytes())["expert"] == "bowl"


def test_websocket_text_frame_is_refused(server):
    c, *_ = server
    with c.websocket_connect("/") as ws:
        ws.receive_bytes()
        ws.send_text("hello")
        text, code = _refusal(ws)
        assert "binary msgpack frame" in text and code == 1003


def test_websocket_token():
    engine, _ = make_engine()
    with TestClient(build_app(engine, ServerConfig(token="s3cret"))) as c:
        for headers in ({}, {"Authorization": "Api-Key nope"}, {"Authorization": "s3cret"}):
            with pytest.raises(WebSocketDenialResponse) as info, c.websocket_connect("/", headers=headers):
                pass
            assert info.value.status_code == 401 and "token" in info.value.text
        with c.websocket_connect("/", headers={"Authorization": "Api-Key s3cret"}) as ws:
            assert wire.unpackb(ws.receive_bytes())["token_required"] is True


def test_a_refusal_is_said_and_the_connection_stays_open_for_the_next_instruction():
    pool = tiny_pool(fallback=None)
    policies = {eid: LinearPolicy(i) for i, eid in enumerate(pool.ids)}
    router = make_router("embedding", pool, encoder=hashing_encoder(512), descriptions="examples", cache=False,
                         threshold=0.9)  # "juggle three oranges" (confidence 1/3) abstains; the examples do not
    engine = Engine(router, Backend(policies, horizon=4, action_dim=2))
    with TestClient(build_app(engine)) as c:
        with c.websocket_connect("/") as ws:
            ws.receive_bytes()
            ws.send_bytes(wire.packb(obs((1, 2, 3), "juggle three oranges")))
            text = ws.receive_text()
            assert text.startswith("AbstentionError:") and "no fallback" in text and "\n" not in text
            assert engine.live == []
            # the same connection takes the next instruction (an episode of its own)
            ws.send_bytes(wire.packb(obs((1, 2, 3), DRAWER)))
            r = wire.unpackb(ws.receive_bytes())
            assert r["expert"] == "drawer" and r["out_of_scope"] is False and r["episode_id"] in engine.live
            np.testing.assert_allclose(r["actions"], expected(policies, "drawer", np.float32([1, 2, 3])), rtol=1e-6)
            # a refused new prompt ends the running episode: the next observation needs a prompt again
            ws.send_bytes(wire.packb(obs((1, 2, 3), "juggle three oranges")))
            assert ws.receive_text().startswith("AbstentionError:")
            ws.send_bytes(wire.packb(obs((1, 2, 3))))
            text, code = _refusal(ws)
            assert "must carry a 'prompt'" in text and code == 1008
        r = c.post("/v1/episodes", json={"instruction": "juggle three oranges"})
        assert r.status_code == 422 and "no fallback" in r.json()["detail"]


def test_out_of_scope_instructions_are_flagged_in_every_reply():
    pool = tiny_pool()  # with its generalist as fallback
    policies = {eid: LinearPolicy(i) for i, eid in enumerate(pool.ids)}
    router = make_router("embedding", pool, encoder=hashing_encoder(512), descriptions="examples", cache=False,
                         threshold=0.9)
    with TestClient(build_app(Engine(router, Backend(policies, horizon=4, action_dim=2)))) as c:
        with c.websocket_connect("/") as ws:
            ws.receive_bytes()
            ws.send_bytes(wire.packb(obs((1, 2, 3), "juggle three oranges")))
            r = wire.unpackb(ws.receive_bytes())
            assert r["out_of_scope"] is True and r["expert"] == "generalist" and r["predicted"] != "generalist"
            ws.send_bytes(wire.packb(obs((1, 2, 3))))
            assert wire.unpackb(ws.receive_bytes())["out_of_scope"] is True  # every reply of the episode
        c.post("/v1/episodes", json={"instruction": "juggle three oranges", "episode_id": "h"})
        a = c.post("/v1/episodes/h/act", json={"observation": {STATE: [1, 2, 3]}}).json()
        assert a["out_of_scope"] is True and a["expert"] == "generalist"


def test_an_adapter_that_goes_bad_fails_only_its_experts_requests(server):
    c, engine, policies, _ = server
    with c.websocket_connect("/") as good, c.websocket_connect("/") as bad:
        good.receive_bytes()
        bad.receive_bytes()
        good.send_bytes(wire.packb(obs((1, 2, 3), DRAWER)))
        wire.unpackb(good.receive_bytes())
        policies["bowl"].broken = True
        bad.send_bytes(wire.packb(obs((1, 2, 3), BOWL)))
        text, code = _refusal(bad)
        assert text.startswith("AdapterError:") and "checksum" in text and code == 1011
        good.send_bytes(wire.packb(obs((3, 2, 1))))
        assert wire.unpackb(good.receive_bytes())["expert"] == "drawer"
    r = c.post("/v1/episodes", json={"instruction": BOWL, "episode_id": "b"})
    assert c.post("/v1/episodes/b/act", json={"observation": {STATE: [1, 2, 3]}}).status_code == 503


def test_a_robot_that_disconnects_mid_request_ends_its_episode_and_harms_no_one(server):
    c, engine, policies, app = server
    with c.websocket_connect("/") as other:
        other.receive_bytes()
        gone = []
        for k in range(3):
            with c.websocket_connect("/") as ws:
                ws.receive_bytes()
                ws.send_bytes(wire.packb(obs((k, 2, 3), DRAWER)))
                r = wire.unpackb(ws.receive_bytes())
                assert r["episode_id"] in engine.live  # the episode runs
                gone.append(r["episode_id"])
                ws.send_bytes(wire.packb(obs((k, 2, 3))))
            # closed without reading the reply
        other.send_bytes(wire.packb(obs((1, 2, 3), BOWL)))
        mine = wire.unpackb(other.receive_bytes())
        assert mine["expert"] == "bowl"
        _wait(lambda: engine.live == [mine["episode_id"]])
    for eid in gone:  # their records are kept, ended
        rec = c.get(f"/v1/episodes/{eid}").json()
        assert rec["ended_s"] is not None and rec["steps"] >= 1 and rec["decisions"][0]["expert"] == "drawer"


def test_each_new_prompt_on_a_connection_is_an_episode_of_its_own_with_its_record(server):
    c, engine, policies, _ = server
    with c.websocket_connect("/") as ws:
        ws.receive_bytes()
        ws.send_bytes(wire.packb(obs((1, 2, 3), DRAWER)))
        first = wire.unpackb(ws.receive_bytes())
        ws.send_bytes(wire.packb(obs((1, 2, 3), DRAWER)))  # the same prompt again: the same episode
        same = wire.unpackb(ws.receive_bytes())
        ws.send_bytes(wire.packb(obs((1, 2, 3), BOWL)))
        second = wire.unpackb(ws.receive_bytes())
        assert first["episode_id"] == same["episode_id"] != second["episode_id"]
        assert first["routed"] and not same["routed"] and second["routed"] and second["expert"] == "bowl"
        assert engine.live == [second["episode_id"]]
        rec = c.get(f"/v1/episodes/{first['episode_id']}").json()
        assert rec["steps"] == 2 and rec["ended_s"] is not None and [d["expert"] for d in rec["decisions"]] == ["drawer"]
        live = c.get(f"/v1/episodes/{second['episode_id']}").json()
        assert live["ended_s"] is None and live["steps"] == 1
    assert c.get("/v1/episodes/ghost").status_code == 404


def test_prompts_over_the_limit_are_refused_on_every_transport_before_any_model_sees_them():
    engine, _ = make_engine()
    asked = []
    real = engine.router.route_batch
    engine.router.route_batch = lambda texts, *a, **k: asked.extend(texts) or real(texts, *a, **k)
    long = "open the top drawer " * 5  # 100 characters
    with TestClient(build_app(engine, ServerConfig(max_prompt_chars=60))) as c:
        for path, body in (("/v1/route", {"instruction": long}), ("/v1/episodes", {"instruction": long})):
            r = c.post(path, json=body)
            assert r.status_code == 422 and "limit of 60" in r.json()["detail"], r.text
        assert c.post("/v1/episodes", json={"instruction": DRAWER, "episode_id": "e"}).status_code == 201
        r = c.post("/v1/episodes/e/act", json={"observation": {STATE: [1, 2, 3], "prompt": long}})
        assert r.status_code == 422 and "limit of 60" in r.json()["detail"]
        with c.websocket_connect("/") as ws:
            ws.receive_bytes()
            ws.send_bytes(wire.packb(obs((1, 2, 3), long)))
            text, code = _refusal(ws)
            assert "100 characters" in text and "limit of 60" in text and code == 1008
    assert long.strip() not in asked and asked == [DRAWER]


def test_connections_over_the_limit_are_refused_at_the_handshake():
    engine, _ = make_engine()
    with TestClient(build_app(engine, ServerConfig(max_connections=2))) as c:
        with c.websocket_connect("/") as a, c.websocket_connect("/") as b:
            a.receive_bytes()
            b.receive_bytes()
            with pytest.raises(WebSocketDenialResponse) as info, c.websocket_connect("/"):
                pass
            assert info.value.status_code == 503 and "limit of 2 connections" in info.value.text
            assert c.get("/healthz").json()["connections"] == 2
        _wait(lambda: c.get("/healthz").json()["connections"] == 0)
        with c.websocket_connect("/") as again:  # room again
            assert wire.unpackb(again.receive_bytes())["pool"] == "tiny"


def test_live_episodes_over_the_limit_and_episodes_per_connection_are_refused():
    engine, _ = make_engine()
    with TestClient(build_app(engine, ServerConfig(max_episodes=2, max_episodes_per_connection=2))) as c:
        for eid in ("e1", "e2"):
            assert c.post("/v1/episodes", json={"instruction": DRAWER, "episode_id": eid}).status_code == 201
        r = c.post("/v1/episodes", json={"instruction": DRAWER, "episode_id": "e3"})
        assert r.status_code == 503 and "limit of 2 live episodes" in r.json()["detail"]
        c.delete("/v1/episodes/e1")
        assert c.post("/v1/episodes", json={"instruction": DRAWER, "episode_id": "e3"}).status_code == 201
        with c.websocket_connect("/") as ws:  # a websocket episode counts too
            ws.receive_bytes()
            ws.send_bytes(wire.packb(obs((1, 2, 3), DRAWER)))
            text, code = _refusal(ws)
            assert "limit of 2 live episodes" in text and code == 1013
        c.delete("/v1/episodes/e2")
        c.delete("/v1/episodes/e3")
        with c.websocket_connect("/") as ws:
            ws.receive_bytes()
            for prompt in (DRAWER, BOWL):
                ws.send_bytes(wire.packb(obs((1, 2, 3), prompt)))
                assert "actions" in wire.unpackb(ws.receive_bytes())
            ws.send_bytes(wire.packb(obs((1, 2, 3), "close the bottom drawer")))
            text, code = _refusal(ws)
            assert "limit of 2 episodes" in text and code == 1008


def test_the_episode_limit_holds_under_concurrent_starts_and_a_robot_changing_its_instruction_keeps_its_place():
    from concurrent.futures import ThreadPoolExecutor

    import httpx
    from websockets.sync.client import connect

    engine, _ = make_engine()
    app = build_app(engine, ServerConfig(max_episodes=2))
    with running(app) as port:
        def start(k):
            return httpx.post(f"http://127.0.0.1:{port}/v1/episodes", json={"instruction": DRAWER, "episode_id": f"e{k}"},
                              timeout=30).status_code

        with ThreadPoolExecutor(16) as ex:
            codes = list(ex.map(start, range(40)))
        assert codes.count(201) == 2 and codes.count(503) == 38 and len(engine.live) == 2
        for eid in list(engine.live):
            httpx.delete(f"http://127.0.0.1:{port}/v1/episodes/{eid}", timeout=30)

        def robot(k):
            with connect(f"ws://127.0.0.1:{port}", open_timeout=30) as ws:
                ws.recv(timeout=30)
                ws.send(wire.packb(obs((k, 2, 3), DRAWER)))
                first = ws.recv(timeout=30)
                if isinstance(first, str):
                    return "refused" if "limit of 2 live episodes" in first else first
                for prompt in (BOWL, DRAWER, BOWL):  # at the limit, changing its instruction takes its own place
                    ws.send(wire.packb(obs((k, 2, 3), prompt)))
                    reply = ws.recv(timeout=30)
                    if isinstance(reply, str):
                        return reply
                time.sleep(0.5)  # hold the episode while the others try
                return "served"

        with ThreadPoolExecutor(20) as ex:
            outcomes = list(ex.map(robot, range(20)))
        assert outcomes.count("served") == 2 and outcomes.count("refused") == 18, outcomes


def test_a_live_episodes_record_keeps_its_first_and_latest_decisions():
    engine, _ = make_engine()
    engine = Engine(engine.router, engine.backend, max_decisions=8)
    with TestClient(build_app(engine)) as c:
        c.post("/v1/episodes", json={"instruction": DRAWER, "episode_id": "talkative"})
        for k in range(30):
            c.post("/v1/episodes/talkative/act", json={"observation": {STATE: [1, 2, 3], "prompt": f"{BOWL} {k}"}})
        rec = c.get("/v1/episodes/talkative").json()
    assert len(rec["decisions"]) == 8 and rec["decisions_dropped"] == 23
    assert rec["decisions"][0]["instruction"] == DRAWER and rec["decisions"][-1]["instruction"] == f"{BOWL} 29"


def test_abandoned_episodes_are_reaped():
    engine, _ = make_engine()
    with TestClient(build_app(engine, ServerConfig(episode_timeout_s=0.05, reap_every_s=0.02))) as c:
        c.post("/v1/episodes", json={"instruction": DRAWER, "episode_id": "gone"})
        _wait(lambda: engine.live == [])  # polling the episode would keep it alive
        assert c.post("/v1/episodes/gone/act", json={"observation": {STATE: [0, 0, 0]}}).status_code == 404


# -- scheduling -------------------------------------------------------------------------------------
def _counting_runs(engine):
    """Record the episodes of every ``engine.run`` call."""
    calls = []
    real = engine.run

    def counting(jobs):
        calls.append(sorted(j.episode_id for j in jobs))
        return real(jobs)

    engine.run = counting
    return calls


def test_scheduler_serves_queued_requests_in_one_engine_run_and_isolates_a_bad_expert():
    engine, policies = make_engine()
    calls = _counting_runs(engine)
    for eid, text in (("a", DRAWER), ("b", BOWL), ("c", DRAWER)):
        engine.start(text, episode_id=eid)
    # an opt-in window with max_batch 3: the batch closes when the third request is in
    sch = Scheduler(engine, max_batch=3, window_ms=10_000)
    try:
        futs = {e: sch.infer(e, obs((1, 2, 3))) for e in "abc"}
        res = {e: f.result(timeout=10) for e, f in futs.items()}
        assert calls == [["a", "b", "c"]] and sch.stats.mean_size == 3
        assert {e: r.expert for e, r in res.items()} == {"a": "drawer", "b": "bowl", "c": "drawer"}
        assert all(r.timing["batch_size"] == 3 for r in res.values())
        # the bowl policy goes bad: its row fails alone, the others' chunks of the same call are served
        policies["bowl"].broken = True
        calls.clear()
        futs = {e: sch.infer(e, obs((1, 2, 3))) for e in "abc"}
        with pytest.raises(AdapterError):
            futs["b"].result(timeout=10)
        assert futs["a"].result(timeout=10).expert == "drawer" and futs["c"].result(timeout=10).expert == "drawer"
        assert calls == [["a", "b", "c"]]
    finally:
        sch.close()


class WholeBatchBackend(Backend):
    """Fails a whole batch holding a broken expert, as a regime's forward pass does."""

    def infer_batch(self, observations, expert_ids, episode_ids=None):
        for e in expert_ids:
            if self.policies[e].broken:
                raise AdapterError(f"adapters/{e}/adapter_model.safetensors: checksum changed since registration")
        return super().infer_batch(observations, expert_ids, episode_ids)


def test_a_batch_that_fails_whole_is_served_again_per_expert_so_only_the_bad_expert_fails():
    pool = tiny_pool()
    policies = {eid: LinearPolicy(i) for i, eid in enumerate(pool.ids)}
    router = make_router("embedding", pool, encoder=hashing_encoder(512), descriptions="examples", cache=False)
    engine = Engine(router, WholeBatchBackend(policies, horizon=4, action_dim=2))
    calls = _counting_runs(engine)
    for eid, text in (("a", DRAWER), ("b", BOWL), ("c", DRAWER)):
        engine.start(text, episode_id=eid)
    policies["bowl"].broken = True
    sch = Scheduler(engine, max_batch=3, window_ms=10_000)
    try:
        futs = {e: sch.infer(e, obs((1, 2, 3))) for e in "abc"}
        with pytest.raises(AdapterError, match="checksum"):
            futs["b"].result(timeout=10)
        for e in "ac":
            np.testing.assert_array_equal(futs[e].result(timeout=10).chunk, expected(policies, "drawer", np.float32([1, 2, 3])))
        assert calls[0] == ["a", "b", "c"] and sorted(calls[1:]) == [["a", "c"], ["b"]]
        assert sch.stats.retried_batches == 1
    finally:
        sch.close()


def test_a_second_request_of_an_episode_waits_for_the_first_and_sees_its_state():
    engine, policies = make_engine()
    calls = _counting_runs(engine)
    engine.start(DRAWER, episode_id="a")
    sch = Scheduler(engine, max_batch=8, window_ms=50)
    try:
        f1, f2, f3 = sch.infer("a", obs((1, 2, 3))), sch.infer("a", obs((3, 2, 1), BOWL)), sch.infer("b", obs((1, 1, 1), BOWL))
        r1, r2, r3 = f1.result(timeout=10), f2.result(timeout=10), f3.result(timeout=10)
        assert all(len(set(c)) == len(c) for c in calls) and len(calls) >= 2  # never twice in one batch
        assert r1.expert == "drawer" and r2.expert == "bowl" and r2.routed and r3.expert == "bowl"
        np.testing.assert_array_equal(r2.chunk, expected(policies, "bowl", np.float32([3, 2, 1])))
    finally:
        sch.close()


class GatedBackend(Backend):
    """A backend whose lane ``slow`` blocks until ``gate`` is set; every call is recorded."""

    def __init__(self, policies, lanes):
        super().__init__(policies, horizon=4, action_dim=2)
        self.lanes, self.gate, self.entered = lanes, threading.Event(), threading.Event()
        self.calls = []

    def lane(self, expert_id):
        return self.lanes[expert_id]

    def infer_batch(self, observations, expert_ids, episode_ids=None):
        self.calls.append(list(episode_ids))
        if self.lanes[expert_ids[0]] == "slow":
            self.entered.set()
            assert self.gate.wait(20)
        return super().infer_batch(observations, expert_ids, episode_ids)


def _gated_engine(slow_expert="bowl"):
    pool = tiny_pool()
    policies = {eid: LinearPolicy(i) for i, eid in enumerate(pool.ids)}
    backend = GatedBackend(policies, {e: ("slow" if e == slow_expert else "fast") for e in pool.ids})
    router = make_router("embedding", pool, encoder=hashing_encoder(512), descriptions="examples", cache=False)
    return Engine(router, backend), policies, backend


def test_a_slow_lane_holds_up_no_other_lane():
    engine, policies, backend = _gated_engine()
    engine.start(BOWL, episode_id="slow-robot")
    engine.start(DRAWER, episode_id="fast-robot")
    sch = Scheduler(engine)
    try:
        held = sch.infer("slow-robot", obs((1, 2, 3)))
        assert backend.entered.wait(10)  # the bowl lane is stuck in its backend call
        for k in range(5):  # the drawer lane serves on meanwhile
            r = sch.infer("fast-robot", obs((k, 1, 1))).result(timeout=10)
            np.testing.assert_array_equal(r.chunk, expected(policies, "drawer", np.float32([k, 1, 1])))
        assert not held.done()
        backend.gate.set()
        assert held.result(timeout=10).expert == "bowl"
    finally:
        backend.gate.set()
        sch.close()


def test_a_repeated_instruction_does_not_wait_behind_a_new_one_in_the_router():
    """An episode start whose instruction the route cache holds is served while the router is busy
    encoding another robot's new (long) prompt; the new one is served once the router is free."""
    pool = tiny_pool()
    policies = {eid: LinearPolicy(i) for i, eid in enumerate(pool.ids)}
    router = make_router("embedding", pool, encoder=hashing_encoder(512), descriptions="examples", cache=False)
    gate, entered = threading.Event(), threading.Event()
    real = router.route_batch

    def route_batch(texts):
        if any(t.startswith("slowly") for t in texts):
            entered.set()
            assert gate.wait(10)
        return real(texts)

    router.route_batch = route_batch
    engine = Engine(router, PolicyBackend(policies), route_cache=64)
    sch = Scheduler(engine)
    try:
        sch.infer("a", obs((0, 1, 1), DRAWER)).result(timeout=10)  # routed once: now cached
        new = sch.infer("b", obs((1, 1, 1), "slowly " + BOWL * 50))
        assert entered.wait(10)  # the router is stuck on b's prompt
        r = sch.infer("c", obs((2, 1, 1), DRAWER)).result(timeout=10)  # a new episode, a cached instruction
        assert r.expert == "drawer" and "cached" in r.decision.flags
        np.testing.assert_array_equal(r.chunk, expected(policies, "drawer", np.float32([2, 1, 1])))
        assert not new.done()
        gate.set()
        assert new.result(timeout=10).expert == "bowl"
    finally:
        gate.set()
        sch.close()


def test_requests_that_arrive_while_a_lane_computes_form_its_next_batch():
    """Continuous batching: no window, nothing waits for robots that have not sent; what queues
    while the worker is busy is served together the moment it is free."""
    engine, policies, backend = _gated_engine(slow_expert="drawer")
    for k in range(4):
        engine.start(DRAWER, episode_id=f"r{k}")
    sch = Scheduler(engine)  # window 0
    try:
        first = sch.infer("r0", obs((0, 1, 1)))
        assert backend.entered.wait(10)  # served alone, at once
        rest = [sch.infer(f"r{k}", obs((k, 1, 1))) for k in (1, 2, 3)]
        time.sleep(0.05)
        backend.gate.set()
        assert first.result(timeout=10).timing["batch_size"] == 1
        out = [f.result(timeout=10) for f in rest]
        assert backend.calls == [["r0"], ["r1", "r2", "r3"]] and all(r.timing["batch_size"] == 3 for r in out)
        for k, r in zip((1, 2, 3), out, strict=True):
            np.testing.assert_array_equal(r.chunk, expected(policies, "drawer", np.float32([k, 1, 1])))
    finally:
        backend.gate.set()
        sch.close()


def test_a_request_whose_caller_went_away_is_never_computed_and_frees_its_episode():
    engine, policies, backend = _gated_engine(slow_expert="drawer")
    engine.start(DRAWER, episode_id="busy")
    engine.start(DRAWER, episode_id="gone")
    sch = Scheduler(engine)
    try:
        first = sch.infer("busy", obs((0, 1, 1)))
        assert backend.entered.wait(10)  # the lane is busy with "busy"
        abandoned = sch.infer("gone", obs((5, 1, 1)))
        assert abandoned.cancel()  # the robot disconnected before its turn
        backend.gate.set()
        first.result(timeout=10)
        again = sch.infer("gone", obs((6, 1, 1))).result(timeout=10)  # its episode is not stuck
        np.testing.assert_array_equal(again.chunk, expected(policies, "drawer", np.float32([6, 1, 1])))
        assert ["gone"] in backend.calls and all(c != ["gone", "gone"] for c in backend.calls)
        assert sum(c.count("gone") for c in backend.calls) == 1  # the cancelled one was never run
    finally:
        backend.gate.set()
        sch.close()


def test_observations_the_server_checked_are_not_checked_again_in_the_engine():
    engine, _ = make_engine()
    seen = []
    real = engine.backend.check_observation
    engine.backend.check_observation = lambda o: (seen.append(1), real(o))
    with TestClient(build_app(engine, ServerConfig())) as c, c.websocket_connect("/") as ws:
        wire.unpackb(ws.receive_bytes())
        for _ in range(3):
            ws.send_bytes(wire.packb(obs((1, 2, 3), DRAWER)))
            assert "actions" in wire.unpackb(ws.receive_bytes())
    assert len(seen) == 3  # once per observation, as it arrived (the engine's own check skipped)
    # the engine still checks what a direct caller gives it
    with pytest.raises(InputError, match="shape"):
        engine.infer({"x": obs((1, 2), DRAWER)})


def test_scheduler_a_robot_rerouted_to_a_bad_expert_fails_alone():
    """Old bug: a failed batch was regrouped by each episode's expert *before* the batch's re-routing,
    so a robot whose new prompt routed it to an expert whose adapter went bad (disk-swap's activate
    raising AdapterError) sat in its old expert's group and failed every robot still on that expert."""
    engine, policies = make_engine()
    real_prepare = engine.backend.prepare

    def prepare(expert_id):
        if policies[expert_id].broken:  # as disk-swap's activate refuses a file that went bad
            raise AdapterError(f"adapters/{expert_id}/adapter_model.safetensors: truncated")
        real_prepare(expert_id)

    engine.backend.prepare = prepare
    for eid in "abc":
        engine.start(DRAWER, episode_id=eid)
    for eid in "abc":  # their drawer switch is done
        engine.infer({eid: obs((0, 0, 0))})
    policies["bowl"].broken = True
    sch = Scheduler(engine, max_batch=3, window_ms=10_000)
    try:
        futs = {"a": sch.infer("a", obs((1, 2, 3))), "b": sch.infer("b", obs((1, 2, 3), BOWL)),
                "c": sch.infer("c", obs((3, 2, 1)))}
        with pytest.raises(AdapterError, match="bowl"):
            futs["b"].result(timeout=10)
        for e, state in (("a", (1, 2, 3)), ("c", (3, 2, 1))):
            r = futs[e].result(timeout=10)
            assert r.expert == "drawer"
            np.testing.assert_array_equal(r.chunk, expected(policies, "drawer", np.float32(state)))
    finally:
        sch.close()


def test_scheduler_refuses_a_bad_observation_before_it_joins_a_batch():
    engine, _ = make_engine()
    calls = _counting_runs(engine)
    for eid in "ab":
        engine.start(DRAWER, episode_id=eid)
    sch = Scheduler(engine, max_batch=2, window_ms=50)
    try:
        good, bad = sch.infer("a", obs((1, 2, 3))), sch.infer("b", {STATE: np.zeros(2, np.float32)})
        with pytest.raises(InputError, match="shape"):
            bad.result(timeout=10)
        assert good.result(timeout=10).expert == "drawer"
        assert calls == [["a"]]
    finally:
        sch.close()


class FlakySession:
    """A per-episode session that fails for one episode; counts what it was sent."""

    def __init__(self, parent, fail):
        self.parent, self.fail = parent, fail

    def submit(self, o):
        self.parent.sent.append(float(o[STATE][0]))
        self.o = o

    def result(self):
        if self.fail:
            raise BackendError("the remote timed out")
        return {"actions": (self.parent.w @ np.asarray(self.o[STATE], np.float32)).reshape(4, 2)}


class SessionPolicy(LinearPolicy):
    stateless = False

    def __init__(self, seed):
        super().__init__(seed)
        self.sent, self.fail_next = [], set()
        self.opened = 0

    def session(self):
        self.opened += 1
        return FlakySession(self, self.opened in self.fail_next)


def test_a_failing_row_fails_alone_and_nothing_is_sent_twice():
    pool = tiny_pool()
    policies = {eid: SessionPolicy(i) for i, eid in enumerate(pool.ids)}
    policies["drawer"].fail_next = {2}  # the second episode's session on drawer fails
    router = make_router("embedding", pool, encoder=hashing_encoder(512), descriptions="examples", cache=False)
    engine = Engine(router, Backend(policies, horizon=4, action_dim=2))
    for eid in "abc":
        engine.start(DRAWER, episode_id=eid)
    sch = Scheduler(engine, max_batch=3, window_ms=10_000)
    try:
        futs = {e: sch.infer(e, obs((k, 2, 3))) for k, e in enumerate("abc")}
        with pytest.raises(BackendError, match="timed out"):
            futs["b"].result(timeout=10)
        for k, e in ((0, "a"), (2, "c")):
            np.testing.assert_allclose(futs[e].result(timeout=10).chunk, expected(policies, "drawer", np.float32([k, 2, 3])))
        assert sorted(policies["drawer"].sent) == [0.0, 1.0, 2.0]  # one submit per request: no retry
    finally:
        sch.close()


def running(app):
    """``app`` under a real uvicorn on a free loopback port, in a thread."""
    return serve_in_thread(app, lifespan="on", ws_per_message_deflate=False)


def test_sixteen_concurrent_robots_on_different_experts_get_their_own_actions_in_mixed_batches():
    from moira.client import WebsocketClient

    engine, policies = make_engine()
    app = build_app(engine, ServerConfig(batch_window_ms=50))
    texts = [DRAWER, BOWL, "close the bottom drawer"]
    errors, results = [], {}
    with running(app) as port:
        start = threading.Barrier(16)

        def robot(i):
            try:
                rng = np.random.default_rng(i)
                with WebsocketClient("127.0.0.1", port) as cl:
                    start.wait(timeout=30)
                    got = []
                    for step in range(10):
                        s = rng.normal(size=3).astype(np.float32)
                        r = cl.infer({STATE: s, "prompt": texts[i % 3] if step < 5 else texts[(i + 1) % 3]})
                        got.append((s, r))
                    results[i] = got
            except Exception as err:  # noqa: BLE001
                errors.append(err)

        threads = [threading.Thread(target=robot, args=(i,)) for i in range(16)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    assert not errors and len(results) == 16
    route = {t: engine.router.route(t).expert_id for t in texts}
    assert set(route.values()) == {"drawer", "bowl"}
    for i, got in results.items():
        for step, (s, r) in enumerate(got):
            want = route[texts[i % 3] if step < 5 else texts[(i + 1) % 3]]
            assert r["expert"] == want
            np.testing.assert_allclose(r["actions"], expected(policies, want, s), rtol=1e-5, atol=1e-6)
    stats = app.state.moira.batch_stats
    assert stats.requests == 160 and stats.mean_size > 1


# -- property-based: random input never crashes the server nor gets a 5xx ----------------------------
_json = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**20), 10**20) | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=10),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
    max_leaves=10,
)


@pytest.fixture(scope="module")
def shared_client():
    engine, _ = make_engine()
    with TestClient(build_app(engine, ServerConfig(max_frame_bytes=4096))) as c:
        c.post("/v1/episodes", json={"instruction": DRAWER, "episode_id": "p"})
        yield c


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from([STATE, "prompt", "x"]) | st.text(max_size=6), _json, max_size=4))
def test_random_json_observations_never_get_a_5xx(shared_client, observation):
    r = shared_client.post("/v1/episodes/p/act", json={"observation": observation})
    assert r.status_code < 500, r.text
    if r.status_code == 404:  # a random prompt may not re-route into... anything but a clean answer
        shared_client.post("/v1/episodes", json={"instruction": DRAWER, "episode_id": "p"})


_arrays = st.builds(
    lambda dtype, shape, seed: (np.random.default_rng(seed).normal(size=shape) * 10).astype(dtype),
    st.sampled_from(["<f4", "<f8", "|u1", "<i8", "|b1", "<f2"]),
    st.lists(st.integers(0, 4), max_size=2).map(tuple) | st.just((3,)),
    st.integers(0, 2**32 - 1),
)
_frame_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats() | st.text(max_size=10)
    | st.binary(max_size=10) | _arrays,
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
    max_leaves=10,
)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.one_of(st.binary(max_size=300), st.dictionaries(st.sampled_from([STATE, "prompt"]) | st.text(max_size=6),
                                                          _frame_values, max_size=4).map(wire.packb)))
def test_random_frames_get_a_reply_or_a_text_frame(shared_client, frame):
    with shared_client.websocket_connect("/") as ws:
        ws.receive_bytes()
        ws.send_bytes(frame)
        msg = ws.receive()
        assert msg["type"] == "websocket.send"
        if msg.get("text") is not None:
            assert "\n" not in msg["text"]
        else:
            assert wire.unpackb(msg["bytes"])["actions"].shape == (4, 2)
    assert shared_client.get("/healthz").status_code == 200


def _wait(cond, timeout=10.0):
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("condition not reached in time")
        time.sleep(0.01)
