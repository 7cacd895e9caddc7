"""A remote expert: a real ``moira serve`` on loopback is one expert of a pool beside local adapters.

The front pool replaces one Meta-World expert's adapter by ``policy: {kind: remote}`` pointing at a
second ``moira serve`` process. Episodes are routed to both; then the remote goes away mid-run: its
expert's requests fail with a clear error, fast, and the local experts' episodes go on.
"""

from __future__ import annotations

import numpy as np
import pytest

from moira.engine import Engine, backend_for_pool
from moira.experts import load_pool
from moira.experts.pool import ExpertPool
from moira.policies.remote import RemoteExpertError
from moira.routers import make_router
from moira.testing.processes import start_moira_serve, stop_process

pytestmark = pytest.mark.integration
REMOTE = "mw_push"


def _serve(*args: str):
    return start_moira_serve(*args)


def _stop(proc) -> None:
    stop_process(proc)


def mixed_pool(url: str, token: str | None = None) -> ExpertPool:
    """The built-in Meta-World pool with ``mw_push`` served by a remote server."""
    base = load_pool("metaworld")
    data = base.to_dict()
    data["backbone"]["path"] = str(base.root / data["backbone"]["path"])
    for e in data["experts"]:
        if e["adapter"] is not None:
            e["adapter"]["path"] = str(base.root / e["adapter"]["path"])
        if e["id"] == REMOTE:
            e["adapter"] = None
            e["policy"] = {"kind": "remote", "url": url, "timeout_s": 5.0, **({"token": token} if token else {})}
    return ExpertPool.from_dict({**data, "name": "metaworld-remote"}, source="mixed")


@pytest.fixture(scope="module")
def remote():
    proc, port = _serve("--pool", "metaworld", "--token", "s3cret")
    yield proc, port
    _stop(proc)


def _obs(prompt: str | None = None):
    o = {"observation/state": np.random.default_rng(0).normal(size=39).astype(np.float32)}
    return {**o, "prompt": prompt} if prompt else o


def test_wrong_token_is_a_clear_error(remote):
    _, port = remote
    pool = mixed_pool(f"ws://127.0.0.1:{port}", token="wrong")
    backend = backend_for_pool(pool, bare_expert=None)
    with pytest.raises(RemoteExpertError, match="refused the connection"):
        backend.infer_batch([_obs("push the puck")], [REMOTE])


@pytest.mark.timeout(120)  # a hang (not bounded by timeout_s) fails here, not a slow machine
def test_remote_expert_beside_local_then_the_remote_goes_away(remote):
    proc, port = remote
    pool = mixed_pool(f"ws://127.0.0.1:{port}", token="s3cret")
    engine = Engine(make_router(None, pool), backend_for_pool(pool, regime="multi-lora", bare_expert=None))
    push = next(e for e in pool if e.id == REMOTE).examples[0].instruction
    drawer = "open the drawer"
    assert engine.start(push, episode_id="remote").expert_id == REMOTE
    local = engine.start(drawer, episode_id="local").expert_id
    assert local != REMOTE
    out = engine.step({"remote": _obs(), "local": _obs()})  # one engine step, split into local + remote
    assert out["remote"].expert == REMOTE and out["remote"].chunk.shape == out["local"].chunk.shape == (4, 4)
    # The remote's chunk is what the remote itself serves for that prompt.
    from moira.client import WebsocketClient

    with WebsocketClient("127.0.0.1", port, token="s3cret") as c:
        direct = c.infer(_obs(push))["actions"]
    np.testing.assert_allclose(out["remote"].chunk, direct, atol=1e-6)
    for _ in range(3):
        engine.step({"remote": _obs(), "local": _obs()})

    _stop(proc)  # the remote goes away mid-run
    with pytest.raises(RemoteExpertError, match=rf"remote expert '{REMOTE}' at ws://127.0.0.1:{port}"):
        engine.infer({"remote": _obs()})  # bounded by timeout_s: no hang (the test's timeout)
    for _ in range(3):  # the local expert's episode goes on
        assert engine.step({"local": _obs()})["local"].expert == local
    with pytest.raises(RemoteExpertError, match="not retried for another"):  # then it fails at once
        engine.infer({"remote": _obs()})  # (the message says it: no connection was tried)


def test_front_server_isolates_a_dead_remote_to_its_own_episodes(tmp_path):
    import yaml

    from moira.client import ServerError, WebsocketClient

    back, back_port = _serve("--pool", "metaworld")
    front = None
    try:
        pool = mixed_pool(f"ws://127.0.0.1:{back_port}")
        path = tmp_path / "pool.yaml"
        path.write_text(yaml.safe_dump(pool.to_dict()))
        front, port = _serve("--pool", str(path))
        push = next(e for e in pool if e.id == REMOTE).examples[0].instruction
        with WebsocketClient("127.0.0.1", port) as a, WebsocketClient("127.0.0.1", port) as b:
            assert a.infer(_obs(push))["expert"] == REMOTE
            local = b.infer(_obs("open the drawer"))["expert"]
            assert local != REMOTE
            _stop(back)
            with pytest.raises(ServerError, match=f"remote expert '{REMOTE}'"):
                a.infer(_obs(push))
            assert b.infer(_obs("open the drawer"))["expert"] == local
    finally:  # both processes go, whatever failed
        if front is not None:
            _stop(front)
        _stop(back)
