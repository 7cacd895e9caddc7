"""Mixed pools: local adapters, LeRobot policies and remote servers behind one ``ExpertBackend``.

:class:`CompositeBackend` owns one sub-backend per kind of expert and dispatches each expert id to
its own: the engine still makes **one** ``infer_batch`` call per step, split inside per
sub-backend (each sub-batch is itself one mixed-expert batch of its regime). A sub-backend that
fails (a remote expert that is down) fails the call with its own error, which names the expert:
the server then serves the batch again per expert, so only that expert's episodes fail.

``backend_for_mixed_pool(pool)`` builds it from a manifest:

* experts with ``adapter:`` — the pool's backbone, through ``backend_for_pool``;
* experts with ``policy: {kind: lerobot, path, adapter}`` — one LeRobot regime per distinct
  ``path`` (adapters over one LeRobot backbone share it);
* experts with ``policy: {kind: remote, url, token, timeout_s}`` — one openpi client each.

Every sub-backend must produce chunks of the same (H, A): the engine hands out one kind of chunk.

Usage::

    backend = backend_for_mixed_pool(load_pool("examples/mixed-pool/pool.yaml"), regime="multi-lora")
    chunks = backend.infer_batch([obs_local, obs_lerobot, obs_remote], ["mw_push", "act_reach", "far_away"])
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from moira.engine.backends import BACKBONE_EXPERT, ExpertBackend
from moira.errors import ConfigError, InputError, UnknownNameError

__all__ = ["CompositeBackend", "backend_for_mixed_pool", "is_mixed_pool"]


class CompositeBackend:
    """Several backends as one: each expert id served by the backend that has it.

    Args:
        parts: the sub-backends; their expert ids must be disjoint.

    Raises:
        ConfigError: two parts serve the same expert, or their chunk shapes (H, A) differ.
    """

    def __init__(self, parts: Sequence[ExpertBackend]):
        if not parts:
            raise ConfigError("a composite backend needs at least one sub-backend")
        self.parts = list(parts)
        self._owner: dict[str, ExpertBackend] = {}
        for part in self.parts:
            for e in part.expert_ids:
                if e in self._owner:
                    raise ConfigError(f"expert {e!r} is served by two backends")
                self._owner[e] = part
        shapes = {(int(p.horizon), int(p.action_dim)) for p in self.parts if p.horizon and p.action_dim}
        if len(shapes) > 1:
            raise ConfigError(f"the pool's experts produce action chunks of different shapes (H, A) {sorted(shapes)}; "
                              f"one engine hands out one kind of chunk")
        self.horizon, self.action_dim = next(iter(shapes)) if shapes else (0, 0)

    @property
    def expert_ids(self) -> list[str]:
        return list(self._owner)

    def part(self, expert_id: str) -> ExpertBackend:
        """The sub-backend serving ``expert_id``."""
        try:
            return self._owner[expert_id]
        except KeyError:
            raise UnknownNameError("expert of this backend", expert_id, self._owner) from None

    def prepare(self, expert_id: str) -> None:
        self.part(expert_id).prepare(expert_id)

    def reset(self, expert_id: str) -> None:
        self.part(expert_id).reset(expert_id)

    def infer_batch(self, observations: Sequence[Mapping[str, Any]], expert_ids: Sequence[str]) -> np.ndarray:
        if len(observations) != len(expert_ids):
            raise InputError(f"{len(observations)} observations for {len(expert_ids)} expert ids")
        rows: dict[int, list[int]] = {}
        for i, e in enumerate(expert_ids):
            rows.setdefault(id(self.part(e)), []).append(i)
        by_id = {id(p): p for p in self.parts}
        out: np.ndarray | None = None
        for pid, idx in rows.items():
            part = by_id[pid]
            for i in idx:
                part.check_observation(observations[i])
            chunks = np.asarray(part.infer_batch([observations[i] for i in idx], [expert_ids[i] for i in idx]),
                                dtype=np.float32)
            if out is None:
                h, a = (self.horizon, self.action_dim) if self.horizon else chunks.shape[1:]
                out = np.empty((len(observations), h, a), dtype=np.float32)
            if chunks.shape[1:] != out.shape[1:]:
                names = sorted({expert_ids[i] for i in idx})
                raise InputError(f"expert(s) {names} returned chunks of shape {chunks.shape[1:]}, the pool's others "
                                 f"{out.shape[1:]}; every expert of one engine must produce (H, A) alike")
            out[idx] = chunks
        assert out is not None
        return out

    def check_observation(self, obs: Mapping[str, Any]) -> None:
        """Accept ``obs`` when some sub-backend can serve it (each row is checked again by its own)."""
        errors = []
        for part in self.parts:
            try:
                part.check_observation(obs)
                return
            except InputError as err:
                errors.append(err)
        raise errors[0]

    def observation_spec(self) -> dict[str, Any]:
        spec: dict[str, Any] = {}
        for part in self.parts:
            spec.update(part.observation_spec())
        return spec

    def close(self) -> None:
        for part in self.parts:
            close = getattr(part, "close", None)
            if close is not None:
                close()


def is_mixed_pool(pool: Any) -> bool:
    """Whether any expert of ``pool`` is a policy of its own (LeRobot, remote)."""
    return any(getattr(e, "policy", None) is not None for e in pool)


def _resolve(pool: Any, path: str) -> Path:
    p = Path(path)
    return p if p.is_absolute() or pool.root is None else pool.root / p


def backend_for_mixed_pool(
    pool: Any, regime: str = "multi-lora", device: str = "cpu", encoder: Any = None,
    bare_expert: str | None = BACKBONE_EXPERT, **regime_opts: Any,
) -> CompositeBackend:
    """The backend of a pool whose experts may be adapters, LeRobot policies and remote servers.

    Args:
        pool: an ``ExpertPool``.
        regime: the serving regime of the local adapters and of each LeRobot backbone's adapters.
        device: where local forward passes run.
        encoder: the text encoder of the pool's built-in backbone (default: bundled MiniLM).
        bare_expert: the id of the pool's bare backbone (served beside the pool's local adapters).
        **regime_opts: regime options.
    """
    from moira.engine.backends import backend_for_pool

    parts: list[ExpertBackend] = []
    local = [e for e in pool if e.policy is None]
    bb = pool.manifest.backbone
    if local and bb is not None and bb.path is not None:
        parts.append(backend_for_pool(pool.with_experts(local), regime=regime, device=device, encoder=encoder,
                                      bare_expert=bare_expert, **regime_opts))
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
        from moira.policies.lerobot import lerobot_backend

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
        from moira.policies.remote import RemotePolicy, remote_backend

        parts.append(remote_backend({
            e.id: RemotePolicy(e.policy.url, token=e.policy.token, timeout_s=e.policy.timeout_s, expert_id=e.id)
            for e in remote
        }))
    return CompositeBackend(parts)
