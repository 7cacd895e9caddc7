"""``Moira``: a router, a pool and a way to run experts, behind one episodic API.

Routing happens once per episode (``start``) and again whenever the instruction in the observation
changes; every action chunk in between comes from the chosen expert's policy.

Usage::

    moira = Moira(router, policy_for)          # policy_for: expert id -> Policy
    decision = moira.start("open the drawer")
    while not done:
        out = moira.infer(obs)                 # {"actions": (H, A), "expert": ..., "timing": {...}}
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from moira.errors import InputError
from moira.policies.base import Policy
from moira.routers.base import Router, check_instruction
from moira.types import OBS_PROMPT, RouteDecision


class Moira:
    """Instruction → router → expert → actions.

    Args:
        router: any router over the pool.
        policy_for: expert id → that expert's ``Policy`` (typically ``regime.activate`` wrapped in
            a policy; cheap for multi-LoRA, a file read for disk swap).
    """

    def __init__(self, router: Router, policy_for: Callable[[str], Policy]):
        self.router = router
        self.pool = router.pool
        self.policy_for = policy_for
        self.decision: RouteDecision | None = None
        self.policy: Policy | None = None
        self.switch_ms: float = 0.0

    @property
    def instruction(self) -> str | None:
        return self.decision.instruction if self.decision else None

    def start(self, instruction: str, expert_id: str | None = None) -> RouteDecision:
        """Begin an episode: route ``instruction`` (or use ``expert_id``, e.g. an oracle) and activate."""
        text = check_instruction(instruction)
        if expert_id is not None:
            self.pool[expert_id]  # refuses an unknown id with "did you mean"
            d = RouteDecision(
                expert_id=expert_id, scores={expert_id: 1.0}, probabilities={expert_id: 1.0}, confidence=1.0,
                abstained=False, latency_ms=0.0, router="fixed", instruction=text, predicted_id=expert_id,
            )
        else:
            d = self.router.route(text)
        t0 = time.perf_counter()
        self.policy = self.policy_for(d.expert_id)
        self.switch_ms = (time.perf_counter() - t0) * 1e3
        self.policy.reset()
        self.decision = d
        return d

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """Actions for ``obs``; reroutes first if ``obs["prompt"]`` differs from the episode's instruction."""
        prompt = obs.get(OBS_PROMPT)
        if prompt is not None and (self.decision is None or check_instruction(prompt) != self.decision.instruction):
            self.start(prompt)
        if self.policy is None or self.decision is None:
            raise InputError("no episode started: call start(instruction) or send a 'prompt' in the observation")
        t0 = time.perf_counter()
        out = dict(self.policy.infer(obs))
        out["expert"] = self.decision.expert_id
        out["timing"] = {"infer_ms": (time.perf_counter() - t0) * 1e3, "route_ms": self.decision.latency_ms,
                         "switch_ms": self.switch_ms}
        return out

    def reset(self) -> None:
        """End the episode; the next ``start`` or prompt routes again."""
        if self.policy is not None:
            self.policy.reset()
        self.decision = None
        self.policy = None
