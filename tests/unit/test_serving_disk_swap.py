"""Disk-swap specifics: the host LRU's bound and order, prefetch, and buffer reuse."""

from __future__ import annotations

import copy

import pytest
import torch

from moira.errors import InputError
from moira.serving import make_regime
from moira.testing.serving import AdapterSpec, TinyMLP, peft_reference, write_random_adapters

ATOL = 1e-5


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    backbone = TinyMLP()
    names = ["a", "b", "c", "d", "e"]
    adapters = write_random_adapters(
        backbone, tmp_path_factory.mktemp("swap"), [AdapterSpec(r=2 + i, seed=i) for i in range(5)], names
    )
    x = torch.randn(3, 12, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        refs = {k: peft_reference(backbone, p)(x) for k, p in adapters.items()}
    return backbone, adapters, x, refs


def test_lru_is_bounded_and_least_recently_used_goes(setup):
    backbone, adapters, x, refs = setup
    regime = make_regime("disk-swap", copy.deepcopy(backbone), adapters, lru_size=2)
    for eid in ["a", "b", "a"]:  # a miss, b miss, a hit
        torch.testing.assert_close(regime.infer(x, eid), refs[eid], atol=ATOL, rtol=0)
    s = regime.stats()
    assert (s.extra["lru_hits"], s.extra["lru_misses"]) == (1, 2)
    regime.activate("c")  # evicts b (least recently used), keeps a
    regime.activate("a")  # hit
    regime.activate("b")  # miss: it was evicted
    s = regime.stats()
    assert (s.extra["lru_hits"], s.extra["lru_misses"]) == (2, 4)
    for eid in ["d", "e", "c", "a", "b"]:
        regime.activate(eid)
        assert regime.stats().adapters_held <= 2
    # host memory stays bounded: LRU entries plus at most one reusable spare buffer
    biggest = max(lay.file_bytes for lay in regime.layouts.values())
    assert regime.stats().extra["host_buffer_bytes"] <= 3 * biggest
    torch.testing.assert_close(regime.infer(x, "e"), refs["e"], atol=ATOL, rtol=0)


def test_no_lru_reads_every_time(setup):
    backbone, adapters, x, refs = setup
    regime = make_regime("disk-swap", copy.deepcopy(backbone), adapters, lru_size=0)
    for eid in ["a", "b", "a", "b", "c"]:
        torch.testing.assert_close(regime.infer(x, eid), refs[eid], atol=ATOL, rtol=0)
    s = regime.stats()
    assert s.extra["lru_misses"] == 5 and s.extra["lru_hits"] == 0 and s.adapters_held == 1
    with pytest.raises(InputError, match="lru_size >= 1"):
        regime.prefetch("d")


def test_prefetch_fills_the_lru(setup):
    backbone, adapters, x, refs = setup
    regime = make_regime("disk-swap", copy.deepcopy(backbone), adapters, lru_size=2)
    regime.activate("a")
    regime.prefetch("d").result(timeout=10)
    regime.prefetch("d").result(timeout=10)  # already there: nothing read again
    torch.testing.assert_close(regime.infer(x, "a"), refs["a"], atol=ATOL, rtol=0)  # a still serves
    regime.activate("d")
    s = regime.stats()
    assert s.extra["prefetches"] == 1 and s.extra["lru_hits"] == 1 and s.extra["lru_misses"] == 1
    torch.testing.assert_close(regime.infer(x, "d"), refs["d"], atol=ATOL, rtol=0)
    regime.prefetch("e")  # activate waits for a prefetch still in flight
    torch.testing.assert_close(regime.infer(x, "e"), refs["e"], atol=ATOL, rtol=0)
    regime.close()


@pytest.mark.parametrize("bad", [-1])
def test_bad_options(setup, bad):
    backbone, adapters, *_ = setup
    with pytest.raises(InputError, match="lru_size must be >= 0, got -1"):
        make_regime("disk-swap", copy.deepcopy(backbone), adapters, lru_size=bad)
    with pytest.raises(InputError, match="verify must be"):
        make_regime("disk-swap", copy.deepcopy(backbone), adapters, verify="md5")


def test_cuda_request_without_cuda_is_refused(setup):
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    backbone, adapters, *_ = setup
    with pytest.raises(InputError, match="CUDA is not available"):
        make_regime("multi-lora", copy.deepcopy(backbone), adapters, device="cuda")


def test_resizing_the_lru_takes_effect(setup):
    """``moira bench serving`` builds the regime with ``lru_size=0`` and then sets ``lru_size = 2``
    to time LRU hits. Old bug: the setter changed a copy on the regime the buffers never saw, so
    every "hit" it timed read the file (0 hits reported, the figure ~ a raw read on SmolLM2)."""
    backbone, adapters, x, refs = setup
    regime = make_regime("disk-swap", copy.deepcopy(backbone), adapters, lru_size=0)
    regime.activate("a")
    regime.activate("b")
    regime.lru_size = 2
    for eid in ["a", "b", "a", "b"]:
        torch.testing.assert_close(regime.infer(x, eid), refs[eid], atol=ATOL, rtol=0)
    s = regime.stats()
    assert s.extra["lru_size"] == 2
    assert s.extra["lru_hits"] == 3 and s.extra["lru_misses"] == 3  # a, b, a from disk; then b, a, b hit
    regime.lru_size = 1  # shrinking evicts at once: only the active expert's bytes stay
    assert regime.stats().adapters_held == 1
    torch.testing.assert_close(regime.infer(x, "a"), refs["a"], atol=ATOL, rtol=0)
    assert regime.stats().extra["lru_misses"] == 4
    with pytest.raises(InputError, match="lru_size must be >= 0"):
        regime.lru_size = -1
    regime.close()


def test_an_lru_entry_whose_header_is_not_its_files_is_read_again(setup):
    backbone, adapters, x, refs = setup
    regime = make_regime("disk-swap", copy.deepcopy(backbone), adapters, lru_size=3)
    regime.activate("a")
    regime.activate("b")  # a's bytes are now an LRU entry
    regime._buffers.lru["a"][8:16] = 0  # its header overwritten
    torch.testing.assert_close(regime.infer(x, "a"), refs["a"], atol=ATOL, rtol=0)
    s = regime.stats().extra
    assert (s["lru_rejected"], s["lru_hits"], s["lru_misses"]) == (1, 0, 3)
    regime.close()
