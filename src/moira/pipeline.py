"""``Moira``: one robot's episodic API, the one-episode case of the episode engine.

Routing happens once per episode (``start``) and again whenever the instruction in the observation
changes; every action chunk in between comes from the chosen expert. All of it is
``moira.engine.Engine`` with a single live episode: there is no second implementation.

Usage::

    moira = Moira(router, backend_for_pool(pool))   # or Moira(router, {"open": policy, ...})
    decision = moira.start("open the drawer")
    while not done:
        out = moira.infer(obs)                 # {"actions": (H, A), "expert": ..., "timing": {...}}
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from moira.engine import Engine, ExpertBackend, PolicyBackend
from moira.errors import InputError
from moira.policies.base import Policy
from moira.routers.base import Router
from moira.types import OBS_PROMPT, RouteDecision

_EPISODE = "episode"


class Moira:
    """Instruction → router → expert → actions, for one robot.

    Args:
        router: any router over the pool.
        experts: an ``ExpertBackend`` (e.g. ``backend_for_pool(pool)``), or expert id → ``Policy``.
        **engine_opts: ``Engine`` options (``replan_every``, ``fallback``).
    """

    def __init__(self, router: Router, experts: ExpertBackend | Mapping[str, Policy], **engine_opts: Any):
        backend = PolicyBackend(experts) if isinstance(experts, Mapping) else experts
        self.engine = Engine(router, backend, **engine_opts)
        self.router = router
        self.pool = router.pool

    @property
    def decision(self) -> RouteDecision | None:
        return self.engine.decision(_EPISODE) if _EPISODE in self.engine.live else None

    @property
    def instruction(self) -> str | None:
        d = self.decision
        return d.instruction if d else None

    def start(self, instruction: str, expert_id: str | None = None) -> RouteDecision:
        """Begin an episode: route ``instruction`` (or use ``expert_id``, e.g. an oracle) and activate."""
        return self.engine.start(instruction, episode_id=_EPISODE, expert_id=expert_id)

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """Actions for ``obs``; reroutes first if ``obs["prompt"]`` differs from the episode's instruction."""
        if _EPISODE not in self.engine.live and obs.get(OBS_PROMPT) is None:
            raise InputError("no episode started: call start(instruction) or send a 'prompt' in the observation")
        r = self.engine.infer({_EPISODE: obs})[_EPISODE]
        return {"actions": r.chunk, "expert": r.expert,
                "timing": {k: r.timing[k] for k in ("infer_ms", "route_ms", "switch_ms")}}

    def reset(self) -> None:
        """End the episode; the next ``start`` or prompt routes again."""
        if _EPISODE in self.engine.live:
            self.engine.end(_EPISODE)
