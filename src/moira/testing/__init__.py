"""Test doubles shipped with the library, so users' and our tests run without real models.

Every double lives here: ``tiny_pool()`` and ``hashing_encoder()`` below, the tiny MLP backbone
and genuine random PEFT adapters in ``moira.testing.serving``.

``tiny_pool()`` is a three-expert pool with examples; ``HashingEncoder`` (in ``moira.encoders``)
is a dependency-free text encoder to pass to the embedding router.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from moira.encoders import HashingEncoder
from moira.engine.backends import Backend, check_state
from moira.experts import ExpertPool

TINY_POOL: dict[str, Any] = {
    "name": "tiny",
    "fallback": "generalist",
    "experts": [
        {
            "id": "drawer",
            "name": "Drawer specialist",
            "descriptions": {"simple": "opens and closes the drawer of the cabinet",
                             "abstract": "operates sliding furniture parts"},
            "examples": [{"instruction": "open the top drawer", "task": "open-drawer"},
                         {"instruction": "close the bottom drawer", "task": "close-drawer"}],
            "tasks": ["open-drawer", "close-drawer"],
        },
        {
            "id": "bowl",
            "name": "Bowl specialist",
            "descriptions": {"simple": "picks up the black bowl and places it on the plate",
                             "abstract": "transports items between spatial zones"},
            "examples": [{"instruction": "put the black bowl on the plate", "task": "bowl-plate"}],
            "tasks": ["bowl-plate"],
            "held_out_tasks": ["bowl-basket"],
        },
        {
            "id": "generalist",
            "name": "Generalist",
            "descriptions": {"simple": "does every household task reasonably well",
                             "abstract": "general purpose skill"},
        },
    ],
}


def tiny_pool(**overrides: Any) -> ExpertPool:
    """The three-expert test pool, with top-level fields overridden."""
    return ExpertPool.from_dict({**TINY_POOL, **overrides}, source="<tiny>")


def hashing_encoder(dim: int = 256) -> HashingEncoder:
    return HashingEncoder(dim)


class EchoBackend(Backend):
    """An ``ExpertBackend`` double whose actions say who computed them, and from what.

    Expert ``k`` (its position in ``expert_ids``) answers an observation with state ``s`` with the
    chunk ``k + s[0] + 0.01 * h`` at step ``h`` of the chunk, so a test can tell from any action
    which expert produced it and for which observation. Every ``infer_batch`` call is recorded.

    Args:
        expert_ids: the experts served.
        horizon: H.
        action_dim: A.
        state_dim: the length of ``observation/state``.
        lanes: expert id → its lane (default: one lane for all).
    """

    def __init__(self, expert_ids: list[str], horizon: int = 4, action_dim: int = 2, state_dim: int = 3,
                 lanes: dict[str, str] | None = None):
        self._ids = list(expert_ids)
        self.horizon, self.action_dim, self.state_dim = horizon, action_dim, state_dim
        self.lanes = dict(lanes or {})
        # (expert ids of the batch) per infer_batch call, and expert ids passed to prepare; the
        # (episode, expert) of every begin and the episode of every end.
        self.batches: list[list[str]] = []
        self.prepared: list[str] = []
        self.begins: list[tuple[str, str]] = []
        self.ends: list[str] = []

    @property
    def expert_ids(self) -> list[str]:
        return list(self._ids)

    def lane(self, expert_id: str) -> Any:
        return self.lanes.get(expert_id, "local")

    def expected(self, expert_id: str, obs: dict[str, Any]) -> np.ndarray:
        """The (H, A) chunk ``expert_id`` gives for ``obs``."""
        s = float(np.asarray(obs["observation/state"], dtype=np.float32)[0])
        steps = np.arange(self.horizon, dtype=np.float32)[:, None] * 0.01
        return np.broadcast_to(self._ids.index(expert_id) + s + steps, (self.horizon, self.action_dim)).astype(np.float32)

    def prepare(self, expert_id: str) -> None:
        if expert_id not in self._ids:
            raise KeyError(expert_id)
        self.prepared.append(expert_id)

    def begin(self, episode_id: str, expert_id: str) -> None:
        self.begins.append((episode_id, expert_id))

    def end(self, episode_id: str) -> None:
        self.ends.append(episode_id)

    def infer_batch(self, observations: Any, expert_ids: Any, episode_ids: Any = None) -> np.ndarray:
        self.batches.append(list(expert_ids))
        return np.stack([self.expected(e, o) for o, e in zip(observations, expert_ids, strict=True)])

    def check_observation(self, obs: Any) -> None:
        check_state(obs, "observation/state", self.state_dim)

    def observation_spec(self) -> dict[str, Any]:
        return {"observation/state": {"shape": [self.state_dim], "dtype": "float32"}, "prompt": {"shape": [], "dtype": "str"}}


def fake_observation(state: float = 0.0, prompt: str | None = None, state_dim: int = 3) -> dict[str, Any]:
    """An observation dict for ``EchoBackend`` (``observation/state`` filled with ``state``)."""
    obs: dict[str, Any] = {"observation/state": np.full(state_dim, state, dtype=np.float32)}
    if prompt is not None:
        obs["prompt"] = prompt
    return obs
