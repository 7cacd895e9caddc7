"""Adapters over one LeRobot policy, held by a MoIRA serving regime (one lane, mixed batches).

The regime's backbone is ``moira.policies.lerobot.ChunkModule`` (the policy's own modules, whose
``forward`` is ``predict_action_chunk``); observations go through the policy's own processors
(``LeRobotCodec``). The policies served this way condition on one observation step, and their
chunk depends on that call's observations only, so they keep no per-episode state: one loaded
policy serves every episode, and no episode's start resets another's.

LeRobot is optional (``make setup-lerobot``): nothing here imports it until a backend is built.

Usage::

    backend = lerobot_backend("experts/act-base", {"push": "experts/act-push", "reach": "experts/act-reach"})
    chunks = backend.infer_batch([obs_a, obs_b], ["push", "reach"])   # (2, H, A)
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from moira.engine.regime_backend import RegimeBackend
from moira.errors import ConfigError

__all__ = ["LeRobotBackend", "lerobot_backend"]


class LeRobotBackend(RegimeBackend):
    """A ``RegimeBackend`` over a LeRobot policy, with the policy and its codec at hand.

    Args:
        regime: the regime holding the adapters over ``ChunkModule(policy)``.
        policy: the loaded LeRobot policy (eval mode).
        codec: its ``LeRobotCodec`` (observations ↔ LeRobot batches).
    """

    def __init__(self, regime: Any, policy: Any, codec: Any):
        from moira.policies.lerobot import SEQUENCE_FIRST

        super().__init__(regime, codec.encode, codec.decode, codec.horizon, codec.action_dim, check=codec.check,
                         spec=codec.spec(), grouped=policy.config.type in SEQUENCE_FIRST)
        self.policy, self.codec = policy, codec


def lerobot_backend(
    path: str | Path,
    adapters: Mapping[str, str | Path | None],
    regime: str = "multi-lora",
    device: Any = "cpu",
    inputs: Mapping[str, str] | None = None,
    checksums: Mapping[str, str | None] | None = None,
    **regime_opts: Any,
) -> LeRobotBackend:
    """A backend serving adapters over one LeRobot policy.

    Args:
        path: the pretrained policy folder (the shared backbone).
        adapters: expert id → its PEFT adapter folder, or None for the policy as it is.
        regime: ``multi-lora`` | ``disk-swap`` | ``resident``.
        device: where the policy runs.
        inputs: LeRobot feature key → observation key (see ``LeRobotCodec``).
        checksums: expert id → sha256 of its ``adapter_model.safetensors``.
        **regime_opts: regime options.

    Raises:
        ConfigError: the policy conditions on several past observations (a history kept for one robot).
    """
    from moira.policies.lerobot import ChunkModule, LeRobotCodec, load_lerobot
    from moira.serving import make_regime

    policy, pre, post = load_lerobot(path, device)
    steps = int(getattr(policy.config, "n_obs_steps", 1) or 1)
    if steps > 1:
        raise ConfigError(f"{path}: this {policy.config.type} policy conditions on {steps} past observations, a "
                          f"history the policy object keeps for one robot; the engine serves many episodes with "
                          f"one policy, so it serves only policies with n_obs_steps=1 (use LeRobotPolicy for one robot)")
    codec = LeRobotCodec(policy, pre, post, inputs)
    reg = make_regime(regime, ChunkModule(policy), dict(adapters), device=device, checksums=checksums, **regime_opts)
    return LeRobotBackend(reg, policy, codec)
