"""The episode engine: many live episodes, each routed and served, one mixed-expert batch per lane.

An **episode** is one task attempt of one robot. The engine keeps, per live episode, its
instruction, its ``RouteDecision``, its expert, its action chunk and its step count:

* ``start(instruction)`` routes the instruction (or takes a fixed expert, e.g. the oracle); a
  decision below the pool's threshold is flagged ``abstained`` and goes to the fallback expert where
  there is one, and is refused (``AbstentionError``) where there is none;
* an observation whose ``prompt`` differs from the episode's instruction re-routes the episode (an
  openpi client's ``reset()`` sends nothing: a new prompt is the episode boundary it gives);
* ``infer({episode: obs, ...})`` serves a fresh action chunk to every episode named, each lane's
  episodes in **one** ``backend.infer_batch`` call whatever their experts (the policy server's
  path: the client executes the chunk);
* ``step({episode: obs, ...})`` returns one action per episode and queries the experts only for the
  episodes whose chunk is used up (every ``replan_every`` actions): openpi's action-chunk broker,
  kept in this one place (the simulator's path);
* ``end(episode)`` returns the :class:`EpisodeRecord` with every decision the episode had; the
  records of ended episodes stay readable (``record(episode)``) in a bounded log.

``infer`` and ``step`` are three phases, public so a server can run each lane on its own worker:
``plan`` (routing done, episodes begun or re-routed, the queries to make: :class:`Job`), ``run``
(one lane's jobs through the backend, outside the engine's lock) and ``finish`` (the chunks
stored, the results built). ``moira.pipeline.Moira`` is the one-episode case; the server, the
Meta-World evaluation and the demo are callers of this engine. Calls are thread-safe (one lock).

With ``batch_invariant=True`` an episode's actions do not depend on who else is in its batch:
every query runs as a batch of one (and every instruction is routed alone), so one (prompt,
observation) gets bitwise the same chunk in any batch composition, at the price of the batching
speed-up.

Usage::

    engine = Engine(router, backend_for_pool(pool), replan_every=2)
    engine.start("open the drawer", episode_id="robot-1")
    engine.start("push the puck", episode_id="robot-2")
    out = engine.step({"robot-1": obs1, "robot-2": obs2})   # one batch, two experts
    out["robot-1"].action, out["robot-1"].expert, out["robot-1"].timing
    record = engine.end("robot-1")
"""

from __future__ import annotations

import dataclasses
import itertools
import sys
import threading
import time
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from moira.engine.backends import BatchRowErrors, ExpertBackend
from moira.engine.route_cache import RouteCache
from moira.errors import AbstentionError, BackendError, CapacityError, ConfigError, InputError, UnknownNameError
from moira.lru import LRU
from moira.routers.base import Router, check_instruction
from moira.types import OBS_PROMPT, RouteDecision

__all__ = ["Engine", "EpisodeRecord", "Job", "Plan", "StepResult", "fixed_decision"]

#: How many ended episodes' records the engine keeps readable, and the memory they may take.
DEFAULT_MAX_RECORDS = 10_000
DEFAULT_RECORDS_BYTES = 64 * 1024 * 1024
#: The decisions one live episode's record keeps (its first and its latest).
DEFAULT_MAX_DECISIONS = 64


def _prompt_of(obs: Any) -> Any:
    """The observation's prompt, or None (a plain dict first: an ABC check costs more than the rest)."""
    if type(obs) is dict or isinstance(obs, Mapping):
        return obs.get(OBS_PROMPT)
    return None


def _same_prompt(ep: _Episode, prompt: Any) -> bool:
    """``prompt`` is exactly the episode's (checked, stripped) instruction: nothing to check or route."""
    return isinstance(prompt, str) and prompt == ep.decision.instruction


def fixed_decision(instruction: str, expert_id: str) -> RouteDecision:
    """The decision of an episode whose expert was given (an oracle, a user's choice), not routed."""
    return RouteDecision(
        expert_id=expert_id, scores={expert_id: 1.0}, probabilities={expert_id: 1.0}, confidence=1.0,
        abstained=False, latency_ms=0.0, router="fixed", instruction=instruction, predicted_id=expert_id,
    )


@dataclass(frozen=True)
class StepResult:
    """What one episode got from one engine call."""

    episode_id: str
    # The expert that produced the actions.
    expert: str
    # (H, A) the chunk the actions come from (``infer``: a fresh one; ``step``: the current one).
    chunk: np.ndarray
    # (A,) the action to execute now (``step``); the chunk's first action for ``infer``.
    action: np.ndarray
    # Whether this call queried the expert (``infer``: always; ``step``: at re-planning points).
    queried: bool
    # Whether this call (re-)routed the episode (its first observation, or a changed prompt).
    routed: bool
    # The episode's current decision.
    decision: RouteDecision
    # Milliseconds: routing and switching caused by this call, the batch forward pass it was part of,
    # and how many episodes that batch held.
    timing: dict[str, float]

    @property
    def out_of_scope(self) -> bool:
        """The router abstained on the episode's instruction (a fallback expert is serving it)."""
        return bool(self.decision.abstained)


@dataclass
class EpisodeRecord:
    """Everything one episode did: its decisions (with the step each was made at) and its length."""

    episode_id: str
    # Every decision of the episode, in order: the first one, then one per prompt change.
    decisions: list[dict[str, Any]]
    # Actions handed out by ``step`` (or chunks served by ``infer``).
    steps: int
    # Expert queries (forward passes the episode took part in).
    queries: int
    started_s: float
    ended_s: float | None = None
    # The expert serving the episode last.
    expert: str | None = None
    # Caller-supplied labels (task, condition, ...), kept as given.
    meta: dict[str, Any] = field(default_factory=dict)
    # Decisions left out between the first and the latest ones (``Engine(max_decisions=...)``).
    decisions_dropped: int = 0

    @property
    def decision(self) -> dict[str, Any]:
        """The episode's first decision (what routing made of its instruction)."""
        return self.decisions[0]

    @property
    def live(self) -> bool:
        return self.ended_s is None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class _Episode:
    id: str
    decision: RouteDecision
    record: EpisodeRecord
    chunk: np.ndarray | None = None
    # Actions of ``chunk`` already handed out.
    pos: int = 0
    last_seen: float = 0.0
    pending_route_ms: float = 0.0
    pending_switch_ms: float = 0.0
    routed: bool = True
    # The expert must be made ready (a regime's activate, timed as the switch) before its next query.
    needs_prepare: bool = True


@dataclass
class Job:
    """One episode's query for a fresh action chunk (``Engine.plan`` makes them, ``run`` serves them)."""

    episode_id: str
    expert: str
    # Jobs of one lane may share a backend call (``ExpertBackend.lane``).
    lane: Hashable
    # The observation with the episode's instruction as its prompt.
    obs: dict[str, Any]
    # The episode the job was planned for (a job of an episode that ended meanwhile is dropped).
    episode: _Episode = field(repr=False)
    # step(): the action handed out is the chunk's first (brokered); infer(): the chunk is the answer.
    brokered: bool = False


@dataclass
class Plan:
    """What ``Engine.plan`` made of a set of requests."""

    # The queries to make, in request order.
    jobs: list[Job]
    # step(): the episodes whose current chunk still has actions, answered without a query.
    ready: dict[str, StepResult]


@dataclass
class LaneResult:
    """What ``Engine.run`` computed for one lane's jobs."""

    chunks: np.ndarray  # (B, H, A)
    infer_ms: float
    # Expert → the time making it ready took (charged to the jobs that switched to it).
    switch_ms: dict[str, float]


class Engine:
    """Live episodes over a router and an expert backend.

    Args:
        router: chooses the expert of each episode from its instruction.
        backend: runs the experts (``RegimeBackend`` for adapters on a backbone, ``PolicyBackend``).
        replan_every: ``step`` executes this many actions of each chunk before querying again
            (1: every step; None: the whole chunk).
        fallback: the expert taking abstained decisions (default: the router's pool's fallback). It
            may lie outside the router's pool (e.g. a generalist the router never chooses).
        validate: check that every expert the router can choose (and the fallback) is served.
        route_cache: keep the decisions of this many distinct instructions (``RouteCache``: a repeated
            instruction is not routed again; its decision is flagged ``"cached"``). 0: route every time.
        route_cache_bytes: the most memory the route cache may take (texts and scores).
        batch_invariant: run every query (and route every instruction) as a batch of one, so an
            episode's actions are bitwise the same whatever else its batch holds.
        max_records: how many ended episodes' records stay readable (``record``).
        records_bytes: the most memory those records may take.
        max_episodes: the most live episodes at once (None: no limit); one more is refused with
            ``CapacityError`` (a server's limit, checked atomically when an episode begins).
        max_decisions: the decisions a live episode's record keeps (its first and its latest ones:
            a client re-prompting one episode forever must not grow its record forever).

    Raises:
        ConfigError: an expert the router can choose is not served by the backend.
    """

    def __init__(
        self, router: Router, backend: ExpertBackend, replan_every: int | None = None,
        fallback: str | None = None, validate: bool = True, route_cache: int = 0,
        route_cache_bytes: int | None = None, batch_invariant: bool = False,
        max_records: int = DEFAULT_MAX_RECORDS, records_bytes: int = DEFAULT_RECORDS_BYTES,
        max_episodes: int | None = None, max_decisions: int = DEFAULT_MAX_DECISIONS,
    ):
        self.backend = backend
        self._router = router
        self.pool = router.pool
        self.fallback = fallback if fallback is not None else self.pool.fallback
        h = int(getattr(backend, "horizon", 0) or 0)
        if replan_every is not None and (replan_every < 1 or (h and replan_every > h)):
            raise InputError(f"replan_every must be in 1..{h or 'H'} (the chunk length), got {replan_every}")
        self.replan_every = replan_every
        if validate:
            served = set(backend.expert_ids)
            missing = [e for e in [*self.pool.ids, *([self.fallback] if self.fallback else [])] if e not in served]
            if missing:
                raise ConfigError(
                    f"the backend does not serve expert(s) {sorted(set(missing))} of pool {self.pool.name!r} "
                    f"(it serves {sorted(served)})"
                )
        if route_cache < 0:
            raise InputError(f"route_cache must be 0 (off) or a number of instructions, got {route_cache}")
        if max_records < 1 or records_bytes < 1:
            raise InputError(f"max_records and records_bytes must be at least 1, got {max_records} and {records_bytes}")
        if (max_episodes is not None and max_episodes < 1) or max_decisions < 2:
            raise InputError(f"max_episodes must be at least 1 (or None) and max_decisions at least 2, got "
                             f"{max_episodes} and {max_decisions}")
        self.max_episodes, self.max_decisions = max_episodes, int(max_decisions)
        opts = {} if route_cache_bytes is None else {"max_bytes": route_cache_bytes}
        self.route_cache = RouteCache(route_cache, **opts) if route_cache else None
        self.batch_invariant = bool(batch_invariant)
        self._episodes: dict[str, _Episode] = {}
        self._ended: LRU[str, EpisodeRecord] = LRU(max_records, weight=_record_bytes, max_weight=records_bytes)
        self._lock = threading.RLock()
        self._ids = itertools.count()

    # -- the router ----------------------------------------------------------------------------------
    @property
    def router(self) -> Router:
        return self._router

    @router.setter
    def router(self, router: Router) -> None:
        """Swap the router (a rebuilt pool's): cached decisions of the old one are forgotten."""
        self.swap(router)

    def swap(self, router: Router, fallback: str | None = None) -> None:
        """Route new decisions with ``router`` over its pool (a pool reloaded while serving); live
        episodes keep their decisions and experts. The route cache is emptied.

        Args:
            router: the new router (its ``pool`` becomes the engine's).
            fallback: the expert taking abstained decisions (default: the new pool's fallback).

        Raises:
            ConfigError: the backend does not serve an expert of the new pool (nothing changes).
        """
        fallback = fallback if fallback is not None else router.pool.fallback
        served = set(self.backend.expert_ids)
        missing = [e for e in [*router.pool.ids, *([fallback] if fallback else [])] if e not in served]
        if missing:
            raise ConfigError(f"the backend does not serve expert(s) {sorted(set(missing))} of pool "
                              f"{router.pool.name!r} (it serves {sorted(served)})")
        with self._lock:
            self._router, self.pool, self.fallback = router, router.pool, fallback
            if self.route_cache is not None:
                self.route_cache.clear()

    # -- episodes ----------------------------------------------------------------------------------
    @property
    def live(self) -> list[str]:
        """Ids of the live episodes."""
        with self._lock:
            return list(self._episodes)

    def experts_in_use(self) -> set[str]:
        """The experts live episodes run on (one snapshot, under the lock)."""
        with self._lock:
            return {ep.decision.expert_id for ep in self._episodes.values()}

    def decision(self, episode_id: str) -> RouteDecision:
        """The current decision of a live episode."""
        with self._lock:
            return self._get(episode_id).decision

    def record(self, episode_id: str) -> EpisodeRecord:
        """The record of a live episode (a snapshot) or of a recently ended one.

        Raises:
            UnknownNameError: no live or recorded episode has that id.
        """
        with self._lock:
            ep = self._episodes.get(episode_id)
            if ep is not None:
                return dataclasses.replace(ep.record, decisions=list(ep.record.decisions), meta=dict(ep.record.meta))
        held = self._ended.take([episode_id]).get(episode_id)
        if held is None:
            raise UnknownNameError("episode", str(episode_id), self.live)
        return held

    def decide(self, instructions: Sequence[str]) -> list[RouteDecision | AbstentionError]:
        """Each instruction's decision with the fallback rule applied, or the ``AbstentionError``
        refusing it (no fallback); nothing raised for a refusal, no episode started.

        Raises:
            InputError: an empty or non-string instruction.
        """
        texts = [check_instruction(t) for t in instructions]
        if not texts:
            return []
        if self.batch_invariant:  # each text alone: its embedding never depends on the others'
            decisions = [d for t in texts for d in self._route_texts([t])]
        else:
            decisions = self._route_texts(texts)
        return [self._resolve(d) for d in decisions]

    def decide_cached(self, instruction: str) -> RouteDecision | AbstentionError | None:
        """``decide`` for one checked instruction, answered from the route cache alone: None when the
        cache does not hold it (route it with ``decide``). Cheap: a repeated instruction need not wait
        behind new ones for the router."""
        cache = self.route_cache
        if cache is None:
            return None
        d = cache.lookup(instruction, key=_router_key(self._router))
        return None if d is None else self._resolve(d)

    def _route_texts(self, texts: list[str]) -> list[RouteDecision]:
        router, cache = self._router, self.route_cache
        if cache is None:
            return router.route_batch(texts)
        return cache.route(texts, router.route_batch, key=_router_key(router))

    def route(self, instructions: Sequence[str]) -> list[RouteDecision]:
        """The decisions episodes with these instructions would get (fallback rule applied), no episode started.

        Raises:
            AbstentionError: an instruction is abstained on and there is no fallback.
        """
        out = self.decide(instructions)
        for d in out:
            if isinstance(d, AbstentionError):
                raise d
        return out  # type: ignore[return-value]

    def start(
        self, instruction: str, episode_id: str | None = None, expert_id: str | None = None,
        meta: Mapping[str, Any] | None = None,
    ) -> RouteDecision:
        """Begin an episode (replacing a live one of the same id); returns its decision.

        Args:
            instruction: the task in words; routed unless ``expert_id`` is given.
            episode_id: the caller's id (a robot's connection, a simulator slot); default a new one,
                read back from ``live`` or from the record.
            expert_id: serve this expert without routing (an oracle, a baseline).
            meta: labels kept in the episode's record.

        Raises:
            InputError: an empty instruction.
            AbstentionError: the router abstained and there is no fallback expert.
            UnknownNameError: ``expert_id`` is not served.
        """
        return self.start_many([(instruction, episode_id, expert_id, meta)])[0]

    def start_many(
        self, specs: Sequence[tuple[str, str | None, str | None, Mapping[str, Any] | None]],
    ) -> list[RouteDecision]:
        """Begin several episodes, routing their instructions in one ``route_batch`` call.

        Args:
            specs: (instruction, episode_id, expert_id, meta) per episode, as for ``start``.
        """
        texts = [check_instruction(s[0]) for s in specs]
        for _, _, e, _ in specs:
            if e is not None and e not in self.backend.expert_ids:
                raise UnknownNameError("expert of this engine", e, self.backend.expert_ids)
        todo = [i for i, s in enumerate(specs) if s[2] is None]
        routed = self.route([texts[i] for i in todo])
        decisions: list[RouteDecision] = [fixed_decision(t, s[2]) if s[2] is not None else None  # type: ignore[misc]
                                          for t, s in zip(texts, specs, strict=True)]
        for i, d in zip(todo, routed, strict=True):
            decisions[i] = d
        return [self.begin(eid, d, meta) for (_, eid, _, meta), d in zip(specs, decisions, strict=True)]

    def begin(self, episode_id: str | None, decision: RouteDecision, meta: Mapping[str, Any] | None = None) -> RouteDecision:
        """Begin an episode with a decision already made (``decide``'s, or ``fixed_decision``);
        a live episode of the same id ends first. Returns the decision."""
        with self._lock:
            eid = episode_id if episode_id is not None else f"ep-{next(self._ids)}"
            if eid in self._episodes:
                self.end(eid)
            self._begin(eid, decision, meta)
        return decision

    def _begin(self, eid: str, d: RouteDecision, meta: Mapping[str, Any] | None, replaces: str | None = None) -> _Episode:
        """Make a live episode with decision ``d`` (lock held); ``replaces`` ends first.

        Raises:
            CapacityError: the engine holds ``max_episodes`` live episodes already.
        """
        if replaces is not None and replaces in self._episodes:
            self.end(replaces)
        if self.max_episodes is not None and eid not in self._episodes and len(self._episodes) >= self.max_episodes:
            raise CapacityError(f"the server holds its limit of {self.max_episodes} live episodes; end one "
                                f"(DELETE /v1/episodes/ID) or try again later")
        rec = EpisodeRecord(eid, [self._decision_row(d, 0)], 0, 0, started_s=time.time(),
                            expert=d.expert_id, meta=dict(meta or {}))
        self.backend.begin(eid, d.expert_id)
        ep = _Episode(eid, d, rec, last_seen=time.perf_counter(), pending_route_ms=d.latency_ms)
        self._episodes[eid] = ep
        return ep

    def end(self, episode_id: str) -> EpisodeRecord:
        """Finish a live episode and return its record (kept readable with ``record``).

        Raises:
            UnknownNameError: no live episode has that id.
        """
        with self._lock:
            ep = self._get(episode_id)
            del self._episodes[episode_id]
            ep.record.ended_s = time.time()
            ep.record.expert = ep.decision.expert_id
        try:
            self.backend.end(episode_id)
        finally:
            self._ended.put({episode_id: ep.record})
        return ep.record

    def reap(self, idle_s: float) -> list[EpisodeRecord]:
        """End every episode not served for ``idle_s`` seconds (abandoned robots); their records."""
        cutoff = time.perf_counter() - idle_s
        with self._lock:
            stale = [e for e, ep in self._episodes.items() if ep.last_seen < cutoff]
            return [self.end(e) for e in stale]

    # -- serving -------------------------------------------------------------------------------------
    def infer(self, requests: Mapping[str, Mapping[str, Any]], checked: bool = False) -> dict[str, StepResult]:
        """A fresh action chunk for every episode named, each lane's episodes in one batch.

        Args:
            requests: episode id → observation. An observation whose ``prompt`` differs from the
                episode's instruction re-routes it first; an id that is not live starts an episode
                from its observation's ``prompt``.
            checked: the caller already passed every observation through
                ``backend.check_observation`` (the server does, to refuse a bad one before it joins a
                batch); it is not checked again.
        """
        return self._serve(requests, brokered=False, checked=checked)

    def step(self, requests: Mapping[str, Mapping[str, Any]], checked: bool = False) -> dict[str, StepResult]:
        """One action per episode named; only episodes at a re-planning point query their expert,
        together in one mixed-expert batch per lane (``checked`` as for ``infer``)."""
        return self._serve(requests, brokered=True, checked=checked)

    def _serve(self, requests: Mapping[str, Mapping[str, Any]], brokered: bool, checked: bool) -> dict[str, StepResult]:
        if not requests:
            return {}
        with self._lock:  # the whole call: concurrent callers on one episode see each other's chunks
            plan = self.plan(requests, brokered=brokered, checked=checked)
            out = dict(plan.ready)
            lanes: dict[Hashable, list[Job]] = {}
            for job in plan.jobs:
                lanes.setdefault(job.lane, []).append(job)
            for jobs in lanes.values():
                try:
                    result = self.run(jobs)
                except BatchRowErrors as err:  # one caller, one answer: the first failing row's own error
                    raise next(iter(err.errors.values())) from None
                out.update(self.finish(jobs, result))
            return {e: out[e] for e in requests}

    def needs_route(self, episode_id: str, obs: Mapping[str, Any]) -> str | None:
        """The checked instruction to route when ``obs`` starts episode ``episode_id`` or changes its
        prompt; None when nothing needs routing.

        Raises:
            InputError: a prompt that is empty or not a string.
        """
        prompt = _prompt_of(obs)
        if prompt is None:
            return None
        with self._lock:
            ep = self._episodes.get(episode_id)
            if ep is not None and _same_prompt(ep, prompt):
                return None
            text = check_instruction(prompt)
            return text if ep is None or text != ep.decision.instruction else None

    def plan(self, requests: Mapping[str, Mapping[str, Any]], decisions: Mapping[str, RouteDecision] | None = None,
             brokered: bool = False, checked: bool = False, replaces: Mapping[str, str] | None = None) -> Plan:
        """Route what needs routing, begin or re-route episodes, and list the queries to make.

        Args:
            requests: episode id → observation, as for ``infer``.
            decisions: decisions already made for episodes that start or change their prompt here
                (``decide``'s); the others are routed in one call.
            brokered: ``step``'s rule (query only at re-planning points) instead of ``infer``'s.
            checked: the observations were already checked by the backend.
            replaces: new episode id → a live episode it takes the place of (a websocket robot's new
                instruction): that one ends as the new one begins, in one step, so a robot changing
                its instruction at ``max_episodes`` keeps its place.

        Raises:
            InputError: a bad observation or prompt (nothing is changed).
            UnknownNameError: an id that is not live, sent without a prompt.
            AbstentionError: a new prompt is refused (no fallback).
        """
        with self._lock:
            if not checked:
                for obs in requests.values():
                    self.backend.check_observation(obs)
            # A decision made before a swap (a pool reload) for an expert the pool no longer has is
            # routed again here, by the current router: no new episode starts on a departing expert.
            current = set(self.pool.ids) | ({self.fallback} if self.fallback else set())
            given = {e: d for e, d in (decisions or {}).items() if d.expert_id in current}
            routed = self._route_prompts({e: o for e, o in requests.items() if e not in given})
            routed.update(given)
            swaps = dict(replaces or {})
            eps = {eid: self._episode_for(eid, obs, routed.get(eid), swaps.get(eid)) for eid, obs in requests.items()}
            jobs, ready = [], {}
            now = time.perf_counter()
            for eid, ep in eps.items():
                ep.last_seen = now
                if brokered and ep.chunk is not None and ep.pos < self._replan(ep):
                    ready[eid] = self._result(ep, queried=False, brokered=True, infer_ms=0.0, batch=0)
                    continue
                expert = ep.decision.expert_id
                jobs.append(Job(eid, expert, self.backend.lane(expert), self._with_prompt(requests[eid], ep), ep, brokered))
            return Plan(jobs, ready)

    def run(self, jobs: Sequence[Job]) -> LaneResult:
        """Serve one lane's jobs through the backend (outside the engine's lock: a slow lane holds up
        no other); experts the jobs switch to are made ready first, each timed once.

        Raises:
            BatchRowErrors: some rows failed alone (its ``result`` holds the others' chunks); any
                other error of the backend's ``infer_batch`` or ``prepare`` propagates as it is.
        """
        switch: dict[str, float] = {}
        for job in jobs:
            if job.episode.needs_prepare and job.expert not in switch:
                t0 = time.perf_counter()
                self.backend.prepare(job.expert)
                switch[job.expert] = (time.perf_counter() - t0) * 1e3
        obs = [j.obs for j in jobs]
        experts = [j.expert for j in jobs]
        eids = [j.episode_id for j in jobs]
        t0 = time.perf_counter()
        try:
            if self.batch_invariant and len(jobs) > 1:
                chunks = self._one_by_one(obs, experts, eids)
            else:
                chunks = np.asarray(self.backend.infer_batch(obs, experts, eids), dtype=np.float32)
        except BatchRowErrors as err:  # the good rows' chunks stay usable (``finish`` with their rows)
            h, a = self.backend.horizon, self.backend.action_dim
            good = err.chunks if err.chunks is not None else np.zeros((len(jobs), h, a), dtype=np.float32)
            err.result = LaneResult(good, (time.perf_counter() - t0) * 1e3, switch)
            raise
        infer_ms = (time.perf_counter() - t0) * 1e3
        if chunks.ndim != 3 or chunks.shape[0] != len(jobs):
            raise BackendError(f"the backend returned chunks of shape {chunks.shape} for {len(jobs)} episodes")
        return LaneResult(chunks, infer_ms, switch)

    def _one_by_one(self, obs: list[dict[str, Any]], experts: list[str], eids: list[str]) -> np.ndarray:
        """Each row as a batch of one (same shapes, same kernels whatever the batch); a failing row fails alone."""
        rows: list[np.ndarray | None] = []
        errors: dict[int, BaseException] = {}
        for i, (o, e, eid) in enumerate(zip(obs, experts, eids, strict=True)):
            try:
                rows.append(np.asarray(self.backend.infer_batch([o], [e], [eid]), dtype=np.float32)[0])
            except Exception as err:  # noqa: BLE001 - reported with the others' chunks
                rows.append(None)
                errors[i] = err
        shape = next((r.shape for r in rows if r is not None), (self.backend.horizon, self.backend.action_dim))
        chunks = np.stack([r if r is not None else np.zeros(shape, np.float32) for r in rows])
        if errors:
            if len(rows) == 1:
                raise errors[0]
            raise BatchRowErrors(chunks, errors)
        return chunks

    def finish(self, jobs: Sequence[Job], result: LaneResult, rows: Sequence[int] | None = None) -> dict[str, StepResult]:
        """Store the chunks ``run`` computed and build each job's result; a job whose episode ended
        (or began anew) meanwhile is left out.

        Args:
            jobs: the lane's jobs, as given to ``run``.
            result: what ``run`` returned.
            rows: only these jobs (the rows that did not fail); default all.
        """
        out: dict[str, StepResult] = {}
        with self._lock:
            for i in (range(len(jobs)) if rows is None else rows):
                job = jobs[i]
                ep = job.episode
                if self._episodes.get(job.episode_id) is not ep:
                    continue
                if ep.needs_prepare:
                    ep.pending_switch_ms += result.switch_ms.get(job.expert, 0.0)
                    ep.needs_prepare = False
                ep.chunk, ep.pos = result.chunks[i], 0
                ep.record.queries += 1
                out[job.episode_id] = self._result(ep, queried=True, brokered=job.brokered, infer_ms=result.infer_ms,
                                                   batch=len(jobs))
        return out

    def _result(self, ep: _Episode, queried: bool, brokered: bool, infer_ms: float, batch: int) -> StepResult:
        """Hand out the episode's next action (lock held)."""
        assert ep.chunk is not None
        action = ep.chunk[ep.pos] if brokered else ep.chunk[0]
        if brokered:
            ep.pos += 1
        ep.record.steps += 1
        timing = {"route_ms": ep.pending_route_ms, "switch_ms": ep.pending_switch_ms,
                  "infer_ms": infer_ms if queried else 0.0, "batch_size": float(batch)}
        res = StepResult(ep.id, ep.decision.expert_id, ep.chunk, action, queried, ep.routed, ep.decision, timing)
        ep.pending_route_ms = ep.pending_switch_ms = 0.0
        ep.routed = False
        return res

    def warm(self, texts: Sequence[str]) -> None:
        """Let the backend compute what it derives from these instructions before their first query."""
        self.backend.warm(texts)

    def metadata(self) -> dict[str, Any]:
        """What a client needs to know up front (the server's first websocket frame)."""
        return {
            "pool": self.pool.name,
            "experts": self.pool.ids,
            "fallback": self.fallback,
            "router": getattr(self._router, "name", type(self._router).__name__),
            "action_horizon": int(self.backend.horizon),
            "action_dim": int(self.backend.action_dim),
            "observation": self.backend.observation_spec(),
            "replan_every": self.replan_every,
            "batch_invariant": self.batch_invariant,
        }

    # -- internals -----------------------------------------------------------------------------------
    def _get(self, episode_id: str) -> _Episode:
        try:
            return self._episodes[episode_id]
        except KeyError:
            raise UnknownNameError("live episode", str(episode_id), self._episodes) from None

    def _replan(self, ep: _Episode) -> int:
        n = ep.chunk.shape[0] if ep.chunk is not None else 1
        return min(self.replan_every or n, n)

    def _resolve(self, d: RouteDecision) -> RouteDecision | AbstentionError:
        """Apply the fallback rule to an abstained decision (the router may have done it already)."""
        if not d.abstained or "fallback" in d.flags:
            return d
        if self.fallback is None:
            return AbstentionError(
                f"no expert of pool {self.pool.name!r} fits {d.instruction!r} (best: {d.predicted_id!r}; "
                f"{d.reason or 'abstained'}) and the pool has no fallback expert; refusing it"
            )
        return dataclasses.replace(d, expert_id=self.fallback, flags=(*d.flags, "fallback"))

    def _route_prompts(self, requests: Mapping[str, Mapping[str, Any]]) -> dict[str, RouteDecision]:
        """Decisions for every episode of a batch that starts or changes its prompt, in one routing call.

        Many robots starting episodes together (a fleet reset, a server's first batch) cost one batched
        encoder pass instead of one per robot.
        """
        todo: dict[str, str] = {}
        for eid, obs in requests.items():
            text = self.needs_route(eid, obs)
            if text is not None:
                todo[eid] = text
        return dict(zip(todo, self.route(list(todo.values())), strict=True)) if todo else {}

    def _episode_for(self, eid: str, obs: Mapping[str, Any], decision: RouteDecision | None = None,
                     replaces: str | None = None) -> _Episode:
        prompt = _prompt_of(obs)
        ep = self._episodes.get(eid)
        if ep is None:
            if prompt is None:
                raise UnknownNameError("live episode", str(eid), self._episodes)
            if decision is None:
                decision = self.route([check_instruction(prompt)])[0]
            return self._begin(eid, decision, None, replaces=replaces)
        if prompt is not None and not _same_prompt(ep, prompt):
            text = check_instruction(prompt)
            if text != ep.decision.instruction:
                self._reroute(ep, text, decision)
        return ep

    def _reroute(self, ep: _Episode, text: str, decision: RouteDecision | None = None) -> None:
        d = decision if decision is not None else self.route([text])[0]
        self.backend.begin(ep.id, d.expert_id)  # a new prompt is a new episode for the expert, too
        if d.expert_id != ep.decision.expert_id:
            ep.needs_prepare = True
        ep.decision = d
        ep.chunk, ep.pos = None, 0  # the old chunk was planned for the old instruction
        ep.pending_route_ms += d.latency_ms
        ep.routed = True
        rec = ep.record
        rec.decisions.append(self._decision_row(d, rec.steps))
        if len(rec.decisions) > self.max_decisions:  # keep the first and the latest ones
            del rec.decisions[1]
            rec.decisions_dropped += 1
        rec.expert = d.expert_id

    @staticmethod
    def _with_prompt(obs: Mapping[str, Any], ep: _Episode) -> dict[str, Any]:
        # The expert conditions on the episode's instruction even when a step omits the prompt.
        return {**obs, OBS_PROMPT: ep.decision.instruction}

    @staticmethod
    def _decision_row(d: RouteDecision, step: int) -> dict[str, Any]:
        row = d.to_dict()
        row["step"] = step
        row["fallback"] = "fallback" in d.flags
        return row


def _router_key(router: Any) -> tuple:
    """What a cached decision depends on besides the text: the router object and its settings."""
    return (id(router), getattr(router, "name", None), getattr(router, "threshold", None),
            getattr(router, "score_threshold", None), getattr(router, "top", None))


def _record_bytes(rec: EpisodeRecord) -> int:
    """A record's memory, roughly: its decisions' scores dominate (two floats per expert each)."""
    n = 0
    for row in rec.decisions:
        n += 200 + sys.getsizeof(row.get("instruction", "")) + 64 * (len(row.get("scores", ())) + len(row.get("probabilities", ())))
    return n + 200
