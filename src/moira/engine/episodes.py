"""The episode engine: many live episodes, each routed and served, one mixed-expert batch per step.

An **episode** is one task attempt of one robot. The engine keeps, per live episode, its
instruction, its ``RouteDecision``, its expert, its action chunk and its step count:

* ``start(instruction)`` routes the instruction (or takes a fixed expert, e.g. the oracle); a
  decision below the pool's threshold is flagged ``abstained`` and goes to the fallback expert where
  there is one, and is refused (``AbstentionError``) where there is none;
* an observation whose ``prompt`` differs from the episode's instruction re-routes the episode (an
  openpi client's ``reset()`` sends nothing: a new prompt is the episode boundary it gives);
* ``infer({episode: obs, ...})`` serves a fresh action chunk to every episode named, all of them in
  **one** ``backend.infer_batch`` call whatever their experts (the policy server's path: the
  client executes the chunk);
* ``step({episode: obs, ...})`` returns one action per episode and queries the experts only for the
  episodes whose chunk is used up (every ``replan_every`` actions): openpi's action-chunk broker,
  kept in this one place (the simulator's path);
* ``end(episode)`` returns the :class:`EpisodeRecord` with every decision the episode had.

``moira.pipeline.Moira`` is the one-episode case; the server, the Meta-World evaluation and the
demo are callers of this engine. Calls are thread-safe (one lock; the batch is the unit of work).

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
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from moira.engine.backends import ExpertBackend
from moira.engine.route_cache import RouteCache
from moira.errors import AbstentionError, ConfigError, InputError, UnknownNameError
from moira.routers.base import Router, check_instruction
from moira.types import OBS_PROMPT, RouteDecision

__all__ = ["Engine", "EpisodeRecord", "StepResult", "fixed_decision"]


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

    @property
    def decision(self) -> dict[str, Any]:
        """The episode's first decision (what routing made of its instruction)."""
        return self.decisions[0]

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

    Raises:
        ConfigError: an expert the router can choose is not served by the backend.
    """

    def __init__(
        self, router: Router, backend: ExpertBackend, replan_every: int | None = None,
        fallback: str | None = None, validate: bool = True, route_cache: int = 0,
    ):
        self.router = router
        self.backend = backend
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
        self.route_cache = RouteCache(route_cache) if route_cache else None
        self._episodes: dict[str, _Episode] = {}
        self._lock = threading.RLock()
        self._ids = itertools.count()

    # -- episodes ----------------------------------------------------------------------------------
    @property
    def live(self) -> list[str]:
        """Ids of the live episodes."""
        with self._lock:
            return list(self._episodes)

    def decision(self, episode_id: str) -> RouteDecision:
        """The current decision of a live episode."""
        with self._lock:
            return self._get(episode_id).decision

    def route(self, instructions: Sequence[str]) -> list[RouteDecision]:
        """The decisions episodes with these instructions would get (fallback rule applied), no episode started.

        Raises:
            AbstentionError: an instruction is abstained on and there is no fallback.
        """
        texts = [check_instruction(t) for t in instructions]
        if not texts:
            return []
        cache = self.route_cache
        decisions = cache.route(texts, self.router.route_batch) if cache is not None else self.router.route_batch(texts)
        return [self._resolve(d) for d in decisions]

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
        out = []
        with self._lock:
            for (_, eid, _, meta), d in zip(specs, decisions, strict=True):
                self._begin(eid if eid is not None else f"ep-{next(self._ids)}", d, meta)
                out.append(d)
        return out

    def _begin(self, eid: str, d: RouteDecision, meta: Mapping[str, Any] | None) -> _Episode:
        """Make a live episode with decision ``d`` (lock held)."""
        rec = EpisodeRecord(eid, [self._decision_row(d, 0)], 0, 0, started_s=time.time(),
                            expert=d.expert_id, meta=dict(meta or {}))
        ep = _Episode(eid, d, rec, last_seen=time.perf_counter(), pending_route_ms=d.latency_ms)
        ep.pending_switch_ms = self._prepare(d.expert_id)
        self.backend.reset(d.expert_id)
        self._episodes[eid] = ep
        return ep

    def end(self, episode_id: str) -> EpisodeRecord:
        """Finish a live episode and return its record.

        Raises:
            UnknownNameError: no live episode has that id.
        """
        with self._lock:
            ep = self._get(episode_id)
            del self._episodes[episode_id]
        ep.record.ended_s = time.time()
        ep.record.expert = ep.decision.expert_id
        return ep.record

    def reap(self, idle_s: float) -> list[EpisodeRecord]:
        """End every episode not served for ``idle_s`` seconds (abandoned robots); their records."""
        cutoff = time.perf_counter() - idle_s
        with self._lock:
            stale = [e for e, ep in self._episodes.items() if ep.last_seen < cutoff]
            return [self.end(e) for e in stale]

    # -- serving -------------------------------------------------------------------------------------
    def infer(self, requests: Mapping[str, Mapping[str, Any]], checked: bool = False) -> dict[str, StepResult]:
        """A fresh action chunk for every episode named, all in one mixed-expert batch.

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
        together in one mixed-expert batch (``checked`` as for ``infer``)."""
        return self._serve(requests, brokered=True, checked=checked)

    def _serve(self, requests: Mapping[str, Mapping[str, Any]], brokered: bool, checked: bool) -> dict[str, StepResult]:
        if not requests:
            return {}
        with self._lock:
            eps: dict[str, _Episode] = {}
            if not checked:
                for obs in requests.values():
                    self.backend.check_observation(obs)
            routed = self._route_prompts(requests)
            for eid, obs in requests.items():
                eps[eid] = self._episode_for(eid, obs, routed.get(eid))
            need = [e for e, ep in eps.items() if not brokered or ep.chunk is None or ep.pos >= self._replan(ep)]
            infer_ms = 0.0
            if need:
                obs_batch = [self._with_prompt(requests[e], eps[e]) for e in need]
                experts = [eps[e].decision.expert_id for e in need]
                t0 = time.perf_counter()
                chunks = self.backend.infer_batch(obs_batch, experts)
                infer_ms = (time.perf_counter() - t0) * 1e3
                if chunks.shape[0] != len(need) or chunks.ndim != 3:
                    raise InputError(f"the backend returned chunks of shape {chunks.shape} for {len(need)} episodes")
                for e, c in zip(need, chunks, strict=True):
                    eps[e].chunk, eps[e].pos = c, 0
                    eps[e].record.queries += 1
            out: dict[str, StepResult] = {}
            now = time.perf_counter()
            queried = set(need)
            for eid, ep in eps.items():
                assert ep.chunk is not None
                action = ep.chunk[ep.pos] if brokered else ep.chunk[0]
                if brokered:
                    ep.pos += 1
                ep.record.steps += 1
                ep.last_seen = now
                timing = {"route_ms": ep.pending_route_ms, "switch_ms": ep.pending_switch_ms,
                          "infer_ms": infer_ms if eid in queried else 0.0, "batch_size": float(len(need))}
                out[eid] = StepResult(eid, ep.decision.expert_id, ep.chunk, action, eid in queried, ep.routed,
                                      ep.decision, timing)
                ep.pending_route_ms = ep.pending_switch_ms = 0.0
                ep.routed = False
            return out

    def metadata(self) -> dict[str, Any]:
        """What a client needs to know up front (the server's first websocket frame)."""
        return {
            "pool": self.pool.name,
            "experts": self.pool.ids,
            "fallback": self.fallback,
            "router": getattr(self.router, "name", type(self.router).__name__),
            "action_horizon": int(self.backend.horizon),
            "action_dim": int(self.backend.action_dim),
            "observation": self.backend.observation_spec(),
            "replan_every": self.replan_every,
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

    def _resolve(self, d: RouteDecision) -> RouteDecision:
        """Apply the fallback rule to an abstained decision (the router may have done it already)."""
        if not d.abstained or "fallback" in d.flags:
            return d
        if self.fallback is None:
            raise AbstentionError(
                f"no expert of pool {self.pool.name!r} fits {d.instruction!r} (best: {d.predicted_id!r}, "
                f"confidence {d.confidence:.2f}) and the pool has no fallback expert; refusing it"
            )
        return dataclasses.replace(d, expert_id=self.fallback, flags=(*d.flags, "fallback"))

    def _prepare(self, expert_id: str) -> float:
        t0 = time.perf_counter()
        self.backend.prepare(expert_id)
        return (time.perf_counter() - t0) * 1e3

    def _route_prompts(self, requests: Mapping[str, Mapping[str, Any]]) -> dict[str, RouteDecision]:
        """Decisions for every episode of a batch that starts or changes its prompt, in one routing call.

        Many robots starting episodes together (a fleet reset, a server's first batch) cost one batched
        encoder pass instead of one per robot.
        """
        todo: dict[str, str] = {}
        for eid, obs in requests.items():
            prompt = _prompt_of(obs)
            if prompt is None:
                continue
            ep = self._episodes.get(eid)
            if ep is not None and _same_prompt(ep, prompt):
                continue  # the same prompt again (a client sends it every step): nothing to route
            text = check_instruction(prompt)
            if ep is None or text != ep.decision.instruction:
                todo[eid] = text
        return dict(zip(todo, self.route(list(todo.values())), strict=True)) if todo else {}

    def _episode_for(self, eid: str, obs: Mapping[str, Any], decision: RouteDecision | None = None) -> _Episode:
        prompt = _prompt_of(obs)
        ep = self._episodes.get(eid)
        if ep is None:
            if prompt is None:
                raise UnknownNameError("live episode", str(eid), self._episodes)
            if decision is None:
                self.start(prompt, episode_id=eid)
                return self._episodes[eid]
            return self._begin(eid, decision, None)
        if prompt is not None and not _same_prompt(ep, prompt):
            text = check_instruction(prompt)
            if text != ep.decision.instruction:
                self._reroute(ep, text, decision)
        return ep

    def _reroute(self, ep: _Episode, text: str, decision: RouteDecision | None = None) -> None:
        d = decision if decision is not None else self.route([text])[0]
        switch_ms = self._prepare(d.expert_id) if d.expert_id != ep.decision.expert_id else 0.0
        self.backend.reset(d.expert_id)  # a new prompt is a new episode for the expert, too
        ep.decision = d
        ep.chunk, ep.pos = None, 0  # the old chunk was planned for the old instruction
        ep.pending_route_ms += d.latency_ms
        ep.pending_switch_ms += switch_ms
        ep.routed = True
        ep.record.decisions.append(self._decision_row(d, ep.record.steps))
        ep.record.expert = d.expert_id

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
