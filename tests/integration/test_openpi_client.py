"""openpi's own client (PyPI openpi-client 0.1.2, installed --no-deps) against a real `moira serve`
process on loopback with the shipped Meta-World pool: metadata, routed action chunks of the right
shape, a prompt change that re-routes, an error text frame surfaced as RuntimeError, the token header."""

import numpy as np
import pytest

pytest.importorskip("openpi_client")
pytestmark = [
    pytest.mark.integration,
    # openpi-client 0.1.2 opens its connection the way websockets >= 17 deprecates; not ours to change.
    pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning"),
]

from openpi_client.websocket_client_policy import WebsocketClientPolicy  # noqa: E402
from websockets.exceptions import InvalidStatus  # noqa: E402

from moira.server.process import ServerProcess  # noqa: E402

TOKEN = "integration-s3cret"
STATE = "observation/state"
PUSH = "push the puck to the goal"
DOOR = "open the door by pulling its handle"


@pytest.fixture(scope="module")
def server():
    with ServerProcess(["--pool", "metaworld", "--regime", "multi-lora", "--token", TOKEN]) as srv:
        yield srv


def _state(seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, 39).astype(np.float32)


def test_banner_says_where_and_what(server):
    assert server.banner[0].startswith("moira serve: listening on ws://127.0.0.1:")
    assert "mw_push" in server.banner[1] and "multi-lora" in server.banner[1]


def test_episodes_with_openpi_client(server):
    policy = WebsocketClientPolicy("127.0.0.1", server.port, api_key=TOKEN)
    meta = policy.get_server_metadata()
    assert meta["pool"] == "metaworld" and "mw_push" in meta["experts"]
    assert meta["action_horizon"] == 4 and meta["action_dim"] == 4
    assert meta["observation"][STATE] == {"shape": [39], "dtype": "float32"}
    first = policy.infer({STATE: _state(0), "prompt": PUSH})
    assert first["actions"].shape == (4, 4) and first["actions"].dtype == np.float32
    assert first["expert"] == "mw_push" and first["routed"] and first["route_ms"] > 0
    assert first["server_timing"]["infer_ms"] > 0
    for step in range(1, 5):
        out = policy.infer({STATE: _state(step), "prompt": PUSH})
        assert out["expert"] == "mw_push" and not out["routed"] and out["route_ms"] == 0
    policy.reset()  # sends nothing: the new prompt below is the episode boundary
    out = policy.infer({STATE: _state(9), "prompt": DOOR})
    assert out["expert"] == "mw_articulate" and out["routed"]
    assert np.all(np.isfinite(out["actions"]))


def test_error_text_frame_is_a_runtime_error(server):
    policy = WebsocketClientPolicy("127.0.0.1", server.port, api_key=TOKEN)
    policy.infer({STATE: _state(), "prompt": PUSH})
    with pytest.raises(RuntimeError, match=r"'observation/state' must have shape \(39,\), got \(3,\)"):
        policy.infer({STATE: np.zeros(3, np.float32), "prompt": PUSH})
    with pytest.raises(RuntimeError, match="NaN or infinite"):
        WebsocketClientPolicy("127.0.0.1", server.port, api_key=TOKEN).infer(
            {STATE: np.full(39, np.nan, np.float32), "prompt": PUSH})
    # the server keeps serving everyone else
    assert WebsocketClientPolicy("127.0.0.1", server.port, api_key=TOKEN).infer(
        {STATE: _state(), "prompt": PUSH})["actions"].shape == (4, 4)


@pytest.mark.parametrize("key", [None, "wrong"])
def test_token_header(server, key):
    with pytest.raises(InvalidStatus) as info:
        WebsocketClientPolicy("127.0.0.1", server.port, api_key=key)
    assert info.value.response.status_code == 401
    assert b"token" in info.value.response.body
