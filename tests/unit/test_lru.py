"""The bounded LRU the caches share: bounds, order, and its accounting under concurrent callers."""

from __future__ import annotations

import sys
import threading

import pytest

from moira.lru import LRU


def test_bounds_in_entries_and_in_weight_and_least_recent_first():
    lru: LRU[str, int] = LRU(3, weight=lambda v: v, max_weight=10)
    lru.put({"a": 4, "b": 4})
    lru.take(["a"])  # a is now the most recent
    lru.put({"c": 4})  # 12 > 10: the least recent (b) goes
    assert sorted(lru.take(["a", "b", "c"])) == ["a", "c"] and lru.weight == 8
    lru.put({"d": 1, "e": 1})  # 4 entries > 3: a goes
    assert sorted(lru.take(["a", "c", "d", "e"])) == ["c", "d", "e"] and lru.weight == 6
    lru.put({"c": 2})  # a replaced value re-weighs
    assert lru.weight == 4
    lru.clear()
    assert len(lru) == 0 and lru.weight == 0
    with pytest.raises(ValueError, match="at least 1"):
        LRU(0)


def test_concurrent_puts_and_takes_keep_the_bounds_and_the_weight_exact():
    """The weight is a running total updated on every put and eviction; without the lock, threads
    interleave those read-modify-writes (and ``take``'s get-then-move), losing updates or raising
    KeyError. With the switch interval at its minimum that shows within a few phases."""
    errors: list[BaseException] = []
    lru: LRU[int, int] = LRU(16, weight=lambda v: v, max_weight=200)

    def work(k: int, start: threading.Barrier) -> None:
        start.wait()
        try:
            for i in range(400):
                key = (i * 7 + k) % 40
                lru.put({key: 1 + (key % 13)})
                lru.take([(key + 1) % 40, key])
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        for _ in range(10):
            start = threading.Barrier(6)
            threads = [threading.Thread(target=work, args=(k, start)) for k in range(6)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(30)
            held = lru._items  # the test checks the private total against what is held
            assert not errors, errors[:3]
            assert lru.weight == sum(held.values()) <= 200 and len(held) <= 16
    finally:
        sys.setswitchinterval(interval)
