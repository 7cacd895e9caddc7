"""The backend of a pool, built from its manifest.

* experts with ``adapter:`` — adapters on the pool's own backbone (today ``metaworld-mlp``), held
  by one serving regime (``RegimeBackend``), with the bare backbone served beside them;
* experts with ``policy: {kind: lerobot, path, adapter}`` — one ``LeRobotBackend`` per distinct
  ``path`` (adapters over one LeRobot policy share it);
* experts with ``policy: {kind: remote, url, token, timeout_s}`` — a ``PolicyBackend`` of
  ``RemotePolicy`` experts (one connection per episode, one lane per expert).

A pool of one kind gets that backend; a mixed pool a ``CompositeBackend`` over one per kind. Every
part must produce chunks of the same (H, A): the engine hands out one kind of chunk.

Usage::

    backend = backend_for_pool(load_pool("metaworld"), regime="multi-lora")
    chunks = backend.infer_batch([obs_a, obs_b], ["mw_push", "mw_grasp"])   # (2, H, A)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from moira.engine.backends import BACKBONE_EXPERT, ExpertBackend, check_state
from moira.engine.composite import CompositeBackend
from moira.engine.policy_backend import PolicyBackend
from moira.engine.regime_backend import RegimeBackend
from moira.errors import ConfigError, InputError
from moira.types import OBS_PROMPT, OBS_STATE

__all__ = ["backend_for_pool", "is_mixed_pool"]


def is_mixed_pool(pool: Any) -> bool:
    """Whether any expert of ``pool`` is a policy of its own (LeRobot, remote)."""
    return any(getattr(e, "policy", None) is not None for e in pool)


def _resolve(pool: Any, path: str) -> Path:
    p = Path(path)
    return p if p.is_absolute() or pool.root is None else pool.root / p


def backend_for_pool(
    pool: Any, regime: str = "multi-lora", device: str = "cpu", encoder: Any = None,
    bare_expert: str | None = BACKBONE_EXPERT, text_cache_bytes: int | None = None, **regime_opts: Any,
) -> ExpertBackend:
    """The backend serving a pool's experts.

    Args:
        pool: an ``ExpertPool``.
        regime: ``multi-lora`` | ``disk-swap`` | ``resident`` (the pool's adapters, and each LeRobot
            backbone's).
        device: where local forward passes run.
        encoder: the frozen text encoder the built-in backbone conditions on (default: bundled MiniLM).
        bare_expert: the id under which the backbone without any adapter is served (None: not served).
        text_cache_bytes: the most memory the built-in backbone's instruction-embedding cache may
            hold (default: ``TextCache``'s).
        **regime_opts: regime options (``lru_size`` for disk-swap, ...).

    Raises:
        InputError: the pool names no backbone this function can build.
        ConfigError: a mixed pool whose parts do not fit together.
    """
    if not is_mixed_pool(pool):
        return _own_backbone(pool, regime, device, encoder, bare_expert, text_cache_bytes, **regime_opts)
    parts: list[ExpertBackend] = []
    local = [e for e in pool if e.policy is None]
    bb = pool.manifest.backbone
    if local and bb is not None and bb.path is not None:
        parts.append(_own_backbone(pool.with_experts(local), regime, device, encoder, bare_expert, text_cache_bytes,
                                   **regime_opts))
    elif local:
        raise ConfigError(f"pool {pool.name!r}: experts {[e.id for e in local]} have neither a policy nor an adapter on "
                          f"a backbone with weights")
    lerobot: dict[Path, list[Any]] = {}
    remote = []
    for e in pool:
        if e.policy is None:
            continue
        if e.policy.kind == "lerobot":
            lerobot.setdefault(_resolve(pool, e.policy.path).resolve(), []).append(e)
        else:
            remote.append(e)
    if lerobot:
        from moira.engine.lerobot_backend import lerobot_backend

        for path, experts in lerobot.items():
            inputs = {k: v for e in experts for k, v in e.policy.inputs.items()}
            clash = [e.id for e in experts if e.policy.inputs and e.policy.inputs != inputs]
            if clash:
                raise ConfigError(f"pool {pool.name!r}: experts on LeRobot policy {path} map its inputs differently "
                                  f"({clash}); they share one backbone, so give them the same policy.inputs")
            adapters = {e.id: (_resolve(pool, e.policy.adapter.path) if e.policy.adapter else None) for e in experts}
            sums = {e.id: (e.policy.adapter.sha256 if e.policy.adapter else None) for e in experts}
            parts.append(lerobot_backend(path, adapters, regime=regime, device=device, inputs=inputs, checksums=sums,
                                         **regime_opts))
    if remote:
        from moira.policies.remote import RemotePolicy

        parts.append(PolicyBackend({
            e.id: RemotePolicy(e.policy.url, token=e.policy.token, timeout_s=e.policy.timeout_s, expert_id=e.id)
            for e in remote
        }))
    return parts[0] if len(parts) == 1 else CompositeBackend(parts)


def _own_backbone(pool: Any, regime: str, device: str, encoder: Any, bare_expert: str | None,
                  text_cache_bytes: int | None, **regime_opts: Any) -> RegimeBackend:
    """Adapters on the pool's own backbone weights (``metaworld-mlp``)."""
    bb = pool.manifest.backbone
    if bb is None or bb.path is None:
        raise InputError(f"pool {pool.name!r} names no backbone weights; it can be served only by policies of its own "
                         "(moira.engine.PolicyBackend)")
    if bb.kind != "metaworld-mlp":
        raise InputError(f"pool {pool.name!r}: no built-in backend for backbone kind {bb.kind!r} (known: metaworld-mlp)")
    import torch

    from moira.policies.metaworld_mlp import TextCache, load_backbone
    from moira.serving import regime_from_pool

    if encoder is None:
        from moira.encoders import default_encoder

        encoder = default_encoder()
    path = pool.root / bb.path if pool.root is not None else bb.path
    net = load_backbone(path, bb.config, bb.sha256)
    cfg = net.config
    opts = dict(regime_opts)
    if bare_expert is not None:
        opts["bare_expert"] = bare_expert
    reg = regime_from_pool(regime, net, pool, device=device, **opts)
    text = TextCache(encoder) if text_cache_bytes is None else TextCache(encoder, max_bytes=text_cache_bytes)

    def encode(observations: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        states = np.stack([np.asarray(o[OBS_STATE], dtype=np.float32) for o in observations])
        emb = text([str(o[OBS_PROMPT]) for o in observations])
        return {"state": torch.from_numpy(states), "text": torch.from_numpy(emb)}

    def decode(out: Any) -> np.ndarray:
        return out.detach().cpu().numpy()

    def check(obs: Mapping[str, Any]) -> None:
        check_state(obs, OBS_STATE, cfg.state_dim)

    spec = {OBS_STATE: {"shape": [cfg.state_dim], "dtype": "float32"}, OBS_PROMPT: {"shape": [], "dtype": "str"}}
    return RegimeBackend(reg, encode, decode, cfg.horizon, cfg.action_dim, check=check, spec=spec, warm=text)
