"""The Meta-World backbone's config, torch-free, so a pool manifest validates without importing torch.

``moira.policies.metaworld_mlp`` builds the network from it; a manifest's ``backbone.config`` of
kind ``metaworld-mlp`` is checked against these fields when the pool loads (unknown keys refused).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from moira.errors import ConfigError
from moira.schemas import register_backbone_config

__all__ = ["BACKBONE_KIND", "MetaWorldMLPConfig"]

# The manifest's ``backbone.kind`` of this backbone.
BACKBONE_KIND = "metaworld-mlp"


@dataclass(frozen=True)
class MetaWorldMLPConfig:
    """Sizes of the backbone."""

    # Meta-World's observation: hand, gripper, two objects, previous frame, goal.
    state_dim: int = 39
    # dx, dy, dz, gripper effort.
    action_dim: int = 4
    # The sentence encoder's width (384 for all-MiniLM-L6-v2).
    text_dim: int = 384
    # The instruction is squeezed to this width before meeting the state, so text cannot swamp it.
    text_proj: int = 64
    # Width of the three hidden layers; 256 keeps a forward pass well under a millisecond on CPU.
    hidden: int = 256
    # Action-chunk length H: the policy predicts H steps; the runner may re-plan sooner.
    horizon: int = 4

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"MetaWorldMLPConfig.{k} must be a positive integer, got {v!r}")


register_backbone_config(BACKBONE_KIND, MetaWorldMLPConfig)
