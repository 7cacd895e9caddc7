"""Closed-loop Meta-World evaluation through the episode engine: instruction → router → expert on the
backbone (a serving regime) → action chunks → simulator.

Every method runs through ``moira.engine.Engine`` over one shared backend
(``backend_for_pool``: the pool's adapters and its bare backbone, served by one regime). Fixed
methods (the backbone alone, the joint generalist, the oracle specialist) start their episodes with
a given expert; routed methods let the engine's router choose. ``run_episodes`` steps many
environments in lock-step, and each engine step serves all of them as one mixed-expert batch.

Rollouts are deterministic given (task, instruction, expert, episode) and the batch they run in:
the environment's configuration comes from the seed and the policy is deterministic, but its
float results move slightly with the batch (the text cache keeps the embedding of the first batch
that encoded an instruction; the policy's batch shrinks as episodes end), and a closed loop can
turn that into a different outcome; the same jobs in the same order reproduce exactly.
``ClosedLoop`` therefore simulates each distinct rollout once; an episode whose engine chose an
expert already run on the same (task, instruction, episode) reuses that rollout (its own
decision is still recorded).

Usage::

    loop = ClosedLoop(backend_for_pool(pool), seed=1000, max_steps=500)
    results = loop.run(engine, [EpisodeJob("push-v3", "push the puck to the goal", None, 0)])
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from moira.data.metaworld_env import DEFAULT_MAX_STEPS, EnvPool, reset_to
from moira.engine import Engine
from moira.types import OBS_PROMPT, OBS_STATE


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to run."""

    task: str
    instruction: str
    # The expert to serve, or None: the engine's router chooses from the instruction.
    expert: str | None
    # Episode number: with the evaluation seed it fixes the environment's configuration.
    episode: int


@dataclass(frozen=True)
class EpisodeResult:
    job: EpisodeJob
    success: bool
    # Steps until success (or the step cap).
    steps: int
    # The expert that ran the episode.
    expert: str
    # The episode's decision as the engine recorded it (expert, predicted, scores, confidence,
    # abstained, fallback, router, latency).
    decision: dict[str, Any] = field(hash=False, compare=False)
    # Whether the rollout was shared with an identical one instead of simulated again.
    reused: bool = False


def _key(job: EpisodeJob, expert: str, aliases: dict[str, str] | None = None) -> tuple[str, str, str, int]:
    return (job.task, job.instruction, (aliases or {}).get(expert, expert), job.episode)


class ClosedLoop:
    """Runs Meta-World episodes through episode engines, each distinct rollout once.

    Args:
        seed: the evaluation seed; episode ``k`` of task ``t`` is configuration ``k`` of the seed's
            draw (``reset_to``), so every method sees the same episodes. Keep it different from the
            recording seed.
        max_steps: step cap; an episode succeeds when ``info["success"]`` is 1 before it.
        batch: environments stepped together (one engine step each).
    """

    def __init__(self, seed: int = 1000, max_steps: int = DEFAULT_MAX_STEPS, batch: int = 64):
        self.seed, self.max_steps, self.batch = seed, max_steps, batch
        self._done: dict[tuple[str, str, str, int], tuple[bool, int]] = {}
        self.envs = EnvPool()
        self.simulated_episodes = 0
        self.sim_seconds = 0.0
        self._ids = 0
        self._aliases: dict[str, str] = {}

    def alias(self, expert: str, same_as: str) -> None:
        """Declare that ``expert`` serves exactly the weights of ``same_as`` (e.g. an adapter copied into a
        pool under a new id): from now on their rollouts are one and the same, simulated once."""
        if self._aliases.get(same_as, same_as) == expert:
            raise ValueError(f"aliasing {expert!r} to {same_as!r} would make a cycle")
        self._aliases[expert] = self._aliases.get(same_as, same_as)

    def run(self, engine: Engine, jobs: Sequence[EpisodeJob], progress: Any = None, bar_job: Any = None) -> list[EpisodeResult]:
        """Run ``jobs`` on ``engine``, ``batch`` environments at a time; results in job order."""
        out: list[EpisodeResult] = []
        for start in range(0, len(jobs), self.batch):
            out.extend(self._run_batch(engine, list(jobs[start : start + self.batch])))
            if progress is not None:
                progress.advance(bar_job, min(self.batch, len(jobs) - start))
        return out

    def _run_batch(self, engine: Engine, part: list[EpisodeJob]) -> list[EpisodeResult]:
        ids = [f"mw-{self._ids + k}" for k in range(len(part))]
        self._ids += len(part)
        decisions = engine.start_many([(j.instruction, eid, j.expert, {"task": j.task, "episode": j.episode})
                                       for j, eid in zip(part, ids, strict=True)])
        experts = [d.expert_id for d in decisions]
        # One simulation per distinct rollout not run before.
        sim: dict[tuple, int] = {}
        for k, (j, e) in enumerate(zip(part, experts, strict=True)):
            key = _key(j, e, self._aliases)
            if key not in self._done and key not in sim:
                sim[key] = k
        if sim:
            t0 = time.perf_counter()
            self._simulate(engine, [(ids[k], part[k]) for k in sim.values()], list(sim))
            self.simulated_episodes += len(sim)
            self.sim_seconds += time.perf_counter() - t0
        results = []
        sim_ids = {ids[k] for k in sim.values()}
        for eid, j, e in zip(ids, part, experts, strict=True):
            rec = engine.end(eid)
            success, steps = self._done[_key(j, e, self._aliases)]
            results.append(EpisodeResult(j, success, steps, e, rec.decision, reused=eid not in sim_ids))
        return results

    def _simulate(self, engine: Engine, episodes: list[tuple[str, EpisodeJob]], keys: list[tuple]) -> None:
        envs = [self.envs.take(j.task) for _, j in episodes]
        obs = [reset_to(env, j.task, self.seed, j.episode) for env, (_, j) in zip(envs, episodes, strict=True)]
        alive = list(range(len(episodes)))
        success = [False] * len(episodes)
        steps = [self.max_steps] * len(episodes)
        try:
            for t in range(self.max_steps):
                if not alive:
                    break
                out = engine.step({episodes[k][0]: {OBS_STATE: np.asarray(obs[k], dtype=np.float32),
                                                    OBS_PROMPT: episodes[k][1].instruction} for k in alive})
                still = []
                for k in alive:
                    o, _, terminated, truncated, info = envs[k].step(out[episodes[k][0]].action)
                    obs[k] = o
                    if int(info.get("success", 0)) == 1:
                        success[k], steps[k] = True, t + 1
                    elif not (terminated or truncated):
                        still.append(k)
                alive = still
        finally:
            for env, (_, j) in zip(envs, episodes, strict=True):
                self.envs.give(j.task, env)
        for key, s, n in zip(keys, success, steps, strict=True):
            self._done[key] = (s, n)


class LeaveTaskOut:
    """A router that routes each instruction with its own task's examples hidden (leave-one-out).

    Routing the original instructions over the experts' example instructions is an exact lookup
    (the same strings); this wrapper passes ``exclude_task`` for every instruction, so the router
    must generalise from *other* tasks' examples, as it would for a task no expert lists. The
    engine calls ``route_batch`` as for any router.

    Args:
        router: any router taking ``exclude_tasks``.
        task_of: instruction → the task whose examples are hidden (unknown instructions hide nothing).
    """

    def __init__(self, router: Any, task_of: dict[str, str]):
        self.router, self.task_of = router, dict(task_of)
        self.pool = router.pool
        self.name = f"{router.name}-loo"

    def route(self, instruction: str, exclude_task: str | None = None) -> Any:
        return self.route_batch([instruction], [exclude_task])[0]

    def route_batch(self, instructions: Sequence[str], exclude_tasks: Sequence[str | None] | None = None) -> list[Any]:
        given = list(exclude_tasks) if exclude_tasks is not None else [None] * len(instructions)
        excl = [e if e is not None else self.task_of.get(s) for s, e in zip(instructions, given, strict=True)]
        return self.router.route_batch(list(instructions), excl)


def predict_chunks(engine: Engine, states: np.ndarray, prompts: Sequence[str], experts: Sequence[str]) -> np.ndarray:
    """(B, S) states → (B, H, A) chunks, sample ``i`` from ``experts[i]``: one engine call, one batch.

    Each sample is a one-query episode with a fixed expert (open-loop evaluation queries the
    policy on recorded observations, not on its own rollouts).
    """
    ids = [f"offline-{k}" for k in range(len(states))]
    engine.start_many([(p, eid, e, None) for p, eid, e in zip(prompts, ids, experts, strict=True)])
    try:
        out = engine.infer({eid: {OBS_STATE: np.asarray(s, dtype=np.float32), OBS_PROMPT: p}
                            for eid, s, p in zip(ids, states, prompts, strict=True)})
    finally:
        for eid in ids:
            engine.end(eid)
    return np.stack([out[eid].chunk for eid in ids])
