"""Several backends as one: a mixed pool's local adapters, LeRobot policies and remote servers.

:class:`CompositeBackend` owns one sub-backend per kind of expert and dispatches each expert id to
its own. Its lanes are its parts' lanes, so a server runs each on its own worker and a remote
expert that is down or slow fails or delays only its own robots. Called directly, ``infer_batch``
still serves a mixed batch in one call, split inside per sub-backend (each sub-batch one batch of
its regime); a part that fails makes the call fail with the part's own error, naming its expert.

Usage::

    backend = CompositeBackend([local_regime_backend, PolicyBackend({"far": remote})])
    chunks = backend.infer_batch([obs_local, obs_remote], ["mw_push", "far"], ["robot-1", "robot-2"])
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from typing import Any

import numpy as np

from moira.engine.backends import Backend, BatchRowErrors, ExpertBackend
from moira.errors import BackendError, ConfigError, InputError, UnknownNameError

__all__ = ["CompositeBackend"]


class CompositeBackend(Backend):
    """Each expert id served by the sub-backend that has it.

    Args:
        parts: the sub-backends; their expert ids must be disjoint.

    Raises:
        ConfigError: two parts serve the same expert, or their chunk shapes (H, A) differ.
    """

    def __init__(self, parts: Sequence[ExpertBackend]):
        if not parts:
            raise ConfigError("a composite backend needs at least one sub-backend")
        self.parts = list(parts)
        self._owner: dict[str, int] = {}
        for k, part in enumerate(self.parts):
            for e in part.expert_ids:
                if e in self._owner:
                    raise ConfigError(f"expert {e!r} is served by two backends")
                self._owner[e] = k
        shapes = {(int(p.horizon), int(p.action_dim)) for p in self.parts if p.horizon and p.action_dim}
        if len(shapes) > 1:
            raise ConfigError(f"the pool's experts produce action chunks of different shapes (H, A) {sorted(shapes)}; "
                              f"one engine hands out one kind of chunk")
        self.horizon, self.action_dim = next(iter(shapes)) if shapes else (0, 0)

    @property
    def expert_ids(self) -> list[str]:
        return list(self._owner)

    def _index(self, expert_id: str) -> int:
        try:
            return self._owner[expert_id]
        except KeyError:
            raise UnknownNameError("expert of this backend", expert_id, self._owner) from None

    def part(self, expert_id: str) -> ExpertBackend:
        """The sub-backend serving ``expert_id``."""
        return self.parts[self._index(expert_id)]

    def lane(self, expert_id: str) -> Hashable:
        k = self._index(expert_id)
        return (k, self.parts[k].lane(expert_id))

    def prepare(self, expert_id: str) -> None:
        self.part(expert_id).prepare(expert_id)

    def begin(self, episode_id: str, expert_id: str) -> None:
        k = self._index(expert_id)
        for j, part in enumerate(self.parts):  # the episode's state on another part (a switch) ends
            if j != k:
                part.end(episode_id)
        self.parts[k].begin(episode_id, expert_id)

    def end(self, episode_id: str) -> None:
        for part in self.parts:
            part.end(episode_id)

    def warm(self, texts: Sequence[str]) -> None:
        for part in self.parts:
            part.warm(texts)

    def infer_batch(self, observations: Sequence[Mapping[str, Any]], expert_ids: Sequence[str],
                    episode_ids: Sequence[str] | None = None) -> np.ndarray:
        if len(observations) != len(expert_ids):
            raise InputError(f"{len(observations)} observations for {len(expert_ids)} expert ids")
        rows: dict[int, list[int]] = {}
        for i, e in enumerate(expert_ids):
            rows.setdefault(self._index(e), []).append(i)
        if len(rows) == 1:  # one part (a server's lane): its own errors, unchanged
            (k, idx), = rows.items()
            return self._part_batch(k, idx, observations, expert_ids, episode_ids)
        out = np.zeros((len(observations), self.horizon, self.action_dim), dtype=np.float32) if self.horizon else None
        errors: dict[int, BaseException] = {}
        for k, idx in rows.items():
            try:
                chunks = self._part_batch(k, idx, observations, expert_ids, episode_ids)
            except BatchRowErrors as err:  # some of the part's rows failed alone
                errors.update({idx[j]: e for j, e in err.errors.items()})
                chunks = err.chunks
                if chunks is None:
                    continue
            except Exception as err:  # noqa: BLE001 - the part's rows fail with its own error
                errors.update(dict.fromkeys(idx, err))
                continue
            if out is None:
                out = np.zeros((len(observations), *chunks.shape[1:]), dtype=np.float32)
            if chunks.shape[1:] != out.shape[1:]:
                names = sorted({expert_ids[i] for i in idx})
                errors.update(dict.fromkeys(idx, BackendError(
                    f"expert(s) {names} returned chunks of shape {chunks.shape[1:]}, the pool's others "
                    f"{out.shape[1:]}; every expert of one engine must produce (H, A) alike")))
                continue
            good = [j for j, i in enumerate(idx) if i not in errors]
            out[[idx[j] for j in good]] = chunks[good]
        if errors:
            raise BatchRowErrors(out, errors)
        assert out is not None
        return out

    def _part_batch(self, k: int, idx: list[int], observations: Sequence[Mapping[str, Any]], expert_ids: Sequence[str],
                    episode_ids: Sequence[str] | None) -> np.ndarray:
        part = self.parts[k]
        for i in idx:
            part.check_observation(observations[i])
        eps = [episode_ids[i] for i in idx] if episode_ids is not None else None
        return np.asarray(part.infer_batch([observations[i] for i in idx], [expert_ids[i] for i in idx], eps),
                          dtype=np.float32)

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

    def check_for(self, expert_id: str, obs: Mapping[str, Any]) -> None:
        """``obs`` checked by the part that serves ``expert_id``."""
        self.part(expert_id).check_observation(obs)

    def observation_spec(self) -> dict[str, Any]:
        spec: dict[str, Any] = {}
        for part in self.parts:
            spec.update(part.observation_spec())
        return spec

    def close(self) -> None:
        for part in self.parts:
            part.close()

    def add_experts(self, pool: Any, expert_ids: Sequence[str]) -> None:
        """New adapter experts go to the part of the pool's own backbone, new remote experts to the
        remote experts' part; all or none."""
        from moira.engine.policy_backend import PolicyBackend
        from moira.engine.regime_backend import RegimeBackend
        from moira.errors import ConfigError

        plan: dict[int, list[str]] = {}
        for eid in expert_ids:
            spec = pool[eid]
            if spec.adapter is not None:
                kind = RegimeBackend
            elif spec.policy is not None and spec.policy.kind == "remote":
                kind = PolicyBackend
            else:
                raise ConfigError(f"expert {eid!r} is a {spec.policy.kind if spec.policy else 'policy'} expert: a new one "
                                  f"needs a restart of the server")
            k = next((i for i, p in enumerate(self.parts) if type(p) is kind), None)
            if k is None:
                raise ConfigError(f"expert {eid!r}: this server has no part for its kind yet; restart it to serve it")
            plan.setdefault(k, []).append(eid)
        done: list[tuple[int, list[str]]] = []
        try:
            for k, ids in plan.items():
                self.parts[k].add_experts(pool, ids)
                done.append((k, ids))
        except BaseException:
            for k, ids in done:  # what the other parts took goes again
                self.parts[k].remove_experts(ids)
            raise
        for k, ids in plan.items():
            for eid in ids:
                self._owner[eid] = k

    def remove_experts(self, expert_ids: Sequence[str]) -> None:
        by: dict[int, list[str]] = {}
        for eid in expert_ids:
            by.setdefault(self._index(eid), []).append(eid)
        for k, ids in by.items():
            self.parts[k].remove_experts(ids)
            for eid in ids:
                del self._owner[eid]
