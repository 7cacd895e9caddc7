"""Expert backends: what turns a batch of observations into action chunks for the episode engine.

The engine (``moira.engine.episodes``) knows experts only by id; a backend runs them. Each kind
lives in its own module:

* ``moira.engine.regime_backend.RegimeBackend`` — adapters on one backbone held by a
  ``ServingRegime``: one ``infer_batch`` call per engine step, whatever mix of experts it holds;
* ``moira.engine.policy_backend.PolicyBackend`` — arbitrary ``Policy`` objects (a remote policy
  server, a LeRobot policy, a test double), with one policy state per episode;
* ``moira.engine.lerobot_backend.LeRobotBackend`` — adapters on one LeRobot policy, in a regime;
* ``moira.engine.composite.CompositeBackend`` — several of these as one (a mixed pool).

``moira.engine.pool_backend.backend_for_pool`` builds the right one from a pool manifest.

**Lanes.** Experts of one *lane* can share one ``infer_batch`` call (they run on the same
backbone); experts of different lanes are independent, so a server runs each lane on its own
worker and a slow or hung expert (a remote server) delays only the robots on its lane.

**Episodes.** ``begin(episode, expert)`` is called whenever an episode starts on an expert (or is
re-routed to one: a new prompt is a new episode for the expert too) and ``end(episode)`` when it is
over; a backend that keeps per-episode state (a remote connection, a stateful policy's queues)
keeps one per episode and never lets one robot's episode reset another's.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from moira.errors import BackendError, InputError

__all__ = ["BACKBONE_EXPERT", "LOCAL_LANE", "Backend", "BatchRowErrors", "ExpertBackend", "check_state"]

#: The expert id under which a pool's bare backbone (no adapter) is served.
BACKBONE_EXPERT = "backbone"

#: The lane of a backend whose experts all share one backbone.
LOCAL_LANE = "local"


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

    def lane(self, expert_id: str) -> Hashable:
        """The lane of ``expert_id``: experts of one lane may share an ``infer_batch`` call."""
        ...

    def prepare(self, expert_id: str) -> None:
        """Make ``expert_id`` ready to serve (a regime's ``activate``); the engine times it as the switch."""
        ...

    def begin(self, episode_id: str, expert_id: str) -> None:
        """Episode ``episode_id`` starts on ``expert_id`` (or is re-routed to it): fresh per-episode state."""
        ...

    def end(self, episode_id: str) -> None:
        """Episode ``episode_id`` is over: release its per-episode state (unknown ids are ignored)."""
        ...

    def infer_batch(self, observations: Sequence[Mapping[str, Any]], expert_ids: Sequence[str],
                    episode_ids: Sequence[str] | None = None) -> np.ndarray:
        """(B,) observations, sample ``i`` with ``expert_ids[i]`` for episode ``episode_ids[i]`` →
        (B, H, A) float32 action chunks."""
        ...

    def warm(self, texts: Sequence[str]) -> None:
        """Compute what the experts derive from these instructions (text features) ahead of serving."""
        ...

    def check_observation(self, obs: Mapping[str, Any]) -> None:
        """Raise ``InputError`` with a one-line reason when ``obs`` cannot be served."""
        ...

    def observation_spec(self) -> dict[str, Any]:
        """Observation keys → {"shape", "dtype"} (the server's metadata frame)."""
        ...

    def close(self) -> None:
        """Release what the backend holds."""
        ...

    def add_experts(self, pool: Any, expert_ids: Sequence[str]) -> None:
        """Serve these experts of ``pool`` from now on, all or none (a pool reloaded while serving)."""
        ...

    def remove_experts(self, expert_ids: Sequence[str]) -> None:
        """Stop serving these experts and release what they hold."""
        ...


class Backend:
    """Defaults for an ``ExpertBackend``: one lane, no per-episode state, nothing to warm or close.

    Subclasses set ``horizon`` and ``action_dim`` and implement ``expert_ids`` and ``infer_batch``.
    """

    horizon: int = 0
    action_dim: int = 0

    @property
    def expert_ids(self) -> list[str]:
        raise NotImplementedError

    def lane(self, expert_id: str) -> Hashable:
        return LOCAL_LANE

    def prepare(self, expert_id: str) -> None:
        """Nothing to make ready."""

    def begin(self, episode_id: str, expert_id: str) -> None:
        """No per-episode state."""

    def end(self, episode_id: str) -> None:
        """No per-episode state."""

    def warm(self, texts: Sequence[str]) -> None:
        """Nothing derived from instructions."""

    def check_observation(self, obs: Mapping[str, Any]) -> None:
        if not isinstance(obs, Mapping):
            raise InputError(f"an observation must be a dict, got {type(obs).__name__}")

    def observation_spec(self) -> dict[str, Any]:
        return {}

    def close(self) -> None:
        """Nothing held."""

    def stats(self) -> dict[str, Any] | None:
        """What the backend has to report on the server's ``/healthz`` (None: nothing)."""
        return None

    def add_experts(self, pool: Any, expert_ids: Sequence[str]) -> None:
        """Serve these experts of ``pool`` from now on (a pool grown while serving); all or none.

        Raises:
            ConfigError: this backend cannot take new experts while it runs (restart the server).
        """
        from moira.errors import ConfigError

        raise ConfigError(f"a {type(self).__name__} cannot add experts while it serves ({', '.join(expert_ids)}); "
                          f"restart the server to serve them")

    def remove_experts(self, expert_ids: Sequence[str]) -> None:
        """Stop serving these experts and release what they hold (the inverse of ``add_experts``)."""
        from moira.errors import ConfigError

        raise ConfigError(f"a {type(self).__name__} cannot drop experts while it serves ({', '.join(expert_ids)})")


class BatchRowErrors(BackendError):
    """Some rows of a batch failed; the others were served.

    Attributes:
        chunks: (B, H, A) float32, valid in the rows that did not fail (None if every row failed).
        errors: row index → the exception that row failed with.
    """

    def __init__(self, chunks: np.ndarray | None, errors: Mapping[int, BaseException]):
        self.chunks, self.errors = chunks, dict(errors)
        # Set by ``Engine.run``: the lane's result for the good rows (``Engine.finish``).
        self.result: Any = None
        first = next(iter(self.errors.values()))
        super().__init__(f"{len(self.errors)} of the batch's rows failed; the first: {first}")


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
