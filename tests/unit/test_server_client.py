"""moira.client: torch-free (proved with an import hook that blocks torch), both transports, clear errors."""

import contextlib
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from moira.client import HttpClient, ServerError, WebsocketClient
from moira.engine import Engine, PolicyBackend, check_state
from moira.routers import make_router
from moira.server.app import ServerConfig, bind, build_app
from moira.testing import hashing_encoder, tiny_pool
from moira.testing.processes import serve_in_thread

STATE = "observation/state"


class Policy:
    def __init__(self, value):
        self.value = value

    def infer(self, obs):
        return {"actions": np.full((4, 2), self.value, np.float32) + np.asarray(obs[STATE], np.float32)[:2]}

    def reset(self):
        pass


class Backend(PolicyBackend):
    def check_observation(self, obs):
        check_state(obs, STATE, 3)


@contextlib.contextmanager
def running(token=None):
    pool = tiny_pool()
    router = make_router("embedding", pool, encoder=hashing_encoder(512), descriptions="examples", cache=False)
    engine = Engine(router, Backend({e: Policy(float(i)) for i, e in enumerate(pool.ids)}, horizon=4, action_dim=2))
    with serve_in_thread(build_app(engine, ServerConfig(token=token))) as port:
        yield port


@pytest.fixture(scope="module")
def port():
    with running(token="s3cret") as p:
        yield p


_BLOCK = """
import sys, importlib.abc
BLOCKED = ("torch", "transformers", "sentence_transformers", "fastapi", "uvicorn", "starlette", "typer", "peft")
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked import of {name}")
sys.meta_path.insert(0, Block())
"""


def test_client_imports_neither_torch_nor_transformers_and_talks_to_a_server(port):
    code = _BLOCK + textwrap.dedent(f"""
        import numpy as np
        from moira.client import HttpClient, WebsocketClient
        with WebsocketClient("127.0.0.1", {port}, token="s3cret") as ws:
            assert ws.metadata["pool"] == "tiny"
            out = ws.infer({{"observation/state": np.zeros(3, np.float32), "prompt": "open the top drawer"}})
            assert out["expert"] == "drawer" and out["actions"].shape == (4, 2)
        with HttpClient("http://127.0.0.1:{port}", token="s3cret") as http:
            assert http.route("put the black bowl on the plate")["expert"] == "bowl"
        heavy = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
        assert not heavy, heavy
        print("ok")
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


def test_websocket_client(port):
    with WebsocketClient("127.0.0.1", port, token="s3cret") as ws:
        assert ws.metadata["experts"] == ["drawer", "bowl", "generalist"]
        out = ws.infer({STATE: np.array([1, 2, 3], np.float32), "prompt": "open the top drawer"})
        np.testing.assert_allclose(out["actions"], np.full((4, 2), 0.0) + [1, 2])
        assert ws.infer({STATE: np.zeros(3, np.float32), "prompt": "put the black bowl on the plate"})["expert"] == "bowl"
        ws.reset()  # sends nothing
        with pytest.raises(ServerError, match="shape") as info:
            ws.infer({STATE: np.zeros(5, np.float32)})
        assert isinstance(info.value, RuntimeError)


def test_websocket_client_wrong_token_and_no_server(port):
    with pytest.raises(ServerError, match="HTTP 401.*token") as info:
        WebsocketClient("127.0.0.1", port, token="wrong")
    assert info.value.status == 401
    free = bind("127.0.0.1", 0)
    p = free.getsockname()[1]
    free.close()
    with pytest.raises(ServerError, match="cannot connect"):
        WebsocketClient("127.0.0.1", p, open_timeout=2)


def test_http_client(port):
    with HttpClient(f"http://127.0.0.1:{port}", token="s3cret") as http:
        assert http.healthz()["status"] == "ok"
        assert [e["id"] for e in http.experts()["experts"]] == ["drawer", "bowl", "generalist"]
        ep = http.start("put the black bowl on the plate")
        out = http.act(ep["episode_id"], {STATE: np.array([1, 2, 3], np.float32)})
        assert out["expert"] == "bowl" and out["actions"].dtype == np.float32 and out["actions"].shape == (4, 2)
        assert http.end(ep["episode_id"])["steps"] == 1
        with pytest.raises(ServerError, match="HTTP 404") as info:
            http.end(ep["episode_id"])
        assert info.value.status == 404
    with HttpClient(f"http://127.0.0.1:{port}") as anonymous, pytest.raises(ServerError, match="HTTP 401"):
        anonymous.experts()


def test_a_reply_that_comes_too_late_never_answers_the_next_request():
    """Old gap: after a timeout the connection stayed open, so the next infer() got the previous
    observation's late reply and a robot would execute actions computed for another state."""
    import threading
    import time

    import numpy as np
    from websockets.sync.server import serve

    from moira import wire
    from moira.client import ServerError, WebsocketClient

    def handler(ws):
        ws.send(wire.packb({"pool": "slow"}))
        for k, msg in enumerate(ws):
            if k == 0:
                time.sleep(0.6)  # the first reply is late
            ws.send(wire.packb({"actions": np.full((1, 1), wire.unpackb(msg)["n"], np.float32)}))

    server = serve(handler, "127.0.0.1", 0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        with WebsocketClient("127.0.0.1", server.socket.getsockname()[1], timeout=0.2) as robot:
            with pytest.raises(ServerError, match="no reply within 0.2 s; the connection is closed"):
                robot.infer({"n": 1})
            with pytest.raises(ServerError):  # never reply #1 for observation #2
                robot.infer({"n": 2})
    finally:
        server.shutdown()
