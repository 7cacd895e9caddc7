"""Disk-swap host buffers under concurrency: two forced interleavings and a threaded stress test.

Every host buffer must be owned by exactly one of: an LRU entry, the active adapter, the spare
pool, or a read in flight. The two deterministic tests force the interleavings that broke that
rule (issue 7); the stress test drives random ``activate`` / ``prefetch`` / ``infer`` /
``infer_batch`` calls from several threads and compares every output with the expert's own.
"""

from __future__ import annotations

import copy
import random
import threading
import time

import pytest
import torch

from moira.serving import disk_swap, make_regime
from moira.testing.serving import AdapterSpec, TinyMLP, peft_reference, write_random_adapters

ATOL = 1e-5
# Long enough for a loaded CI machine, short enough that a lost wake-up fails fast.
WAIT_S = 20


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    backbone = TinyMLP()
    # "x" is the largest file, so a buffer it frees is the one spare kept and reused by later misses.
    names = ["x", "a", "b", "d", "e", "f", "y", "z"]
    specs = [AdapterSpec(r=8 if n == "x" else 2, seed=i) for i, n in enumerate(names)]
    adapters = write_random_adapters(backbone, tmp_path_factory.mktemp("races"), specs, names)
    x = torch.randn(4, 12, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        refs = {k: peft_reference(backbone, p)(x) for k, p in adapters.items()}
    return backbone, adapters, x, refs


class _Gate:
    """Holds the prefetch thread right after its read, before it files the bytes (and evicts).

    Patches the ``read_packed`` the disk-swap module calls; reads on the test's own thread pass
    straight through.
    """

    def __init__(self, monkeypatch):
        self.paused = threading.Event()
        self.release = threading.Event()
        self._main = threading.current_thread()
        real = disk_swap.read_packed

        def gated(*args, **kwargs):
            buf = real(*args, **kwargs)
            if threading.current_thread() is not self._main:
                self.paused.set()
                assert self.release.wait(WAIT_S), "the test never released the prefetch thread"
            return buf

        monkeypatch.setattr(disk_swap, "read_packed", gated)


class _HookedLock:
    """Wraps the regime's buffer lock: the test thread's ``n``-th acquisition while armed runs
    ``hook`` first. With ``n=2`` that is the moment an activation has looked its expert up (first
    acquisition) and is about to file it as active (second)."""

    def __init__(self, lock, n: int, hook):
        self._lock, self._n, self._hook = lock, n, hook
        self._main = threading.current_thread()
        self._count = 0
        self.armed = False
        self.fired = False

    def _before(self) -> None:
        if self.armed and threading.current_thread() is self._main:
            self._count += 1
            if self._count == self._n:
                self.fired = True
                self._hook()

    def acquire(self, *args, **kwargs):
        self._before()
        return self._lock.acquire(*args, **kwargs)

    def release(self):
        return self._lock.release()

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc):
        self.release()
        return False


def _check(regime, x, refs, eid):
    torch.testing.assert_close(regime.infer(x, eid), refs[eid], atol=ATOL, rtol=0, msg=f"expert {eid!r} served wrongly")


@pytest.mark.timeout(60)
def test_prefetch_evicting_during_an_lru_hit_never_recycles_that_buffer(setup, monkeypatch):
    """Pause the prefetch thread at its eviction and let it run while an LRU hit is being installed.

    Old bug: the hit's buffer was evicted into the spares by the prefetch thread before the
    activation filed it as active, so it sat in the LRU and in the spares; a later miss read another
    adapter into it and the next LRU hit served that adapter's weights.
    """
    backbone, adapters, x, refs = setup
    regime = make_regime("disk-swap", copy.deepcopy(backbone), adapters, lru_size=3)
    for eid in ("x", "a", "b"):
        _check(regime, x, refs, eid)
    gate = _Gate(monkeypatch)
    futures = [regime.prefetch(eid) for eid in ("d", "e", "f")]
    assert gate.paused.wait(WAIT_S), "the prefetch thread never started reading"

    def let_prefetches_finish() -> None:
        gate.release.set()
        for fut in futures:
            fut.result(timeout=WAIT_S)

    hooked = _HookedLock(regime._cache_lock, 2, let_prefetches_finish)
    regime._cache_lock = hooked
    hooked.armed = True
    regime.activate("x")  # an LRU hit; the three prefetches file (and evict) mid-activation
    hooked.armed = False
    assert hooked.fired, "the interleaving was not forced (the activation took the lock fewer times)"
    for eid in ("x", "y", "z", "x", "d", "e", "f", "x"):
        _check(regime, x, refs, eid)
    regime.close()


@pytest.mark.timeout(60)
def test_prefetch_after_its_entry_was_evicted_reads_again(setup):
    """Old bug: a finished prefetch future was only forgotten on activation, so after its LRU entry
    was evicted ``prefetch`` returned the old done future and read nothing."""
    backbone, adapters, x, refs = setup
    regime = make_regime("disk-swap", copy.deepcopy(backbone), adapters, lru_size=2)
    regime.activate("a")
    regime.prefetch("d").result(timeout=WAIT_S)
    regime.activate("b")
    regime.activate("e")  # d is evicted by now, whatever the eviction order
    regime.prefetch("d").result(timeout=WAIT_S)
    s = regime.stats()
    assert s.extra["prefetches"] == 2, "the second prefetch read nothing"
    regime.activate("d")
    after = regime.stats()
    assert after.extra["lru_hits"] == s.extra["lru_hits"] + 1
    assert after.extra["lru_misses"] == s.extra["lru_misses"]
    _check(regime, x, refs, "d")
    regime.close()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("lru_size", [1, 2, 3])
def test_threaded_stress_every_output_is_the_experts_own(setup, lru_size):
    """Several threads, random activate / prefetch / infer / infer_batch on a small LRU: zero mismatches."""
    backbone, adapters, x, refs = setup
    regime = make_regime("disk-swap", copy.deepcopy(backbone), adapters, lru_size=lru_size)
    ids = list(adapters)
    mismatches: list[str] = []
    errors: list[BaseException] = []
    start = threading.Barrier(4)

    def worker(seed: int) -> None:
        rng = random.Random(seed)
        try:
            start.wait(WAIT_S)
            for _ in range(120):
                eid = rng.choice(ids)
                op = rng.random()
                if op < 0.3:
                    fut = regime.prefetch(eid)
                    if rng.random() < 0.3:
                        fut.result(timeout=WAIT_S)
                    continue
                if op < 0.6:
                    got, want = regime.infer(x, eid), refs[eid]
                elif op < 0.8:
                    got, want = regime.activate(eid)(x), refs[eid]
                else:
                    batch = [rng.choice(ids) for _ in range(x.shape[0])]
                    got = regime.infer_batch(x, batch)
                    want = torch.stack([refs[e][i] for i, e in enumerate(batch)])
                    eid = ",".join(batch)
                if not torch.allclose(got, want, atol=ATOL, rtol=0):
                    mismatches.append(eid)
        except BaseException as err:  # surfaced below: a thread's exception must fail the test
            errors.append(err)

    threads = [threading.Thread(target=worker, args=(s,), daemon=True) for s in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT_S * 5)
    assert not any(t.is_alive() for t in threads), "a worker is stuck (deadlock?)"
    assert not errors, errors[0]
    assert not mismatches, f"{len(mismatches)} outputs came from the wrong adapter: {mismatches[:5]}"
    # Memory stays bounded: at most lru_size adapters plus one in flight and one spare.
    biggest = max(lay.file_bytes for lay in regime.layouts.values() if lay is not None)
    assert regime.stats().extra["host_buffer_bytes"] <= (lru_size + 2) * biggest
    regime.close()


@pytest.mark.timeout(60)
def test_a_prefetch_reading_while_its_expert_is_removed_files_nothing(setup, monkeypatch):
    """A removal waits for a read of its expert in flight, and its bytes go with it: when the id comes
    back with other weights of the same layout, those are served, not the stale bytes (which would
    pass the header check)."""
    backbone, adapters, x, refs = setup
    regime = make_regime("disk-swap", copy.deepcopy(backbone), adapters, lru_size=3)
    _check(regime, x, refs, "a")
    gate = _Gate(monkeypatch)
    fut = regime.prefetch("d")
    assert gate.paused.wait(WAIT_S), "the prefetch thread never started reading"
    remover = threading.Thread(target=regime.remove_expert, args=("d",))
    remover.start()  # waits for the read in flight
    time.sleep(0.1)
    gate.release.set()
    remover.join(WAIT_S)
    fut.result(timeout=WAIT_S)
    assert "d" not in regime._buffers.lru and "d" not in regime.expert_ids
    with pytest.raises(Exception, match="unknown expert"):
        regime.prefetch("d")
    regime.add_expert("d", adapters["e"])  # the id back, with other weights of the same layout
    torch.testing.assert_close(regime.infer(x, "d"), refs["e"], atol=ATOL, rtol=0)
    regime.close()


@pytest.mark.timeout(60)
def test_a_prefetch_that_checked_its_expert_just_before_the_removal_reads_nothing(setup):
    """The reviewer's interleaving: prefetch looks its expert up (without the regime lock), the
    expert is removed completely, then the prefetch registers its read: it used to read the removed
    layout and file its bytes, which a re-registration of the id with other weights then served."""
    backbone, adapters, x, refs = setup
    regime = make_regime("disk-swap", copy.deepcopy(backbone), adapters, lru_size=3)
    _check(regime, x, refs, "a")

    def remove_meanwhile() -> None:
        t = threading.Thread(target=regime.remove_expert, args=("d",))
        t.start()
        t.join(WAIT_S)

    hooked = _HookedLock(regime._cache_lock, 1, remove_meanwhile)
    regime._cache_lock = hooked
    hooked.armed = True
    try:
        with pytest.raises(Exception, match="unknown expert"):
            regime.prefetch("d")  # the removal runs between its check and its read's registration
    finally:
        hooked.armed = False
        regime._cache_lock = hooked._lock
    assert hooked.fired and "d" not in regime._buffers.lru and not regime._buffers.reads
    regime.add_expert("d", adapters["e"])
    torch.testing.assert_close(regime.infer(x, "d"), refs["e"], atol=ATOL, rtol=0)
    regime.close()
