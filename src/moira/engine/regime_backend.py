"""Experts that are adapters on one backbone held by a serving regime (one lane, one batch per call).

Usage::

    backend = RegimeBackend(regime, encode, decode, horizon=8, action_dim=4)
    chunks = backend.infer_batch([obs_a, obs_b], ["mw_push", "mw_grasp"])   # (2, H, A), one forward pass
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from moira.engine.backends import Backend
from moira.errors import InputError

__all__ = ["RegimeBackend"]


class RegimeBackend(Backend):
    """Adapters on one backbone held by a ``ServingRegime``; stateless per episode.

    Args:
        regime: a ``ServingRegime`` (its ``infer_batch`` serves every mixed-expert batch).
        encode: observations → the backbone's batched inputs.
        decode: the backbone's outputs → (B, H, A) float32.
        horizon: H.
        action_dim: A.
        check: one observation → ``InputError`` if it cannot be served (default: no check).
        spec: the observation keys with their shapes and dtypes.
        warm: instructions → nothing, computing what ``encode`` derives from them (text
            embeddings) ahead of the batch that needs them.
        grouped: serve a mixed batch as one forward pass per expert group instead of one fused
            pass: for backbones whose layers see activations sequence-first, (T, B, D), where a fused
            multi-LoRA batch would pick each row's adapter on dim 0, which is not the batch there.
    """

    def __init__(
        self,
        regime: Any,
        encode: Callable[[Sequence[Mapping[str, Any]]], Any],
        decode: Callable[[Any], np.ndarray],
        horizon: int,
        action_dim: int,
        check: Callable[[Mapping[str, Any]], None] | None = None,
        spec: Mapping[str, Any] | None = None,
        warm: Callable[[Sequence[str]], Any] | None = None,
        grouped: bool = False,
    ):
        self.regime, self.encode, self.decode = regime, encode, decode
        self.horizon, self.action_dim = int(horizon), int(action_dim)
        self._check = check
        self._spec = dict(spec or {})
        self._warm = warm
        self.grouped = grouped

    @property
    def expert_ids(self) -> list[str]:
        return list(self.regime.expert_ids)

    def prepare(self, expert_id: str) -> None:
        self.regime.activate(expert_id)

    def begin(self, episode_id: str, expert_id: str) -> None:
        """Adapters on a feed-forward backbone keep no per-episode state; the expert must exist."""
        if expert_id not in self.regime.expert_ids:
            self.regime.activate(expert_id)  # raises UnknownNameError naming the experts

    def infer_batch(self, observations: Sequence[Mapping[str, Any]], expert_ids: Sequence[str],
                    episode_ids: Sequence[str] | None = None) -> np.ndarray:
        if len(observations) != len(expert_ids):
            raise InputError(f"{len(observations)} observations for {len(expert_ids)} expert ids")
        if self.grouped and len(set(expert_ids)) > 1:
            return self._per_group(observations, expert_ids)
        out = self.decode(self.regime.infer_batch(self.encode(observations), list(expert_ids)))
        return np.asarray(out, dtype=np.float32)

    def _per_group(self, observations: Sequence[Mapping[str, Any]], expert_ids: Sequence[str]) -> np.ndarray:
        import torch

        from moira.serving.tensor_batches import groups, take

        inputs = self.encode(observations)
        out: np.ndarray | None = None
        for e, rows in groups(expert_ids).items():
            part = self.decode(self.regime.infer(take(inputs, torch.tensor(rows, dtype=torch.long)), e))
            if out is None:
                out = np.empty((len(observations), *part.shape[1:]), dtype=np.float32)
            out[rows] = part
        assert out is not None
        return out

    def warm(self, texts: Sequence[str]) -> None:
        if self._warm is not None and texts:
            self._warm(list(texts))

    def check_observation(self, obs: Mapping[str, Any]) -> None:
        if self._check is not None:
            self._check(obs)
        else:
            super().check_observation(obs)

    def observation_spec(self) -> dict[str, Any]:
        return dict(self._spec)

    def close(self) -> None:
        self.regime.close()

    def add_experts(self, pool: Any, expert_ids: Sequence[str]) -> None:
        """Load these experts' adapters into the running regime (checksums verified); a refusal of
        one removes those already added, so the regime serves exactly what it served before."""
        from moira.errors import ConfigError

        added: list[str] = []
        try:
            for eid in expert_ids:
                path = pool.adapter_path(eid)
                if path is None:
                    raise ConfigError(f"expert {eid!r} of pool {pool.name!r} has no adapter on the pool's backbone; "
                                      f"an expert of another kind needs a restart of the server")
                self.regime.add_expert(eid, path, pool[eid].adapter.sha256)
                added.append(eid)
        except BaseException:
            self.remove_experts(added)
            raise

    def remove_experts(self, expert_ids: Sequence[str]) -> None:
        for eid in expert_ids:
            self.regime.remove_expert(eid)
