"""The Ray Serve application's parts without a cluster: the expert replica's warm bookkeeping and
adapter loading and unloading (its class, built directly), and the ingress backend's handling of a
replica that dies mid-call, fails, or never answers (a fake deployment handle). Skipped without Ray."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

pytest.importorskip("ray.serve")
from ray import exceptions as rx  # noqa: E402

from moira.distributed.ray_app import ExpertReplica  # noqa: E402
from moira.distributed.ray_backend import RayExpertBackend  # noqa: E402
from moira.errors import BackendError  # noqa: E402
from moira.experts import load_pool  # noqa: E402

STATE = "observation/state"


@pytest.fixture(scope="module")
def replica():
    r = ExpertReplica.func_or_class({"pool": "metaworld", "max_models_per_replica": 2})
    yield r
    r._worker.close(5)


def test_a_replica_computes_each_new_instructions_text_features_once(replica, monkeypatch):
    calls = []
    real = replica.backend.warm
    monkeypatch.setattr(replica.backend, "warm", lambda texts: (calls.append(list(texts)), real(texts)))
    obs = [{STATE: np.zeros(39, np.float32), "prompt": p} for p in ("open the drawer", "push the puck", "open the drawer")]
    assert asyncio.run(replica.warm(obs)) == ["open the drawer", "push the puck"]
    assert asyncio.run(replica.warm(obs)) == []  # remembered: no second encoder pass, no thread hop
    assert calls == [["open the drawer", "push the puck"]]
    assert replica._warmed.weight == len("open the drawer") + len("push the puck")  # bounded in bytes


def test_an_evicted_adapter_is_unloaded_only_when_its_requests_are_done(replica):
    loaded = asyncio.run(replica._load("mw_push"))
    assert "mw_push" in replica.backend.regime.expert_ids and replica.loads >= 1
    done = threading.Event()
    with loaded:  # a request in flight
        t = threading.Thread(target=lambda: (loaded.__del__(), done.set()))  # what Serve calls on eviction
        t.start()
        time.sleep(0.2)
        assert not done.is_set() and "mw_push" in replica.backend.regime.expert_ids
    t.join(10)
    assert done.is_set() and "mw_push" not in replica.backend.regime.expert_ids
    loaded.__del__()  # a second call (Python's own, at collection) changes nothing


class _Resp:
    def __init__(self, outcome):
        self.outcome = outcome

    def result(self, timeout_s=None):
        if isinstance(self.outcome, BaseException):
            raise self.outcome
        return self.outcome


class FakeHandle:
    """A deployment handle whose calls answer with the given outcomes in turn."""

    def __init__(self, outcomes):
        self.outcomes, self.calls = list(outcomes), []

    def options(self, multiplexed_model_id):
        self.options_calls = getattr(self, "options_calls", 0) + 1
        return _ModelHandle(self, multiplexed_model_id)


class _ModelHandle:
    """``handle.options(multiplexed_model_id=...)``: a copy bound to one model id."""

    def __init__(self, parent, model):
        self.parent, self.model = parent, model

    @property
    def infer(self):
        return self

    def remote(self, payload):
        self.parent.calls.append((self.model, len(payload)))
        return _Resp(self.parent.outcomes.pop(0))


def _reply(n):
    return {"chunks": np.ones((n, 4, 4), np.float32), "replica": "r1", "hit": True, "loads": 1, "loaded": ["mw_push"]}


def _obs(n):
    return [{STATE: np.zeros(39, np.float32), "prompt": "push the puck"} for _ in range(n)]


def test_a_query_whose_replica_died_is_sent_again():
    handle = FakeHandle([rx.ActorDiedError(), rx.ActorUnavailableError("gone", None), _reply(2)])
    backend = RayExpertBackend(handle, load_pool("metaworld"), timeout_s=10)
    out = backend.infer_batch(_obs(2), ["mw_push", "mw_push"])
    assert out.shape == (2, 4, 4) and handle.calls == [("mw_push", 2)] * 3
    assert backend.retries == 2 and backend.stats()["replicas"]["r1"]["requests"] == 2


def test_each_experts_queries_carry_its_own_multiplexed_id():
    handle = FakeHandle([_reply(1), _reply(2), _reply(1)])
    backend = RayExpertBackend(handle, load_pool("metaworld"))
    backend.infer_batch(_obs(1), ["mw_push"])
    backend.infer_batch(_obs(2), ["mw_press", "mw_press"])
    backend.infer_batch(_obs(1), ["mw_push"])
    assert handle.calls == [("mw_push", 1), ("mw_press", 2), ("mw_push", 1)]
    assert handle.options_calls == 2  # one handle per expert, made once (options() copies the handle)


def test_a_replica_that_fails_or_never_answers_fails_the_query_naming_the_expert():
    err = rx.RayTaskError("infer", "Traceback", ValueError("adapter refused"))
    backend = RayExpertBackend(FakeHandle([err]), load_pool("metaworld"))
    with pytest.raises(BackendError, match="expert 'mw_push' failed on its replica"):
        backend.infer_batch(_obs(1), ["mw_push"])
    backend = RayExpertBackend(FakeHandle([rx.GetTimeoutError()]), load_pool("metaworld"), timeout_s=0.5)
    with pytest.raises(BackendError, match="no replica answered within 0.5 s"):
        backend.infer_batch(_obs(1), ["mw_push"])
    backend = RayExpertBackend(FakeHandle([_reply(3)]), load_pool("metaworld"))  # a wrong number of chunks
    with pytest.raises(BackendError, match="shape"):
        backend.infer_batch(_obs(2), ["mw_push", "mw_push"])
