import numpy as np
import pytest

from moira.encoders import CachedEncoder, HashingEncoder
from moira.errors import InputError, UnknownNameError
from moira.routers import make_router, router_names
from moira.testing import tiny_pool


@pytest.fixture
def enc():
    return HashingEncoder(512)


def test_registry_lists_builtin_routers_and_suggests():
    assert {"embedding", "prompt", "cascade"} <= set(router_names())
    with pytest.raises(UnknownNameError, match="Did you mean 'embedding'"):
        make_router("embeding", tiny_pool())


def test_routes_by_description_and_decision_record(enc):
    r = make_router("embedding", tiny_pool(), encoder=enc, cache=False)
    d = r.route("open the drawer of the cabinet please")
    assert d.expert_id == "drawer" and d.predicted_id == "drawer"
    assert d.ranking[0] == "drawer" and set(d.ranking) == {"drawer", "bowl", "generalist"}
    assert list(d.scores.values()) == sorted(d.scores.values(), reverse=True)
    assert abs(sum(d.probabilities.values()) - 1.0) < 1e-9
    assert d.confidence == d.probabilities["drawer"]
    assert d.router == "embedding/simple" and not d.abstained and d.latency_ms >= 0
    assert d.to_dict()["expert"] == "drawer"


def test_batch_equals_single(enc):
    r = make_router("embedding", tiny_pool(), encoder=enc, descriptions="all", cache=False)
    texts = ["open the top drawer", "put the black bowl on the plate", "close it"]
    batch = r.route_batch(texts)
    for t, d in zip(texts, batch, strict=True):
        one = r.route(t)
        assert one.expert_id == d.expert_id
        assert one.scores == pytest.approx(d.scores)


def test_examples_take_max_and_leave_one_out_hides_own_task(enc):
    r = make_router("embedding", tiny_pool(), encoder=enc, descriptions="examples", cache=False)
    d = r.route("put the black bowl on the plate")
    assert d.expert_id == "bowl"
    assert d.scores["bowl"] == pytest.approx(1.0, abs=1e-5)  # identical to its example
    loo = r.route("put the black bowl on the plate", exclude_task="bowl-plate")
    # The only example is hidden, so the expert falls back to its simple description.
    assert loo.scores["bowl"] < 0.99
    sim = enc.encode(["put the black bowl on the plate", tiny_pool()["bowl"].descriptions.simple])
    assert loo.scores["bowl"] == pytest.approx(float(sim[0] @ sim[1]), abs=1e-5)


def test_abstention_routes_to_fallback(enc):
    pool = tiny_pool(confidence_threshold=0.99)
    r = make_router("embedding", pool, encoder=enc, cache=False, temperature=1.0)
    d = r.route("open the drawer")
    assert d.abstained and d.expert_id == "generalist" and d.predicted_id == "drawer"
    assert "fallback" in d.flags
    no_fb = make_router("embedding", tiny_pool(fallback=None), encoder=enc, cache=False, threshold=0.99, temperature=1.0)
    d2 = no_fb.route("open the drawer")
    assert d2.abstained and d2.expert_id == "drawer" and "fallback" not in d2.flags


@pytest.mark.parametrize("bad", ["", "   \n\t", None, 3])
def test_bad_instruction_is_refused(enc, bad):
    r = make_router("embedding", tiny_pool(), encoder=enc, cache=False)
    with pytest.raises(InputError):
        r.route(bad)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [({"descriptions": "fancy"}, "descriptions must be one of"), ({"temperature": 0}, "temperature"),
     ({"threshold": 2.0}, "threshold must be in [0, 1]")],
)
def test_bad_router_options(enc, kwargs, needle):
    with pytest.raises(InputError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        make_router("embedding", tiny_pool(), encoder=enc, cache=False, **kwargs)


def test_cached_encoder_reuses_disk_and_keys_on_text(tmp_path):
    calls = []

    class Counting(HashingEncoder):
        def encode(self, texts):
            calls.append(list(texts))
            return super().encode(texts)

    enc = CachedEncoder(Counting(64), folder=tmp_path)
    a = enc.encode(["one", "two"])
    b = enc.encode(["one", "two"])
    assert np.array_equal(a, b) and len(calls) == 1
    enc.encode(["one", "three"])
    assert len(calls) == 2
    # A torn cache file is recomputed, not trusted.
    path = tmp_path / f"{enc.key(['one', 'two'])}.npy"
    path.write_bytes(b"garbage")
    assert np.array_equal(enc.encode(["one", "two"]), a) and len(calls) == 3
