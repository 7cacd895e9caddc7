"""The backbone's instruction-embedding cache: each text encoded once, and bounded."""

import numpy as np
import pytest

from moira.policies.metaworld_mlp import TextCache
from moira.testing import hashing_encoder


class Counting:
    def __init__(self):
        self.inner, self.seen = hashing_encoder(64), []

    def encode(self, texts):
        self.seen += list(texts)
        return self.inner.encode(texts)


def test_each_text_is_encoded_once_and_rows_follow_the_input_order():
    enc = Counting()
    cache = TextCache(enc)
    a = cache(["open the drawer", "push the puck", "open the drawer"])
    b = cache(["push the puck"])
    assert enc.seen == ["open the drawer", "push the puck"]
    assert a.shape == (3, 64) and a.dtype == np.float32
    np.testing.assert_array_equal(a[0], a[2])
    np.testing.assert_array_equal(a[1], b[0])
    np.testing.assert_allclose(a, enc.inner.encode(["open the drawer", "push the puck", "open the drawer"]), rtol=1e-6)


def test_the_cache_is_bounded_least_recently_used_out_first():
    enc = Counting()
    cache = TextCache(enc, capacity=2)
    cache(["a"])
    cache(["b"])
    cache(["a"])  # a is now the most recent
    cache(["c"])  # b goes
    assert len(cache) == 2
    enc.seen.clear()
    cache(["a", "c"])
    assert enc.seen == []
    cache(["b"])
    assert enc.seen == ["b"]
    with pytest.raises(ValueError, match="at least 1"):
        TextCache(enc, capacity=0)


def test_a_row_evicted_by_another_call_while_this_one_encodes_is_still_served():
    """Old bug: the bounded cache checked which texts it held, encoded the others, then read the held
    ones back; a call in another thread (engines sharing a backend) evicting them meanwhile made this
    one fail with KeyError."""
    import threading

    inner = hashing_encoder(64)
    entered, go = threading.Event(), threading.Event()

    class Gated:
        def encode(self, texts):
            if "slow" in texts:
                entered.set()
                assert go.wait(10)
            return inner.encode(texts)

    cache = TextCache(Gated(), capacity=2)
    cache(["a", "b"])
    out, errors = [], []

    def first():
        try:
            out.append(cache(["a", "slow"]))  # "a" is held; "slow" is encoded
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(err)

    t = threading.Thread(target=first)
    t.start()
    assert entered.wait(10)
    cache(["c", "d"])  # evicts "a" (and "b") while the first call encodes
    go.set()
    t.join(10)
    assert errors == []
    np.testing.assert_allclose(out[0], inner.encode(["a", "slow"]), rtol=1e-6)
    assert len(cache) == 2


def test_a_kept_row_does_not_keep_its_whole_encoder_batch_alive():
    """Old gap: a cached row was a view of the encoder's (N, D) batch, so one row left of a batch
    kept all N alive and the capacity did not bound the memory."""
    import gc
    import weakref

    inner, batches = hashing_encoder(64), []

    class Watched:
        def encode(self, texts):
            out = inner.encode(texts)
            batches.append(weakref.ref(out))
            return out

    cache = TextCache(Watched(), capacity=1)
    cache([f"text {i}" for i in range(50)])  # 49 evicted at once, one row kept
    gc.collect()
    assert len(cache) == 1 and batches[0]() is None
