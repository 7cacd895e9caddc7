"""Continuous batching over lanes: what the server's robots wait for, and what they never wait for.

Every request is one episode's observation. Three kinds of worker thread serve them:

* the **router**: requests that start an episode or change its prompt are routed here, in one
  ``engine.decide`` call over whatever is queued (the route cache answers repeats), and the
  backend computes its text features for the new instructions (``engine.warm``) before they join
  their lane; a robot's new prompt never holds up the robots already running;
* one **lane** worker per ``ExpertBackend`` lane (the pool's backbone; each LeRobot backbone; each
  remote expert): it serves whatever jobs of its lane are queued the moment it is free, in one
  ``engine.run`` (one mixed-expert ``infer_batch``), then takes what arrived meanwhile as the next
  batch. Nothing waits for robots that have not sent (an idle connection costs nothing); a batch
  window is an opt-in (``window_ms``, default 0). A slow or hung lane (a remote expert at its
  deadline) delays only its own robots;
* the **control** worker runs the rest in order (ending episodes, reaping, records).

An episode has one request in flight: a second one waits behind it (its prompt may re-route the
episode only once the first is served). This is Triton's dynamic batcher with no queue delay and
vLLM's iteration-level scheduling, applied per lane: requests join at the next forward pass.

**Isolation.** A lane batch whose backend reports failed rows (``BatchRowErrors``: a remote session
timed out, a chunk of the wrong shape) delivers the good rows and fails only the bad ones, without
sending anything twice. Any other failure of a batch of several is served again per expert (an
adapter file that went bad fails only its own expert's requests), then per request (one bad
observation fails only its own).
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import threading
import time
from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass, field
from typing import Any

from moira.engine.backends import BatchRowErrors
from moira.errors import AbstentionError, AdapterError, BackendError

__all__ = ["BatchStats", "Scheduler", "Worker"]

_local = threading.local()  # each worker thread's results for asyncio callers, sent after each batch


class _LoopSlot:
    """An asyncio future resolved from a worker: a worker's results for one event loop reach it in
    one ``call_soon_threadsafe`` per batch (one wake-up of the loop per batch, not one per robot)."""

    __slots__ = ("future", "loop")

    def __init__(self, loop: asyncio.AbstractEventLoop):
        self.loop = loop
        self.future: asyncio.Future = loop.create_future()

    def set_running_or_notify_cancel(self) -> bool:
        return not self.future.cancelled()

    def _send(self, value: Any, err: BaseException | None) -> None:
        outbox = getattr(_local, "outbox", None)
        if outbox is None:  # not on a worker (a request refused at submission): at once
            try:
                self.loop.call_soon_threadsafe(_settle, [(self.future, value, err)])
            except RuntimeError:  # that loop is closed: nobody is waiting any more
                pass
        else:
            outbox.setdefault(self.loop, []).append((self.future, value, err))

    def set_result(self, value: Any) -> None:
        self._send(value, None)

    def set_exception(self, err: BaseException) -> None:
        self._send(None, err)


def _settle(items: list[tuple[asyncio.Future, Any, BaseException | None]]) -> None:
    for fut, value, err in items:
        if fut.done():  # cancelled meanwhile (the client went away)
            continue
        if err is not None:
            fut.set_exception(err)
        else:
            fut.set_result(value)


Slot = concurrent.futures.Future | _LoopSlot


def _resolve(fut: Slot, value: Any = None, err: BaseException | None = None) -> None:
    """Answer ``fut`` unless its caller already gave up on it (cancelled)."""
    try:
        if err is not None:
            fut.set_exception(err)
        else:
            fut.set_result(value)
    except concurrent.futures.InvalidStateError:
        pass


@dataclass
class _Request:
    episode_id: str
    obs: Mapping[str, Any]
    future: Slot
    t_submit: float = field(default_factory=time.perf_counter)
    # A live episode this one takes the place of as it begins (``Engine.plan``'s ``replaces``).
    replaces: str | None = None


@dataclass
class _Routing:
    """A text for the router: an episode's request, a ``route`` call, or a ``start`` call."""

    kind: str  # "request" | "route" | "start"
    text: str
    future: Slot
    request: _Request | None = None
    episode_id: str | None = None
    meta: Mapping[str, Any] | None = None


@dataclass
class BatchStats:
    """Counters of the lane batches the workers served (read them from any thread)."""

    batches: int = 0
    requests: int = 0
    retried_batches: int = 0
    max_size: int = 0
    routed: int = 0
    routing_batches: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def mean_size(self) -> float:
        return self.requests / self.batches if self.batches else 0.0

    def add(self, n: int) -> None:
        with self._lock:
            self.batches += 1
            self.requests += n
            self.max_size = max(self.max_size, n)


class Worker:
    """One thread serving a queue: each turn takes what is queued (up to ``max_batch``) and serves it
    (continuous batching; the server's lanes, and a Ray replica's mixed-expert batches).

    Args:
        name: the thread's name.
        serve: called in the thread with each batch.
        max_batch: at most this many items per batch.
        window_s: after the first item of a batch, wait this long for more (0: serve at once).
    """

    def __init__(self, name: str, serve: Callable[[list[Any]], None], max_batch: int, window_s: float = 0.0):
        self.serve, self.max_batch, self.window_s = serve, max_batch, window_s
        self._cv = threading.Condition()
        self._items: collections.deque[tuple[float, Any]] = collections.deque()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, item: Any) -> bool:
        with self._cv:
            if self._stop:
                return False
            self._items.append((time.perf_counter(), item))
            if len(self._items) == 1 or len(self._items) >= self.max_batch:
                self._cv.notify()
        return True

    def _take(self) -> list[Any] | None:
        with self._cv:
            while not self._items and not self._stop:
                self._cv.wait()
            if not self._items:
                return None  # stopped, and nothing is left
            if self.window_s > 0:
                deadline = self._items[0][0] + self.window_s
                while len(self._items) < self.max_batch and not self._stop:
                    left = deadline - time.perf_counter()
                    if left <= 0:
                        break
                    self._cv.wait(left)
            n = min(len(self._items), self.max_batch)
            return [self._items.popleft()[1] for _ in range(n)]

    def _run(self) -> None:
        _local.outbox = {}
        while True:
            batch = self._take()
            if batch is None:
                return
            try:
                self.serve(batch)
            finally:
                _flush()

    def close(self, timeout: float) -> list[Any]:
        """Stop after what is queued; the items left if the thread did not finish in time."""
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._thread.join(timeout)
        with self._cv:
            left = [item for _, item in self._items]
            self._items.clear()
        return left


def _flush() -> None:
    outbox = _local.outbox
    while outbox:
        loop, items = outbox.popitem()
        try:
            loop.call_soon_threadsafe(_settle, items)
        except RuntimeError:  # that loop is closed: nobody is waiting any more
            pass


class Scheduler:
    """The server's workers over one engine (see the module docstring).

    Args:
        engine: an ``Engine``.
        max_batch: at most this many episodes per lane batch (and texts per routing call).
        window_ms: how long a lane batch's first request waits for others (0: never).
        on_batch: called in a lane worker after each served batch with the results by episode id
            and the batch size (metrics).
        stats: counters to add to (shared by successive schedulers of one server).
        checked: every observation submitted was already checked with the engine backend's
            ``check_observation`` (the server checks each one as it arrives); the engine skips it.
    """

    def __init__(
        self, engine: Any, max_batch: int = 64, window_ms: float = 0.0,
        on_batch: Callable[[Mapping[str, Any], int], None] | None = None,
        stats: BatchStats | None = None, checked: bool = False,
    ):
        if max_batch < 1:
            raise ValueError(f"max_batch must be at least 1, got {max_batch}")
        if window_ms < 0:
            raise ValueError(f"window_ms must be at least 0, got {window_ms}")
        self.engine, self.max_batch, self.window_s = engine, int(max_batch), window_ms / 1e3
        self.on_batch = on_batch
        self.stats = stats if stats is not None else BatchStats()
        self.checked = checked
        self._lock = threading.Lock()
        # Episode → the requests waiting behind its one in flight (present while one is in flight).
        self._busy: dict[str, collections.deque[_Request]] = {}
        self._lanes: dict[Hashable, Worker] = {}
        self._closed = False
        self._router = Worker("moira-router", self._serve_routing, self.max_batch)
        self._control = Worker("moira-control", self._serve_calls, 1)

    # -- submitting (any thread) -----------------------------------------------------------------------
    def infer(self, episode_id: str, obs: Mapping[str, Any]) -> concurrent.futures.Future:
        """Queue one observation; the future resolves to the episode's ``StepResult`` (or its error)."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self._submit(_Request(episode_id, obs, fut))
        return fut

    def infer_async(self, episode_id: str, obs: Mapping[str, Any], replaces: str | None = None) -> asyncio.Future:
        """``infer`` for a coroutine: an asyncio future of the running loop.

        Args:
            replaces: a live episode this one takes the place of when it begins (a robot's new
                instruction), in one step with the beginning.
        """
        slot = _LoopSlot(asyncio.get_running_loop())
        self._submit(_Request(episode_id, obs, slot, replaces=replaces))
        return slot.future

    def route_async(self, text: str) -> asyncio.Future:
        """The decision for ``text`` (fallback rule applied; ``AbstentionError`` if refused), from the router worker."""
        slot = _LoopSlot(asyncio.get_running_loop())
        self._put_routing(_Routing("route", text, slot))
        return slot.future

    def start_async(self, text: str, episode_id: str, meta: Mapping[str, Any] | None = None) -> asyncio.Future:
        """Route ``text`` and begin episode ``episode_id`` with its decision (which the future resolves to)."""
        slot = _LoopSlot(asyncio.get_running_loop())
        self._put_routing(_Routing("start", text, slot, episode_id=episode_id, meta=meta))
        return slot.future

    def call(self, fn: Callable[[], Any]) -> concurrent.futures.Future:
        """Run ``fn()`` in the control worker; the future resolves to its result."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        if not self._control.put((fn, fut)):
            _resolve(fut, err=BackendError("the server is shutting down"))
        return fut

    def call_async(self, fn: Callable[[], Any]) -> asyncio.Future:
        """``call`` for a coroutine."""
        slot = _LoopSlot(asyncio.get_running_loop())
        if not self._control.put((fn, slot)):
            _resolve(slot, err=BackendError("the server is shutting down"))
        return slot.future

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self, timeout: float = 5.0) -> None:
        """Stop every worker after the work already queued; what is left fails."""
        with self._lock:
            self._closed = True
            lanes = list(self._lanes.values())
        gone = BackendError("the server is shutting down")
        for item in self._router.close(timeout):
            _resolve(item.future, err=gone)
        for lane in lanes:
            for _, req in lane.close(timeout):
                _resolve(req.future, err=gone)
        for _, fut in self._control.close(timeout):
            _resolve(fut, err=gone)
        with self._lock:
            waiting = [r for q in self._busy.values() for r in q]
            self._busy.clear()
        for req in waiting:
            _resolve(req.future, err=gone)

    # -- one episode at a time ---------------------------------------------------------------------
    def _submit(self, req: _Request) -> None:
        with self._lock:
            if self._closed:
                _resolve(req.future, err=BackendError("the server is shutting down"))
                return
            queue = self._busy.get(req.episode_id)
            if queue is not None:
                queue.append(req)  # served after the one in flight
                return
            self._busy[req.episode_id] = collections.deque()
        self._dispatch(req)

    def _release(self, episode_id: str) -> None:
        """The episode's request in flight is answered: its next one (if any) goes on."""
        with self._lock:
            queue = self._busy.get(episode_id)
            nxt = queue.popleft() if queue else None
            if nxt is None:
                self._busy.pop(episode_id, None)
        if nxt is not None:
            self._dispatch(nxt)

    def _answer(self, req: _Request, result: Any = None, err: BaseException | None = None) -> None:
        _resolve(req.future, result, err)
        self._release(req.episode_id)

    def _dispatch(self, req: _Request) -> None:
        """Send a request (its episode's only one in flight) to the router or straight to its lane."""
        try:
            text = self.engine.needs_route(req.episode_id, req.obs)
        except Exception as err:  # noqa: BLE001 - a bad prompt: this request's own error
            self._answer(req, err=err)
            return
        if text is None:
            self._queue(req, None)
            return
        # A repeated instruction (a fleet's usual episode start) is decided from the route cache here,
        # so it never waits in the router's queue behind new or long prompts being encoded.
        try:
            cached = self.engine.decide_cached(text)
        except Exception:  # noqa: BLE001 - the router worker decides it, and says what went wrong
            cached = None
        if cached is None:
            self._put_routing(_Routing("request", text, req.future, request=req))
        elif isinstance(cached, AbstentionError):
            self._answer(req, err=cached)
        else:
            self._queue(req, cached)

    def _put_routing(self, item: _Routing) -> None:
        if not self._router.put(item):
            _resolve(item.future, err=BackendError("the server is shutting down"))
            if item.request is not None:
                self._release(item.request.episode_id)

    def _queue(self, req: _Request, decision: Any) -> None:
        """Plan the request's query and queue it on its lane."""
        try:
            plan = self.engine.plan({req.episode_id: req.obs}, None if decision is None else {req.episode_id: decision},
                                    checked=self.checked,
                                    replaces={req.episode_id: req.replaces} if req.replaces else None)
        except Exception as err:  # noqa: BLE001 - the request's own error (unknown episode, busy expert, ...)
            self._answer(req, err=err)
            return
        job = plan.jobs[0]
        try:
            queued = self._lane(job.lane).put((job, req))
        except BackendError as err:
            self._answer(req, err=err)
            return
        if not queued:
            self._answer(req, err=BackendError("the server is shutting down"))

    def _lane(self, key: Hashable) -> Worker:
        with self._lock:
            if self._closed:
                raise BackendError("the server is shutting down")
            lane = self._lanes.get(key)
            if lane is None:
                lane = self._lanes[key] = Worker(f"moira-lane-{len(self._lanes)}", self._serve_lane, self.max_batch,
                                                  self.window_s)
            return lane

    # -- the workers -----------------------------------------------------------------------------------
    def _serve_routing(self, items: list[_Routing]) -> None:
        self.stats.routing_batches += 1
        self.stats.routed += len(items)
        try:
            decisions = self.engine.decide([it.text for it in items])
        except Exception as err:  # noqa: BLE001 - the router failed: every text of this call fails with it
            for it in items:
                self._route_failed(it, err)
            return
        try:
            self.engine.warm([it.text for it, d in zip(items, decisions, strict=True)
                              if not isinstance(d, AbstentionError) and it.kind != "route"])
        except Exception:  # noqa: BLE001 - warming is an optimisation: the lane computes it again if need be
            pass
        for it, d in zip(items, decisions, strict=True):
            if isinstance(d, AbstentionError):
                self._route_failed(it, d)
            elif it.kind == "request":
                assert it.request is not None
                self._queue(it.request, d)
            elif it.kind == "route":
                _resolve(it.future, d)
            else:
                try:
                    _resolve(it.future, self.engine.begin(it.episode_id, d, it.meta))
                except Exception as err:  # noqa: BLE001
                    _resolve(it.future, err=err)

    def _route_failed(self, item: _Routing, err: BaseException) -> None:
        if item.request is not None:
            self._answer(item.request, err=err)
        else:
            _resolve(item.future, err=err)

    def _serve_calls(self, items: list[tuple[Callable[[], Any], Slot]]) -> None:
        for fn, fut in items:
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                value = fn()
            except BaseException as err:  # noqa: BLE001 - delivered to the caller
                _resolve(fut, err=err)
            else:
                _resolve(fut, value)

    def _serve_lane(self, batch: list[tuple[Any, _Request]]) -> None:
        live = []
        for job, req in batch:
            if req.future.set_running_or_notify_cancel():
                live.append((job, req))
            else:  # the caller went away (a disconnected robot)
                self._release(req.episode_id)
        if live:
            self._run(live, retry=True)

    def _run(self, pairs: list[tuple[Any, _Request]], retry: bool) -> None:
        jobs = [j for j, _ in pairs]
        try:
            result = self.engine.run(jobs)
        except BatchRowErrors as err:  # some rows failed alone; the others were served once
            self._deliver(pairs, err.result, [i for i in range(len(pairs)) if i not in err.errors])
            for i, e in err.errors.items():
                self._answer(pairs[i][1], err=e)
            return
        except Exception as err:  # noqa: BLE001 - isolated below
            if not retry or len(pairs) == 1:
                for _, req in pairs:
                    self._answer(req, err=err)
                return
            self.stats.retried_batches += 1
            self._isolate(pairs)
            return
        self._deliver(pairs, result, range(len(pairs)))

    def _isolate(self, pairs: list[tuple[Any, _Request]]) -> None:
        """Serve a failed batch again per expert, then per request, so only the culprits fail."""
        groups: dict[str, list[tuple[Any, _Request]]] = {}
        for job, req in pairs:
            groups.setdefault(job.expert, []).append((job, req))
        for group in groups.values():
            jobs = [j for j, _ in group]
            try:
                result = self.engine.run(jobs)
            except AdapterError as err:  # the expert's adapter is bad: its requests fail, no others
                for _, req in group:
                    self._answer(req, err=err)
                continue
            except Exception:  # noqa: BLE001 - one request at a time
                for pair in group:
                    self._run([pair], retry=False)
                continue
            self._deliver(group, result, range(len(group)))

    def _deliver(self, pairs: list[tuple[Any, _Request]], result: Any, rows: Any) -> None:
        rows = list(rows)
        jobs = [j for j, _ in pairs]
        try:
            results = self.engine.finish(jobs, result, rows)
        except Exception as err:  # noqa: BLE001 - never leave a robot waiting
            for i in rows:
                self._answer(pairs[i][1], err=err)
            return
        self.stats.add(len(rows))
        if self.on_batch is not None and results:
            try:
                self.on_batch(results, len(pairs))
            except Exception:  # noqa: BLE001 - metrics never fail a request
                pass
        for i in rows:
            job, req = pairs[i]
            res = results.get(job.episode_id)
            if res is None:
                self._answer(req, err=BackendError(f"episode {job.episode_id!r} ended while its request was served"))
            else:
                self._answer(req, res)
