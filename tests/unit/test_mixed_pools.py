"""Mixed pools: the manifest's policy blocks, the composite backend's dispatch, remote-expert failures,
and LeRobot's absence from the core environment."""

from __future__ import annotations

import importlib.util
import threading
import time

import numpy as np
import pytest

from moira.engine import CompositeBackend, Engine
from moira.errors import ConfigError, InputError, MissingDependencyError, PoolError
from moira.experts.pool import ExpertPool
from moira.testing import TINY_POOL, EchoBackend, fake_observation, hashing_encoder

HAS_LEROBOT = importlib.util.find_spec("lerobot") is not None


def _pool_with(policy: dict | None = None, adapter: str | None = None, expert: int = 0) -> ExpertPool:
    data = {**TINY_POOL, "experts": [dict(e) for e in TINY_POOL["experts"]]}
    if policy is not None:
        data["experts"][expert]["policy"] = policy
    if adapter is not None:
        data["experts"][expert]["adapter"] = adapter
    return ExpertPool.from_dict(data)


# -- the manifest ---------------------------------------------------------------------------------
def test_policy_blocks_validate():
    lr = _pool_with({"kind": "lerobot", "path": "act", "adapter": "act-push",
                     "inputs": {"observation.environment_state": "observation/state"}})
    ref = lr["drawer"].policy
    assert ref.kind == "lerobot" and ref.adapter.path == "act-push" and ref.url is None
    rm = _pool_with({"kind": "remote", "url": "ws://127.0.0.1:8000", "token": "$TOKEN", "timeout_s": 2})
    assert rm["drawer"].policy.timeout_s == 2.0
    again = ExpertPool.from_dict(rm.to_dict())  # a dumped pool loads back
    assert again["drawer"].policy == rm["drawer"].policy


@pytest.mark.parametrize("policy, adapter, message", [
    ({"kind": "lerobot"}, None, "a lerobot policy needs 'path'"),
    ({"kind": "remote"}, None, "a remote policy needs 'url'"),
    ({"kind": "remote", "url": "http://h:1"}, None, "url"),
    ({"kind": "remote", "url": "ws://h:1", "path": "x"}, None, "path not used by a remote policy"),
    ({"kind": "lerobot", "path": "p", "token": "t"}, None, "token not used by a lerobot policy"),
    ({"kind": "lerobot", "path": "p", "adaptor": "a"}, None, "adaptor"),
    ({"kind": "remote", "url": "ws://h:1", "timeout_s": 0}, None, "timeout_s"),
    ({"kind": "openvla", "path": "p"}, None, "kind"),
    ({"kind": "lerobot", "path": "p"}, "adapters/x", "either 'adapter'"),
])
def test_bad_policy_blocks_are_refused_with_the_field(policy, adapter, message):
    with pytest.raises(PoolError, match="experts.0.policy|experts.0") as err:
        _pool_with(policy, adapter)
    assert message in str(err.value)


# -- the composite backend ------------------------------------------------------------------------
def test_composite_splits_one_batch_per_sub_backend_and_keeps_row_order():
    a, b = EchoBackend(["drawer", "pusher"]), EchoBackend(["generalist"])
    comp = CompositeBackend([a, b])
    assert comp.expert_ids == ["drawer", "pusher", "generalist"] and (comp.horizon, comp.action_dim) == (4, 2)
    obs = [fake_observation(float(i)) for i in range(4)]
    ids = ["generalist", "drawer", "pusher", "generalist"]
    out = comp.infer_batch(obs, ids)
    owner = {"drawer": a, "pusher": a, "generalist": b}
    for i, e in enumerate(ids):
        np.testing.assert_array_equal(out[i], owner[e].expected(e, obs[i]))
    assert a.batches == [["drawer", "pusher"]] and b.batches == [["generalist", "generalist"]]
    comp.prepare("generalist")
    assert b.prepared == ["generalist"]
    # each part is its own lane; an episode's state lives on the part of its expert, and a switch
    # to another part ends it on the old one
    assert comp.lane("drawer") == comp.lane("pusher") != comp.lane("generalist")
    comp.begin("ep", "pusher")
    comp.begin("ep", "generalist")
    comp.end("ep")
    assert a.begins == [("ep", "pusher")] and b.begins == [("ep", "generalist")]
    assert a.ends == b.ends == ["ep", "ep"]  # ended on the others at each begin, then on all


def test_composite_refusals():
    with pytest.raises(ConfigError, match="served by two backends"):
        CompositeBackend([EchoBackend(["x"]), EchoBackend(["x"])])
    with pytest.raises(ConfigError, match="different shapes"):
        CompositeBackend([EchoBackend(["x"], horizon=4), EchoBackend(["y"], horizon=8)])
    with pytest.raises(InputError, match="observation"):
        CompositeBackend([EchoBackend(["x"])]).check_observation({"prompt": "no state"})


def test_a_failing_sub_backend_fails_with_its_own_error_and_the_others_still_serve():
    from moira.policies.remote import RemoteExpertError

    class Down(EchoBackend):
        def infer_batch(self, observations, expert_ids, episode_ids=None):
            raise RemoteExpertError(expert_ids[0], "ws://127.0.0.1:1", "unreachable")

    comp = CompositeBackend([EchoBackend(["drawer", "pusher", "bowl"]), Down(["generalist"])])
    engine = Engine(_router(), comp)
    engine.start("open the top drawer", episode_id="local", expert_id="drawer")
    engine.start("do anything", episode_id="far", expert_id="generalist")
    with pytest.raises(RemoteExpertError, match="remote expert 'generalist'"):
        engine.step({"local": fake_observation(), "far": fake_observation()})
    assert engine.step({"local": fake_observation()})["local"].expert == "drawer"


def _router():
    from moira.routers import make_router

    return make_router("embedding", ExpertPool.from_dict(TINY_POOL), encoder=hashing_encoder())


# -- remote experts -------------------------------------------------------------------------------
def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_remote_that_is_down_fails_fast_and_clearly():
    from moira.policies.remote import RemoteExpertError, RemotePolicy

    port = _free_port()
    p = RemotePolicy(f"ws://127.0.0.1:{port}", timeout_s=2, expert_id="far")
    with pytest.raises(RemoteExpertError, match=rf"remote expert 'far' at ws://127.0.0.1:{port}: unreachable"):
        p.infer(fake_observation(prompt="x"))
    with pytest.raises(RemoteExpertError, match="unreachable .*; not retried for another"):
        p.infer(fake_observation(prompt="x"))  # refused at once, without another connection attempt


def test_remote_that_is_slow_times_out_then_recovers():
    pytest.importorskip("websockets")
    from websockets.sync.server import serve

    from moira.policies.remote import RemoteExpertError, RemotePolicy
    from moira import wire

    calls = []

    def handler(ws):
        assert ws.request.headers.get("Authorization") == "Api-Key s3cret"
        ws.send(wire.packb({"action_horizon": 4}))
        for msg in ws:
            calls.append(wire.unpackb(msg)["prompt"])
            if len(calls) == 1:
                time.sleep(1.5)  # the first request is too slow
            ws.send(wire.packb({"actions": np.ones((4, 2), np.float32)}))

    server = serve(handler, "127.0.0.1", 0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        port = server.socket.getsockname()[1]
        p = RemotePolicy(f"ws://127.0.0.1:{port}", token="s3cret", timeout_s=0.5, expert_id="slow", retry_after_s=1.0)
        with pytest.raises(RemoteExpertError, match="remote expert 'slow' .*no reply within 0.5 s"):
            p.infer(fake_observation(prompt="first"))
        with pytest.raises(RemoteExpertError, match="no reply within 0.5 s; not retried for another"):
            p.infer(fake_observation(prompt="at once"))  # fails fast: no second wait on a slow server
        # Nothing was sent: without the fail-fast window a new connection would have carried "at once".
        assert calls == ["first"]
        time.sleep(1.1)
        out = p.infer(fake_observation(prompt="second"))  # then a new connection, a prompt reply
        np.testing.assert_array_equal(out["actions"], np.ones((4, 2), np.float32))
        assert p.metadata == {"action_horizon": 4}
    finally:
        server.shutdown()


def test_remote_token_from_the_environment(monkeypatch):
    from moira.policies.remote import RemotePolicy

    monkeypatch.setenv("MY_TOKEN", "abc")
    assert RemotePolicy("ws://127.0.0.1:1", token="$MY_TOKEN")._token == "abc"


# -- LeRobot is optional --------------------------------------------------------------------------
@pytest.mark.skipif(HAS_LEROBOT, reason="LeRobot is installed here")
def test_lerobot_expert_without_lerobot_says_what_to_install(tmp_path):
    from moira.engine import backend_for_pool

    data = {**TINY_POOL, "experts": [{**e, "policy": {"kind": "lerobot", "path": str(tmp_path)}} for e in TINY_POOL["experts"]]}
    pool = ExpertPool.from_dict(data)
    with pytest.raises(MissingDependencyError, match="make setup-lerobot"):
        backend_for_pool(pool, bare_expert=None)


def test_a_remote_that_answers_garbage_fails_as_that_expert():
    """Old bug: an undecodable reply raised the decoder's WireError (an InputError, which a front server
    reports as the robot's own bad data), and NaN actions were passed on to the robot."""
    pytest.importorskip("websockets")
    from websockets.sync.server import serve

    from moira.policies.remote import RemoteExpertError, RemotePolicy
    from moira import wire

    replies = [b"\xc1 not msgpack", wire.packb({"actions": np.full((4, 2), np.nan, np.float32)}),
               wire.packb({"actions": [["a", "b"]]}), wire.packb({"actions": np.ones((4, 2), np.float32)})]

    def handler(ws):
        ws.send(wire.packb({"action_horizon": 4}))
        for _ in ws:
            ws.send(replies.pop(0))

    server = serve(handler, "127.0.0.1", 0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        p = RemotePolicy(f"ws://127.0.0.1:{server.socket.getsockname()[1]}", timeout_s=5, expert_id="far",
                         retry_after_s=0)
        for match in ("not a msgpack-numpy frame", "NaN or infinite", r"no \(H, A\) action chunk"):
            with pytest.raises(RemoteExpertError, match=rf"remote expert 'far' .*{match}"):
                p.infer(fake_observation(prompt="x"))
        np.testing.assert_array_equal(p.infer(fake_observation(prompt="x"))["actions"], np.ones((4, 2), np.float32))
    finally:
        server.shutdown()


def _wait_for(cond, timeout=10.0):
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout, "condition not reached in time"
        time.sleep(0.01)


def test_a_remote_expert_keeps_one_connection_per_episode():
    from moira.engine import PolicyBackend
    from moira.policies.remote import RemotePolicy
    from moira.testing.remote import StubRemote

    pytest.importorskip("websockets")
    stub = StubRemote()
    try:
        backend = CompositeBackend([EchoBackend(["drawer", "bowl"]),
                                    PolicyBackend({"generalist": RemotePolicy(stub.url, timeout_s=5, expert_id="generalist")})])
        engine = Engine(_router(), backend)
        for eid in ("r1", "r2"):
            engine.start("anything", episode_id=eid, expert_id="generalist")
        for _ in range(2):
            out = engine.infer({"r1": fake_observation(), "r2": fake_observation()})
        assert out["r1"].chunk[0, 0] == out["r2"].chunk[0, 0] == 2  # each connection saw its own 2 requests
        assert sorted(map(len, stub.connections)) == [2, 2]
        engine.end("r1")
        _wait_for(lambda: stub.closed == 1)  # the episode's connection closes with it
        # a new prompt is a new episode for the remote too: a connection of its own
        again = "does every household task reasonably well"  # routed to the generalist again
        assert engine.infer({"r2": fake_observation(prompt=again)})["r2"].expert == "generalist"
        _wait_for(lambda: len(stub.connections) == 3)
        assert stub.connections[-1] == [again]
        backend.close()
    finally:
        stub.stop()


@pytest.mark.parametrize("hung", [False, True], ids=["slow", "hung"])
def test_a_slow_or_hung_remote_delays_only_its_own_robots(hung):
    from moira.engine import PolicyBackend
    from moira.policies.remote import RemoteExpertError, RemotePolicy
    from moira.server.scheduler import Scheduler
    from moira.testing.remote import StubRemote

    pytest.importorskip("websockets")
    stub = StubRemote(hold=True)
    local = EchoBackend(["drawer", "bowl"])
    remote = RemotePolicy(stub.url, timeout_s=0.5 if hung else 30, expert_id="generalist")
    engine = Engine(_router(), CompositeBackend([local, PolicyBackend({"generalist": remote})]))
    engine.start("anything", episode_id="far", expert_id="generalist")
    engine.start("open the top drawer", episode_id="near", expert_id="drawer")
    sch = Scheduler(engine)
    try:
        held = sch.infer("far", fake_observation(prompt="anything"))
        assert stub.received.wait(10)  # the remote has the request and sits on it
        for k in range(5):  # the local robot is served meanwhile, with its own actions
            r = sch.infer("near", fake_observation(float(k))).result(timeout=10)
            np.testing.assert_array_equal(r.chunk, local.expected("drawer", fake_observation(float(k))))
        if hung:
            with pytest.raises(RemoteExpertError, match=r"remote expert 'generalist' .*no reply within 0.5 s"):
                held.result(timeout=10)
        else:
            assert not held.done()
            stub.release.set()
            assert held.result(timeout=10).chunk[0, 0] == 1
    finally:
        sch.close()
        stub.stop()
        engine.backend.close()


def test_one_robots_refused_request_or_ended_episode_does_not_take_the_remote_down_for_others():
    """Only an unreachable, hung or closing server marks a remote expert down; a refusal of one
    request, or an episode ended while its reply was pending, fails that request alone."""
    pytest.importorskip("websockets")
    from websockets.sync.server import serve

    from moira import wire
    from moira.policies.remote import RemoteExpertError, RemotePolicy

    def handler(ws):
        ws.send(wire.packb({"action_horizon": 4}))
        for msg in ws:
            if wire.unpackb(msg)["prompt"] == "refuse me":
                ws.send("AbstentionError: no expert fits 'refuse me'")
            elif wire.unpackb(msg)["prompt"] == "hold":
                time.sleep(1.0)
                return
            else:
                ws.send(wire.packb({"actions": np.ones((4, 2), np.float32)}))

    server = serve(handler, "127.0.0.1", 0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        remote = RemotePolicy(f"ws://127.0.0.1:{server.socket.getsockname()[1]}", timeout_s=5, expert_id="far")
        a, b = remote.session(), remote.session()
        assert b.infer(fake_observation(prompt="fine"))["actions"].shape == (4, 2)
        with pytest.raises(RemoteExpertError, match="refused the request: AbstentionError"):
            a.infer(fake_observation(prompt="refuse me"))
        assert b.infer(fake_observation(prompt="fine"))["actions"].shape == (4, 2)  # not "not retried for ..."
        c = remote.session()
        c.submit(fake_observation(prompt="hold"))
        threading.Timer(0.2, c.close).start()  # the episode ends while its reply is pending
        with pytest.raises(RemoteExpertError, match="episode ended before the reply came"):
            c.result()
        assert remote._down is None
        assert b.infer(fake_observation(prompt="fine"))["actions"].shape == (4, 2)
    finally:
        server.shutdown()
