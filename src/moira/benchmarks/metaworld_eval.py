"""Closed-loop Meta-World evaluation through MoIRA: instruction → router → expert on the backbone →
policy → simulator.

``PoolRunner`` holds the pool's backbone and serves its adapters through a ``ServingRegime``
(``multi-lora`` by default: one backbone, all adapters resident, mixed-expert batches in one
forward pass), plus a separate copy of the bare backbone for the "backbone alone" method.
``run_episodes`` steps many environments in lock-step and batches their observations into one
policy call per step, so a batch may mix experts (each sample gets its own adapter).

Rollouts are deterministic given (task, instruction, expert, episode seed): the environment's
configuration comes from the seed and the policy is deterministic. ``RolloutCache`` therefore
runs each distinct rollout once; a routed method whose router chose the oracle's expert reuses the
oracle's rollout rather than re-simulating an identical episode.

Usage::

    runner = PoolRunner(load_pool("metaworld"))
    results = run_episodes(runner, [EpisodeJob("push-v3", "push the puck to the goal", "mw_push", 0)])
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from moira.data.metaworld_env import ACTION_DIM, DEFAULT_MAX_STEPS, EnvPool, reset_to
from moira.errors import InputError
from moira.experts import ExpertPool
from moira.policies.metaworld_mlp import MetaWorldPolicy, TextCache, load_backbone

BACKBONE = "__backbone__"  # the "expert" id of the bare backbone (no adapter)


class PoolRunner:
    """Action chunks for (states, prompts, experts) from a pool's backbone and adapters.

    Args:
        pool: a pool whose manifest names a ``metaworld-mlp`` backbone.
        regime: the serving regime for the adapters (``multi-lora``, ``disk-swap``, ``resident``).
        encoder: the frozen text encoder (default: the bundled MiniLM).
    """

    def __init__(self, pool: ExpertPool, regime: str = "multi-lora", encoder: Any = None):
        bb = pool.manifest.backbone
        if bb is None or bb.path is None:
            raise InputError(f"pool {pool.name!r} has no backbone weights; it cannot run closed-loop")
        if encoder is None:
            from moira.encoders import default_encoder

            encoder = default_encoder()
        self.pool = pool
        path = pool.root / bb.path if pool.root is not None else bb.path
        self.base = load_backbone(path, bb.config, bb.sha256)
        self.bare = copy.deepcopy(self.base)  # the regime wraps ``base`` in place; this stays adapter-free
        from moira.serving.base import regime_from_pool

        self.regime = regime_from_pool(regime, self.base, pool)
        self.text = TextCache(encoder)
        self.horizon = self.base.config.horizon

    def act(self, states: np.ndarray, prompts: Sequence[str], experts: Sequence[str]) -> np.ndarray:
        """(B, S) states → (B, H, A) chunks; sample ``i`` runs expert ``experts[i]`` (or the bare backbone)."""
        out = np.empty((len(states), self.horizon, ACTION_DIM), dtype=np.float32)
        bare = [i for i, e in enumerate(experts) if e == BACKBONE]
        rest = [i for i, e in enumerate(experts) if e != BACKBONE]
        s = torch.as_tensor(np.asarray(states, dtype=np.float32))
        t = torch.as_tensor(self.text(list(prompts)))
        with torch.inference_mode():
            if bare:
                out[bare] = self.bare(state=s[bare], text=t[bare]).numpy()
            if rest:
                y = self.regime.infer_batch({"state": s[rest], "text": t[rest]}, [experts[i] for i in rest])
                out[rest] = y.numpy()
        return out

    def policy(self, expert_id: str) -> MetaWorldPolicy:
        """A ``Policy`` running one expert (the router's choice) through the regime."""
        if expert_id == BACKBONE:
            return MetaWorldPolicy(self.bare, self.text)
        handle = self.regime.activate(expert_id)
        return MetaWorldPolicy(handle, self.text)


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to run."""

    task: str
    instruction: str
    expert: str
    # Episode number: with the evaluation seed it fixes the environment's configuration.
    episode: int


@dataclass(frozen=True)
class EpisodeResult:
    job: EpisodeJob
    success: bool
    # Steps until success (or the step cap).
    steps: int


def run_episodes(
    runner: PoolRunner, jobs: Sequence[EpisodeJob], seed: int = 1000, max_steps: int = DEFAULT_MAX_STEPS,
    replan_every: int = 1, batch: int = 64, progress: Any = None, bar_job: Any = None, envs: EnvPool | None = None,
) -> list[EpisodeResult]:
    """Run ``jobs`` in lock-step batches of ``batch`` environments; one policy call per step per batch.

    Args:
        seed: the evaluation seed; episode ``k`` of task ``t`` is configuration ``k`` of the seed's
            draw (``reset_to``), so every method sees the same episodes. Keep it different from the
            recording seed.
        max_steps: step cap; an episode succeeds when ``info["success"]`` is 1 before it.
        replan_every: execute this many actions of each predicted chunk before querying again
            (1: re-plan every step; at most the chunk length).
    """
    if not 1 <= replan_every <= runner.horizon:
        raise InputError(f"replan_every must be in 1..{runner.horizon} (the chunk length), got {replan_every}")
    results: list[EpisodeResult] = []
    pool = envs if envs is not None else EnvPool()
    for start in range(0, len(jobs), batch):
        part = list(jobs[start : start + batch])
        live = [pool.take(j.task) for j in part]
        obs = np.stack([reset_to(e, j.task, seed, j.episode) for e, j in zip(live, part, strict=True)])
        alive = np.ones(len(part), dtype=bool)
        success = np.zeros(len(part), dtype=bool)
        steps = np.full(len(part), max_steps)
        chunk = None
        for t in range(max_steps):
            idx = np.flatnonzero(alive)
            if not len(idx):
                break
            if t % replan_every == 0:
                chunk = np.zeros((len(part), runner.horizon, ACTION_DIM), dtype=np.float32)
                chunk[idx] = runner.act(obs[idx], [part[i].instruction for i in idx], [part[i].expert for i in idx])
            for i in idx:
                o, _, terminated, truncated, info = live[i].step(chunk[i, t % replan_every])
                obs[i] = o
                if int(info.get("success", 0)) == 1:
                    success[i], alive[i], steps[i] = True, False, t + 1
                elif terminated or truncated:
                    alive[i] = False
        for e, j in zip(live, part, strict=True):
            pool.give(j.task, e)
        results.extend(EpisodeResult(j, bool(s), int(n)) for j, s, n in zip(part, success, steps, strict=True))
        if progress is not None:
            progress.advance(bar_job, len(part))
    return results


class RolloutCache:
    """Runs each distinct (task, instruction, expert, episode) once; identical rollouts are shared."""

    def __init__(self, runner: PoolRunner, seed: int, max_steps: int, replan_every: int):
        self.runner, self.seed, self.max_steps, self.replan_every = runner, seed, max_steps, replan_every
        self._done: dict[EpisodeJob, EpisodeResult] = {}
        self.envs = EnvPool()
        self.simulated_episodes = 0
        self.sim_seconds = 0.0

    def pending(self, jobs: Sequence[EpisodeJob]) -> list[EpisodeJob]:
        return [j for j in dict.fromkeys(jobs) if j not in self._done]

    def run(self, jobs: Sequence[EpisodeJob], progress: Any = None, bar_job: Any = None) -> list[EpisodeResult]:
        todo = self.pending(jobs)
        if todo:
            t0 = time.perf_counter()
            for r in run_episodes(self.runner, todo, self.seed, self.max_steps, self.replan_every,
                                  progress=progress, bar_job=bar_job, envs=self.envs):
                self._done[r.job] = r
            self.simulated_episodes += len(todo)
            self.sim_seconds += time.perf_counter() - t0
        return [self._done[j] for j in jobs]
