"""Expert backends: what turns a batch of observations into action chunks for the episode engine.

The engine (``moira.engine.episodes``) knows experts only by id; a backend runs them:

* :class:`RegimeBackend` — experts are adapters on one backbone held by a ``ServingRegime``: one
  ``infer_batch`` call per engine step, whatever mix of experts the batch holds;
* :class:`PolicyBackend` — experts are arbitrary ``Policy`` objects (``infer``/``reset``), run one
  observation at a time (a remote policy server, a LeRobot policy, a test double).

``backend_for_pool(pool)`` builds the backend of a pool's own backbone (today ``metaworld-mlp``)
with the pool's adapters and its bare backbone served through one regime; a pool with LeRobot or
remote experts gets a ``moira.engine.mixed.CompositeBackend`` over one sub-backend per kind.

Usage::

    backend = backend_for_pool(load_pool("metaworld"), regime="multi-lora")
    chunks = backend.infer_batch([obs_a, obs_b], ["mw_push", "mw_grasp"])   # (2, H, A)
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from moira.errors import InputError, UnknownNameError
from moira.policies.base import Policy
from moira.types import OBS_PROMPT, OBS_STATE

#: The expert id under which a pool's bare backbone (no adapter) is served.
BACKBONE_EXPERT = "backbone"


@runtime_checkable
class ExpertBackend(Protocol):
    """Runs experts on batches of observations."""

    #: Action-chunk length H and action dimension A of every expert's output.
    horizon: int
    action_dim: int

    @property
    def expert_ids(self) -> list[str]:
        """The experts this backend can run."""
        ...

    def prepare(self, expert_id: str) -> None:
        """Make ``expert_id`` ready to serve (a regime's ``activate``); the engine times it as the switch."""
        ...

    def infer_batch(self, observations: Sequence[Mapping[str, Any]], expert_ids: Sequence[str]) -> np.ndarray:
        """(B,) observations, sample ``i`` with ``expert_ids[i]`` → (B, H, A) float32 action chunks."""
        ...

    def reset(self, expert_id: str) -> None:
        """An episode of ``expert_id`` starts: forget per-episode state (stateless backends do nothing)."""
        ...

    def check_observation(self, obs: Mapping[str, Any]) -> None:
        """Raise ``InputError`` with a one-line reason when ``obs`` cannot be served."""
        ...

    def observation_spec(self) -> dict[str, Any]:
        """Observation keys → {"shape", "dtype"} (the server's metadata frame)."""
        ...


# -- observations -----------------------------------------------------------------------------------
def check_state(obs: Mapping[str, Any], key: str, dim: int) -> np.ndarray:
    """``obs[key]`` as a finite float32 (dim,) vector, or ``InputError`` saying what is wrong."""
    if not isinstance(obs, Mapping):
        raise InputError(f"an observation must be a dict of arrays, got {type(obs).__name__}")
    if key not in obs:
        raise InputError(f"the observation has no {key!r} (got keys {sorted(map(str, obs))})")
    x = obs[key]
    if isinstance(x, np.ndarray) and x.dtype.kind in "OVcSUM":
        raise InputError(f"{key!r} must hold real numbers, got dtype {x.dtype}")
    try:
        arr = np.asarray(x, dtype=np.float32)
    except (TypeError, ValueError):
        raise InputError(f"{key!r} must be an array of {dim} numbers, got {type(x).__name__}") from None
    if arr.shape != (dim,):
        raise InputError(f"{key!r} must have shape ({dim},), got {tuple(arr.shape)}")
    if not np.isfinite(arr).all():
        raise InputError(f"{key!r} holds NaN or infinite values")
    return arr


class RegimeBackend:
    """Experts that are adapters on one backbone held by a serving regime.

    Args:
        regime: a ``ServingRegime`` (its ``infer_batch`` serves every mixed-expert batch).
        encode: observations → the backbone's batched inputs.
        decode: the backbone's outputs → (B, H, A) float32.
        horizon: H.
        action_dim: A.
        check: one observation → ``InputError`` if it cannot be served (default: no check).
        spec: the observation keys with their shapes and dtypes.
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
    ):
        self.regime, self.encode, self.decode = regime, encode, decode
        self.horizon, self.action_dim = int(horizon), int(action_dim)
        self._check = check
        self._spec = dict(spec or {})

    @property
    def expert_ids(self) -> list[str]:
        return list(self.regime.expert_ids)

    def prepare(self, expert_id: str) -> None:
        self.regime.activate(expert_id)

    def infer_batch(self, observations: Sequence[Mapping[str, Any]], expert_ids: Sequence[str]) -> np.ndarray:
        out = self.decode(self.regime.infer_batch(self.encode(observations), list(expert_ids)))
        return np.asarray(out, dtype=np.float32)

    def reset(self, expert_id: str) -> None:
        """Adapters on a feed-forward backbone keep no per-episode state."""

    def check_observation(self, obs: Mapping[str, Any]) -> None:
        if self._check is not None:
            self._check(obs)

    def observation_spec(self) -> dict[str, Any]:
        return dict(self._spec)

    def close(self) -> None:
        self.regime.close()


class PolicyBackend:
    """Experts that are ``Policy`` objects, run one observation at a time.

    Args:
        policies: expert id → its ``Policy``.
        horizon: H (None: taken from the first chunk a policy returns).
        action_dim: A (None: likewise).
    """

    def __init__(self, policies: Mapping[str, Policy], horizon: int | None = None, action_dim: int | None = None):
        if not policies:
            raise InputError("a PolicyBackend needs at least one expert policy")
        self.policies = dict(policies)
        self.horizon = horizon if horizon is not None else 0
        self.action_dim = action_dim if action_dim is not None else 0

    @property
    def expert_ids(self) -> list[str]:
        return list(self.policies)

    def _policy(self, expert_id: str) -> Policy:
        try:
            return self.policies[expert_id]
        except KeyError:
            raise UnknownNameError("expert of this backend", expert_id, self.policies) from None

    def prepare(self, expert_id: str) -> None:
        self._policy(expert_id)

    def infer_batch(self, observations: Sequence[Mapping[str, Any]], expert_ids: Sequence[str]) -> np.ndarray:
        if len(observations) != len(expert_ids):
            raise InputError(f"{len(observations)} observations for {len(expert_ids)} expert ids")
        chunks = [np.asarray(self._policy(e).infer(dict(o))["actions"], dtype=np.float32)
                  for o, e in zip(observations, expert_ids, strict=True)]
        shapes = {c.shape for c in chunks}
        if len(shapes) != 1 or len(next(iter(shapes))) != 2:
            raise InputError(f"expert policies returned action chunks of shapes {sorted(shapes)}; each must be (H, A), all alike")
        h, a = next(iter(shapes))
        self.horizon, self.action_dim = self.horizon or h, self.action_dim or a
        return np.stack(chunks)

    def reset(self, expert_id: str) -> None:
        self._policy(expert_id).reset()

    def check_observation(self, obs: Mapping[str, Any]) -> None:
        if not isinstance(obs, Mapping):
            raise InputError(f"an observation must be a dict, got {type(obs).__name__}")

    def observation_spec(self) -> dict[str, Any]:
        return {}


# -- the pool's own backbone ------------------------------------------------------------------------
def backend_for_pool(
    pool: Any, regime: str = "multi-lora", device: str = "cpu", encoder: Any = None,
    bare_expert: str | None = BACKBONE_EXPERT, **regime_opts: Any,
) -> RegimeBackend:
    """The backend serving a pool's adapters (and its bare backbone) on the pool's backbone.

    Args:
        pool: an ``ExpertPool`` whose manifest names a backbone with weights (``metaworld-mlp``).
        regime: ``multi-lora`` | ``disk-swap`` | ``resident``.
        device: where forward passes run.
        encoder: the frozen text encoder the backbone conditions on (default: bundled MiniLM).
        bare_expert: the id under which the backbone without any adapter is served (None: not served).
        **regime_opts: regime options (``lru_size`` for disk-swap, ...).

    Raises:
        InputError: the pool names no backbone this function can build.
    """
    from moira.engine.mixed import backend_for_mixed_pool, is_mixed_pool

    if is_mixed_pool(pool):  # LeRobot policies or remote servers beside (or instead of) adapters
        return backend_for_mixed_pool(pool, regime=regime, device=device, encoder=encoder, bare_expert=bare_expert,
                                      **regime_opts)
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
    text = TextCache(encoder)

    def encode(observations: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        states = np.stack([np.asarray(o[OBS_STATE], dtype=np.float32) for o in observations])
        emb = text([str(o[OBS_PROMPT]) for o in observations])
        return {"state": torch.from_numpy(states), "text": torch.from_numpy(emb)}

    def decode(out: Any) -> np.ndarray:
        return out.detach().cpu().numpy()

    def check(obs: Mapping[str, Any]) -> None:
        check_state(obs, OBS_STATE, cfg.state_dim)

    spec = {OBS_STATE: {"shape": [cfg.state_dim], "dtype": "float32"}, OBS_PROMPT: {"shape": [], "dtype": "str"}}
    return RegimeBackend(reg, encode, decode, cfg.horizon, cfg.action_dim, check=check, spec=spec)
