"""Test doubles shipped with the library, so users' and our tests run without real models.

Every double lives here: ``tiny_pool()`` and ``hashing_encoder()`` below, the tiny MLP backbone
and genuine random PEFT adapters in ``moira.testing.serving``.

``tiny_pool()`` is a three-expert pool with examples; ``HashingEncoder`` (in ``moira.encoders``)
is a dependency-free text encoder to pass to the embedding router.
"""

from __future__ import annotations

from typing import Any

from moira.encoders import HashingEncoder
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
