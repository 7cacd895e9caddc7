"""Dynamic batching: one worker thread owns every engine call and serves concurrent requests together.

Robots on different connections send observations independently. Each request is queued with its
episode id; the worker takes the first one and keeps collecting until either

* the batch holds one request per connected client that can send one (``expected()``; the clients
  already waiting need not wait for more: one robot alone is served at once), or ``max_batch``, or
* ``window_ms`` have passed since the first request arrived,

then serves the whole batch with **one** ``engine.infer`` call, whatever the episodes' experts (the
engine makes that one ``infer_batch`` of the backend). A second request of an episode already in the
batch waits for the next batch (an episode has one chunk at a time).

Everything else that touches the engine (starting, ending, routing, reaping) is queued as a call
and run by the same worker between batches, so torch never runs on the asyncio loop and the
engine's lock is never contended.

**Isolation.** When a batch fails, its requests are retried per expert (so an adapter file that went
bad fails only its own expert's requests), and a failing expert group of several requests is retried
one request at a time (so one bad observation fails only its own request).
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from moira.errors import AdapterError, BackendError
from moira.types import OBS_PROMPT

__all__ = ["BatchStats", "Batcher"]


class _LoopSlot:
    """An asyncio future resolved by the worker: the results of one batch reach each event loop in one
    ``call_soon_threadsafe`` (one wake-up of the loop per batch, not one per robot)."""

    __slots__ = ("future", "loop", "outbox")

    def __init__(self, loop: asyncio.AbstractEventLoop, outbox: dict):
        self.loop, self.outbox = loop, outbox
        self.future: asyncio.Future = loop.create_future()

    def set_running_or_notify_cancel(self) -> bool:
        return not self.future.cancelled()

    def set_result(self, value: Any) -> None:
        self.outbox.setdefault(self.loop, []).append((self.future, value, None))

    def set_exception(self, err: BaseException) -> None:
        self.outbox.setdefault(self.loop, []).append((self.future, None, err))


def _settle(items: list[tuple[asyncio.Future, Any, BaseException | None]]) -> None:
    for fut, value, err in items:
        if fut.done():  # cancelled meanwhile (the client went away)
            continue
        if err is not None:
            fut.set_exception(err)
        else:
            fut.set_result(value)


Slot = concurrent.futures.Future | _LoopSlot


@dataclass
class _Infer:
    episode_id: str
    obs: Mapping[str, Any]
    future: Slot
    t_submit: float = field(default_factory=time.perf_counter)


@dataclass
class _Call:
    fn: Callable[[], Any]
    future: Slot


@dataclass
class BatchStats:
    """Counters of the batches the worker formed (read them from any thread)."""

    batches: int = 0
    requests: int = 0
    retried_batches: int = 0
    max_size: int = 0

    @property
    def mean_size(self) -> float:
        return self.requests / self.batches if self.batches else 0.0


class Batcher:
    """The engine's one worker thread.

    Args:
        engine: an ``Engine``.
        max_batch: at most this many episodes per batch.
        window_ms: how long the first request of a batch may wait for others.
        expected: how many requests could arrive for this batch (e.g. the open websocket
            connections); the worker stops waiting once that many are in. None: always wait the window.
        on_batch: called in the worker after each successful ``engine.infer`` with the results by
            episode id and the batch size (metrics).
        stats: counters to add to (shared by successive workers of one server).
        checked: every observation submitted was already checked with the engine backend's
            ``check_observation`` (the server checks each one as it arrives); the engine skips it.
    """

    def __init__(
        self, engine: Any, max_batch: int = 64, window_ms: float = 5.0,
        expected: Callable[[], int] | None = None,
        on_batch: Callable[[Mapping[str, Any], int], None] | None = None,
        stats: BatchStats | None = None, checked: bool = False,
    ):
        if max_batch < 1:
            raise ValueError(f"max_batch must be at least 1, got {max_batch}")
        if window_ms < 0:
            raise ValueError(f"window_ms must be at least 0, got {window_ms}")
        self.engine, self.max_batch, self.window_s = engine, int(max_batch), window_ms / 1e3
        self.expected = expected
        self.on_batch = on_batch
        self.stats = stats if stats is not None else BatchStats()
        self.checked = checked
        # Submitters append under the condition's lock and wake the worker only when it has something
        # to do: the first request of a batch, a full batch, a call, or shutdown. Waking it for every
        # request would hand the GIL back and forth once per robot.
        self._cv = threading.Condition()
        self._pending: collections.deque[_Infer | _Call] = collections.deque()
        # Results for asyncio callers, per event loop, sent after each batch (worker thread only).
        self._outbox: dict[asyncio.AbstractEventLoop, list] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="moira-batcher", daemon=True)
        self._thread.start()

    # -- submitting (any thread) -----------------------------------------------------------------------
    def _put(self, item: _Infer | _Call) -> bool:
        with self._cv:
            if self._stop.is_set():
                return False
            self._pending.append(item)
            n = len(self._pending)
            if n == 1 or isinstance(item, _Call) or n >= self._target():
                self._cv.notify()
        return True

    def infer(self, episode_id: str, obs: Mapping[str, Any]) -> concurrent.futures.Future:
        """Queue one observation; the future resolves to the episode's ``StepResult`` (or its error)."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        if not self._put(_Infer(episode_id, obs, fut)):
            fut.set_exception(BackendError("the server is shutting down"))
        return fut

    def call(self, fn: Callable[[], Any]) -> concurrent.futures.Future:
        """Run ``fn()`` in the worker (between batches); the future resolves to its result."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        if not self._put(_Call(fn, fut)):
            fut.set_exception(BackendError("the server is shutting down"))
        return fut

    def infer_async(self, episode_id: str, obs: Mapping[str, Any]) -> asyncio.Future:
        """``infer`` for a coroutine: an asyncio future of the running loop."""
        slot = _LoopSlot(asyncio.get_running_loop(), self._outbox)
        if not self._put(_Infer(episode_id, obs, slot)):
            slot.future.set_exception(BackendError("the server is shutting down"))
        return slot.future

    def call_async(self, fn: Callable[[], Any]) -> asyncio.Future:
        """``call`` for a coroutine: an asyncio future of the running loop."""
        slot = _LoopSlot(asyncio.get_running_loop(), self._outbox)
        if not self._put(_Call(fn, slot)):
            slot.future.set_exception(BackendError("the server is shutting down"))
        return slot.future

    def poke(self) -> None:
        """``expected()`` changed (a client came or went): let a waiting batch re-check its target."""
        with self._cv:
            self._cv.notify()

    @property
    def closed(self) -> bool:
        return self._stop.is_set()

    def close(self, timeout: float = 5.0) -> None:
        """Stop the worker after the work already queued."""
        with self._cv:
            self._stop.set()
            self._cv.notify_all()
        self._thread.join(timeout)

    # -- the worker --------------------------------------------------------------------------------
    def _target(self) -> int:
        if self.expected is None:
            return self.max_batch
        return max(1, min(self.max_batch, int(self.expected())))

    def _take(self) -> tuple[dict[str, _Infer] | None, _Call | None]:
        """The next call, or the next batch once it is full or its window is over (lock held)."""
        first = self._pending[0]
        if isinstance(first, _Call):
            return None, self._pending.popleft()
        deadline = first.t_submit + self.window_s
        # Stop waiting once every client that can send has sent (one robot: at once).
        while len(self._pending) < self._target() and not self._stop.is_set():
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            self._cv.wait(left)
        batch: dict[str, _Infer] = {}
        later: list[_Infer | _Call] = []
        while self._pending and len(batch) < self.max_batch:
            item = self._pending.popleft()
            if isinstance(item, _Call) or item.episode_id in batch:
                later.append(item)  # a call runs after this batch; an episode's second request, in the next
            else:
                batch[item.episode_id] = item
        self._pending.extendleft(reversed(later))
        return batch, None

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._pending and not self._stop.is_set():
                    self._cv.wait()
                if not self._pending:
                    return  # stopped, and nothing is left
                batch, call = self._take()
            if call is not None:
                self._run_call(call)
            elif batch:
                self._serve(batch)
            self._flush()

    def _flush(self) -> None:
        while self._outbox:
            loop, items = self._outbox.popitem()
            try:
                loop.call_soon_threadsafe(_settle, items)
            except RuntimeError:  # that loop is closed: nobody is waiting any more
                pass

    @staticmethod
    def _run_call(item: _Call) -> None:
        if not item.future.set_running_or_notify_cancel():
            return
        try:
            item.future.set_result(item.fn())
        except BaseException as err:  # noqa: BLE001 - delivered to the caller
            item.future.set_exception(err)

    def _serve(self, batch: dict[str, _Infer]) -> None:
        # A request whose caller went away (a disconnected client) is dropped before serving.
        live = {e: r for e, r in batch.items() if r.future.set_running_or_notify_cancel()}
        if not live:
            return
        try:
            results = self.engine.infer({e: r.obs for e, r in live.items()}, checked=self.checked)
        except Exception as err:  # noqa: BLE001 - isolated below
            self.stats.retried_batches += 1
            self._isolate(live, err)
            return
        self._deliver(live, results)

    def _deliver(self, reqs: Mapping[str, _Infer], results: Mapping[str, Any]) -> None:
        n = len(reqs)
        self.stats.batches += 1
        self.stats.requests += n
        self.stats.max_size = max(self.stats.max_size, n)
        if self.on_batch is not None:
            try:
                self.on_batch(results, n)
            except Exception:  # noqa: BLE001 - metrics never fail a request
                pass
        for e, r in reqs.items():
            r.future.set_result(results[e])

    def _isolate(self, reqs: dict[str, _Infer], err: Exception) -> None:
        """Serve a failed batch again per expert, then per request, so only the culprits fail."""
        if len(reqs) == 1:
            next(iter(reqs.values())).future.set_exception(err)
            return
        groups: dict[str, dict[str, _Infer]] = {}
        for e, r in reqs.items():
            try:
                d = self.engine.decision(e)
            except Exception:  # noqa: BLE001 - not live yet (its start failed): a group of its own
                key = f"\0{e}"
            else:
                # A request whose prompt changes is re-routed by this call, maybe to another expert
                # (one whose adapter is bad): grouped under its old expert, that expert's failure would
                # fail the robots still on the old one. Such a request is a group of its own.
                prompt = r.obs.get(OBS_PROMPT) if isinstance(r.obs, Mapping) else None
                same = prompt is None or (isinstance(prompt, str) and prompt.strip() == d.instruction)
                key = d.expert_id if same else f"\0{e}"
            groups.setdefault(key, {})[e] = r
        for group in groups.values():
            try:
                results = self.engine.infer({e: r.obs for e, r in group.items()}, checked=self.checked)
            except AdapterError as gerr:  # the expert's adapter is bad: its requests fail, no others
                for r in group.values():
                    r.future.set_exception(gerr)
                continue
            except Exception as gerr:  # noqa: BLE001
                if len(group) == 1:
                    next(iter(group.values())).future.set_exception(gerr)
                    continue
                for e, r in group.items():
                    try:
                        one = self.engine.infer({e: r.obs}, checked=self.checked)
                    except Exception as rerr:  # noqa: BLE001
                        r.future.set_exception(rerr)
                    else:
                        self._deliver({e: r}, one)
                continue
            self._deliver(group, results)
