"""The ingress's expert backend: each expert's queries go to the Ray Serve expert deployment,
multiplexed by expert id, so they reach a replica that already holds its adapter.

Every expert is a lane of its own (the ingress's scheduler serves each expert's queued episodes in
one call, concurrently with the other experts'); inside a replica, concurrent calls of several
experts are served in one mixed-expert forward pass (``moira.distributed.ray_app``). A call that
fails because its replica died (killed, crashed, being replaced) is sent again, within the expert's
deadline: adapters on a feed-forward backbone keep no state, so a resent query is the same query,
and a robot loses no request while Serve brings the replica back.

Chunk shape and observation checks come from the pool's manifest, so the ingress loads no weights.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Hashable, Mapping, Sequence
from typing import Any

import numpy as np

from moira.engine.backends import Backend, check_state
from moira.errors import BackendError, ConfigError, InputError
from moira.types import OBS_PROMPT, OBS_STATE

__all__ = ["RayExpertBackend"]


class RayExpertBackend(Backend):
    """Experts served by a Ray Serve deployment handle (``ExpertReplica``), one lane per expert.

    Args:
        handle: the expert deployment's ``DeploymentHandle``.
        pool: the ``ExpertPool`` (its adapter experts are the ones served).
        timeout_s: how long one query may take, replica restarts included.
    """

    def __init__(self, handle: Any, pool: Any, timeout_s: float = 10.0):
        bb = pool.manifest.backbone
        if bb is None or bb.kind != "metaworld-mlp":
            raise ConfigError(f"pool {pool.name!r}: the Ray Serve application serves adapters on a metaworld-mlp "
                              f"backbone (got {bb.kind if bb else 'none'!r}); serve other pools with `moira serve`")
        from moira.policies.metaworld_config import MetaWorldMLPConfig

        cfg = MetaWorldMLPConfig(**bb.config)
        self.handle, self.timeout_s = handle, float(timeout_s)
        self.horizon, self.action_dim, self.state_dim = cfg.horizon, cfg.action_dim, cfg.state_dim
        self._ids = [e.id for e in pool if e.adapter is not None]
        self._lock = threading.Lock()
        # Replica id → what its answers said: requests, hits (the expert was loaded when the call
        # arrived), adapter loads so far, the adapters it holds.
        self._replicas: dict[str, dict[str, Any]] = {}
        self.retries = 0

    @property
    def expert_ids(self) -> list[str]:
        return list(self._ids)

    def lane(self, expert_id: str) -> Hashable:
        return ("ray", expert_id)

    def check_observation(self, obs: Mapping[str, Any]) -> None:
        check_state(obs, OBS_STATE, self.state_dim)

    def observation_spec(self) -> dict[str, Any]:
        return {OBS_STATE: {"shape": [self.state_dim], "dtype": "float32"}, OBS_PROMPT: {"shape": [], "dtype": "str"}}

    def infer_batch(self, observations: Sequence[Mapping[str, Any]], expert_ids: Sequence[str],
                    episode_ids: Sequence[str] | None = None) -> np.ndarray:
        if len(observations) != len(expert_ids):
            raise InputError(f"{len(observations)} observations for {len(expert_ids)} expert ids")
        out = np.empty((len(observations), self.horizon, self.action_dim), dtype=np.float32)
        rows: dict[str, list[int]] = {}
        for i, e in enumerate(expert_ids):
            rows.setdefault(e, []).append(i)
        for e, idx in rows.items():  # one expert per lane: normally one call
            payload = [{OBS_STATE: np.asarray(observations[i][OBS_STATE], np.float32),
                        OBS_PROMPT: str(observations[i][OBS_PROMPT])} for i in idx]
            out[idx] = self._call(e, payload)
        return out

    def _call(self, expert_id: str, payload: list[dict[str, Any]]) -> np.ndarray:
        from ray import exceptions as rx

        deadline = time.monotonic() + self.timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BackendError(f"expert {expert_id!r}: no replica answered within {self.timeout_s:g} s")
            try:
                resp = self.handle.options(multiplexed_model_id=expert_id).infer.remote(payload)
                reply = resp.result(timeout_s=left)
            except (rx.ActorDiedError, rx.ActorUnavailableError, rx.RayActorError):
                # The replica went away mid-call: Serve replaces it; the same stateless query is sent again.
                with self._lock:
                    self.retries += 1
                time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))
                continue
            except (TimeoutError, rx.GetTimeoutError):
                raise BackendError(f"expert {expert_id!r}: no replica answered within {self.timeout_s:g} s") from None
            except rx.RayTaskError as err:  # the replica raised: the expert's own failure
                cause = err.cause if getattr(err, "cause", None) is not None else err
                raise BackendError(f"expert {expert_id!r} failed on its replica: {cause}") from None
            break
        self._record(reply, len(payload))
        chunks = np.asarray(reply["chunks"], dtype=np.float32)
        if chunks.shape != (len(payload), self.horizon, self.action_dim):
            raise BackendError(f"expert {expert_id!r} returned chunks of shape {chunks.shape}; "
                               f"expected {(len(payload), self.horizon, self.action_dim)}")
        return chunks

    def _record(self, reply: Mapping[str, Any], n: int) -> None:
        with self._lock:
            r = self._replicas.setdefault(str(reply["replica"]), {"requests": 0, "hits": 0})
            r["requests"] += n
            r["hits"] += n if reply["hit"] else 0
            r["loads"], r["loaded"] = int(reply["loads"]), list(reply["loaded"])

    def stats(self) -> dict[str, Any]:
        """Per replica: requests, the share that found their expert loaded, adapter loads, adapters held."""
        with self._lock:
            reps = {k: dict(v) for k, v in self._replicas.items()}
            retries = self.retries
        total = sum(r["requests"] for r in reps.values())
        hits = sum(r["hits"] for r in reps.values())
        return {"replicas": reps, "requests": total, "hit_share": hits / total if total else None, "retries": retries}
