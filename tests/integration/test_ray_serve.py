"""MoIRA on Ray Serve, for real: one local Ray cluster for the module (2 CPUs, loopback), the built-in
Meta-World pool behind the ingress, two expert replicas holding at most two adapters each.

* the real openpi-client, several robots at once on different experts: every action equals the one
  computed directly through the engine for the same expert and observation;
* repeated requests for one expert land on a replica that already holds it (the replicas report
  their multiplexed adapters and whether each call found its expert loaded);
* a replica killed mid-run (``ray.kill`` of its actor) is replaced and the robots lose no request;
  the ingress keeps every episode's expert;
* the single-process server's answers to bad input come back the same through the Ray ingress.

``moira serve --ray`` itself (a cluster of its own) is tested in ``test_ray_cli.py``.
"""

from __future__ import annotations

import os
import socket
import threading
import time

import httpx
import msgpack
import numpy as np
import pytest

from moira import wire

pytestmark = pytest.mark.integration
ray = pytest.importorskip("ray")
pytest.importorskip("ray.serve")

STATE = "observation/state"
# One example instruction of each expert (each routes to its own expert).
PROMPTS = {"mw_push": "reach the goal position with the gripper", "mw_articulate": "open the door by pulling its handle",
           "mw_press": "press the button on the front of the box", "mw_grasp": "pick up the puck and place it at the goal"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_app():
    from ray import serve

    from moira.distributed.ray_app import build

    os.environ.setdefault("MOIRA_NUM_THREADS", "1")
    port = _free_port()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False,
             runtime_env={"env_vars": {"MOIRA_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}})
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": port})
        app = build({"pool": "metaworld", "max_models_per_replica": 2, "expert_timeout_s": 30},
                    ingress={"ray_actor_options": {"num_cpus": 0.25}},
                    experts={"num_replicas": 2, "ray_actor_options": {"num_cpus": 0.25}})
        serve.run(app, name="moira", route_prefix="/")
        yield port
    finally:
        serve.shutdown()
        ray.shutdown()


@pytest.fixture(scope="module")
def direct():
    """The same pool through the in-process engine: the reference actions."""
    from moira.engine import Engine, backend_for_pool
    from moira.experts import load_pool
    from moira.routers import make_router

    pool = load_pool("metaworld")
    return Engine(make_router(None, pool), backend_for_pool(pool, bare_expert=None))


def _reference(engine, expert: str, prompt: str, state: np.ndarray) -> np.ndarray:
    from moira.benchmarks.metaworld_eval import predict_chunks

    return predict_chunks(engine, state[None], [prompt], [expert])[0]


def _health(port: int) -> dict:
    return httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=30).json()


def test_openpi_robots_on_different_experts_get_their_own_experts_actions(ray_app, direct):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    got: dict[str, list] = {}
    errors: list[BaseException] = []

    def robot(expert: str, k: int) -> None:
        try:
            policy = WebsocketClientPolicy(host="127.0.0.1", port=ray_app)
            rng = np.random.default_rng(k)
            rows = []
            for _ in range(6):
                s = rng.uniform(-1, 1, size=39).astype(np.float32)
                out = policy.infer({STATE: s, "prompt": PROMPTS[expert]})
                rows.append((s, out))
            got[f"{expert}-{k}"] = rows
        except BaseException as err:  # noqa: BLE001 - reported below
            errors.append(err)

    threads = [threading.Thread(target=robot, args=(e, k)) for k, e in enumerate([*PROMPTS, *PROMPTS])]
    for t in threads:
        t.start()
    for t in threads:
        t.join(180)
    assert not errors and len(got) == 8
    for name, rows in got.items():
        expert = name.rsplit("-", 1)[0]
        for s, out in rows:
            assert out["expert"] == expert and out["out_of_scope"] is False
            np.testing.assert_allclose(out["actions"], _reference(direct, expert, PROMPTS[expert], s), atol=1e-5)
    assert len({out["episode_id"] for rows in got.values() for _, out in rows}) == 8  # one episode per robot


def test_repeated_requests_for_one_expert_land_where_it_is_loaded(ray_app):
    from moira.client import WebsocketClient

    with WebsocketClient("127.0.0.1", ray_app, timeout=60) as policy:
        for _ in range(3):  # warm: the expert loads on some replica, and Serve learns where
            policy.infer({STATE: np.zeros(39, np.float32), "prompt": PROMPTS["mw_push"]})
        time.sleep(1.0)  # replicas push their multiplexed model ids every 0.1 s
        before = _health(ray_app)["backend"]
        for _ in range(20):
            policy.infer({STATE: np.zeros(39, np.float32)})
        after = _health(ray_app)["backend"]
    hits = sum(r["hits"] for r in after["replicas"].values()) - sum(r["hits"] for r in before["replicas"].values())
    assert after["requests"] - before["requests"] == 20 and hits == 20
    holders = [rid for rid, r in after["replicas"].items() if "mw_push" in r["loaded"]]
    assert holders and all(len(r["loaded"]) <= 2 for r in after["replicas"].values())  # max_models_per_replica


def test_a_killed_replica_is_replaced_and_no_request_is_lost(ray_app):
    from ray import serve

    from moira.client import WebsocketClient

    results, errors = [], []
    stop = threading.Event()

    def robot() -> None:
        try:
            with WebsocketClient("127.0.0.1", ray_app, timeout=120) as policy:
                first = policy.infer({STATE: np.zeros(39, np.float32), "prompt": PROMPTS["mw_articulate"]})
                results.append(first)
                while not stop.is_set():
                    results.append(policy.infer({STATE: np.zeros(39, np.float32)}))
                    time.sleep(0.02)
        except BaseException as err:  # noqa: BLE001
            errors.append(err)

    t = threading.Thread(target=robot)
    t.start()
    try:
        while len(results) < 5 and t.is_alive():
            time.sleep(0.05)
        holders = [rid for rid, r in _health(ray_app)["backend"]["replicas"].items() if "mw_articulate" in r["loaded"]]
        assert holders
        actors = ray.util.list_named_actors(all_namespaces=True)
        victim = next(a["name"] for a in actors if a["namespace"] == "serve" and "ExpertReplica" in a["name"]
                      and a["name"].endswith(holders[0]))
        n0 = len(results)
        ray.kill(ray.get_actor(victim, namespace="serve"), no_restart=True)
        deadline = time.monotonic() + 90
        while len(results) < n0 + 30 and time.monotonic() < deadline and t.is_alive():
            time.sleep(0.1)
    finally:
        stop.set()
        t.join(120)
    assert not errors, errors
    assert len(results) >= n0 + 30  # served on through the replacement
    assert {r["expert"] for r in results} == {"mw_articulate"} and len({r["episode_id"] for r in results}) == 1
    status = serve.status().applications["moira"].deployments["ExpertReplica"]
    assert status.status in ("HEALTHY", "UPDATING")


def _raw(dtype: str, data: bytes = b"\0" * 156, shape=(39,)) -> bytes:
    return msgpack.packb({STATE: {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)},
                          "prompt": PROMPTS["mw_push"]}, use_bin_type=True)


@pytest.mark.parametrize(("frame", "match", "code"), [
    (b"\xc1\xc1", "malformed msgpack", 1003),
    (wire.packb([1, 2, 3]), "map with string keys", 1008),
    (wire.packb({STATE: np.zeros(39, np.float32)}), "must carry a 'prompt'", 1008),
    (wire.packb({STATE: np.zeros(7, np.float32), "prompt": "push the puck"}), "shape (39,), got (7,)", 1008),
    (wire.packb({STATE: np.full(39, np.nan, np.float32), "prompt": "push the puck"}), "NaN or infinite", 1008),
    (wire.packb({STATE: np.zeros(39, np.float32), "prompt": 7}), "must be a string", 1008),
    (wire.packb({STATE: np.zeros(39, np.float32), "prompt": "x" * 5000}), "limit of 4096", 1008),
    (_raw("|O", b"\0" * 312), "not accepted", 1003),
    (_raw("<f4", b"\0" * 11), "needs 156 bytes", 1003),
])
def test_bad_input_gets_the_single_process_servers_answer(ray_app, frame, match, code):
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    with connect(f"ws://127.0.0.1:{ray_app}", max_size=None, open_timeout=60) as ws:
        wire.unpackb(ws.recv(timeout=60))
        ws.send(frame)
        text = ws.recv(timeout=60)
        assert isinstance(text, str) and match in text and "\n" not in text
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=60)
        assert info.value.rcvd is not None and info.value.rcvd.code == code
    r = httpx.post(f"http://127.0.0.1:{ray_app}/v1/route", json={"instruction": "   "}, timeout=60)
    assert r.status_code == 422 and "empty" in r.json()["detail"]
