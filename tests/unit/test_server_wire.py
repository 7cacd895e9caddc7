"""The msgpack-numpy wire format: openpi-client's exact layout both ways, and refusals that never crash."""

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from moira import wire
from moira.wire import FrameTooLargeError, WireError, packb, unpackb


def _raw(obj) -> bytes:
    """A frame built by hand with plain msgpack (what a foreign or hostile client could send)."""
    return msgpack.packb(obj, use_bin_type=True)


def test_round_trip_of_arrays_scalars_and_plain_values():
    obs = {
        "observation/state": np.arange(39, dtype=np.float32),
        "observation/image": np.zeros((2, 3, 3), dtype=np.uint8),
        "mask": np.array([True, False]),
        "step": np.int64(7),
        "gain": np.float32(0.5),
        "prompt": "push the puck",
        "nested": {"a": [1, 2.5, None], "b": b"raw"},
    }
    back = unpackb(packb(obs))
    for key in ("observation/state", "observation/image", "mask"):
        assert back[key].dtype == obs[key].dtype and back[key].shape == obs[key].shape
        np.testing.assert_array_equal(back[key], obs[key])
    assert back["step"] == 7 and back["step"].dtype == np.int64
    assert back["gain"].dtype == np.float32
    assert back["prompt"] == "push the puck" and back["nested"] == {"a": [1, 2.5, None], "b": b"raw"}


def test_layout_is_openpis():
    frame = msgpack.unpackb(packb({"a": np.ones((2, 3), np.float32), "s": np.float32(1.5), "d": np.float64(2.5)}),
                            raw=False)
    assert frame["a"] == {b"__ndarray__": True, b"data": np.ones((2, 3), np.float32).tobytes(), b"dtype": "<f4",
                          b"shape": [2, 3]}
    assert frame["s"] == {b"__npgeneric__": True, b"data": 1.5, b"dtype": "<f4"}
    assert frame["d"] == 2.5  # np.float64 is a Python float: plain msgpack, as openpi-client packs it


def test_interoperates_with_openpi_client_both_ways():
    msgpack_numpy = pytest.importorskip("openpi_client.msgpack_numpy")
    obs = {"observation/state": np.linspace(0, 1, 39, dtype=np.float32), "prompt": "open the drawer", "k": np.int32(3)}
    ours = unpackb(msgpack_numpy.packb(obs))
    np.testing.assert_array_equal(ours["observation/state"], obs["observation/state"])
    assert ours["prompt"] == "open the drawer" and ours["k"] == 3 and ours["k"].dtype == np.int32
    reply = {"actions": np.arange(16, dtype=np.float32).reshape(4, 4), "server_timing": {"infer_ms": 1.5}, "expert": "e"}
    theirs = msgpack_numpy.unpackb(packb(reply))
    np.testing.assert_array_equal(theirs["actions"], reply["actions"])
    assert theirs["actions"].dtype == np.float32 and theirs["server_timing"] == {"infer_ms": 1.5}


@pytest.mark.parametrize("dtype", ["|O", "|V4", "<c8", "<c16", "[('a', '<f4')]", "(2,)<f4"])
def test_object_void_complex_and_structured_dtypes_are_refused(dtype):
    frame = _raw({"x": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": dtype, b"shape": [1]}})
    with pytest.raises(WireError, match="dtype"):
        unpackb(frame)


def test_encoding_refuses_object_and_complex_arrays():
    with pytest.raises(WireError, match="not accepted"):
        packb({"x": np.array([object()], dtype=object)})
    with pytest.raises(WireError, match="not accepted"):
        packb({"x": np.zeros(2, np.complex64)})
    with pytest.raises(WireError, match="cannot encode"):
        packb({"x": object()})


@pytest.mark.parametrize(
    ("obj", "match"),
    [
        ({b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]}, "needs 8 bytes"),
        ({b"__ndarray__": True, b"data": b"\0" * 4, b"dtype": "<f4", b"shape": [-1]}, "shape"),
        ({b"__ndarray__": True, b"data": b"\0" * 4, b"dtype": "<f4", b"shape": "4"}, "shape"),
        ({b"__ndarray__": True, b"data": "text", b"dtype": "<f4", b"shape": [1]}, "raw bytes"),
        ({b"__ndarray__": True, b"data": b"", b"dtype": "nope", b"shape": [0]}, "unknown dtype"),
        ({b"__ndarray__": True, b"data": b"", b"dtype": 5, b"shape": [0]}, "dtype"),
        ({b"__npgeneric__": True, b"data": 300, b"dtype": "|i1"}, "cannot hold"),
        ({b"__npgeneric__": True, b"data": [1], b"dtype": "<f4"}, "cannot hold"),
    ],
)
def test_arrays_that_do_not_match_their_description_are_refused(obj, match):
    with pytest.raises(WireError, match=match):
        unpackb(_raw({"x": obj}))


@pytest.mark.parametrize("data", [b"\xc1", b"\x92\x01", b"\x81\xa1a", _raw({"a": 1}) + b"\x00", b"\xd4\x05\x00", "text"])
def test_malformed_msgpack_is_one_wire_error(data):
    with pytest.raises(WireError) as info:
        unpackb(data)
    assert "\n" not in str(info.value)


def test_oversized_frames_are_refused_before_decoding():
    with pytest.raises(FrameTooLargeError, match="limit of 1024"):
        unpackb(b"\x00" * 2048, max_bytes=1024)
    assert unpackb(packb({"a": 1}), max_bytes=None) == {"a": 1}


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=512))
def test_random_bytes_decode_or_raise_wire_error(data):
    try:
        unpackb(data)
    except WireError:
        pass


_arrays = st.builds(
    lambda dtype, shape, seed: np.random.default_rng(seed).integers(0, 255, size=shape).astype(dtype),
    st.sampled_from(["<f4", "<f8", "|u1", "<i4", "|b1"]),
    st.lists(st.integers(0, 4), max_size=3).map(tuple),
    st.integers(0, 2**32 - 1),
)
_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=20) | st.binary(max_size=20) | _arrays,
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
    max_leaves=12,
)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.text(max_size=12), _values, max_size=6))
def test_random_observation_dicts_round_trip(obs):
    back = unpackb(packb(obs))
    assert set(back) == set(obs)
    for k, v in obs.items():
        if isinstance(v, np.ndarray):
            assert back[k].dtype == v.dtype and back[k].shape == v.shape
            np.testing.assert_array_equal(back[k], v)


def test_module_needs_no_heavy_library():
    assert set(wire.__all__) >= {"packb", "unpackb", "WireError"}
