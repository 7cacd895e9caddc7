"""Experts that are ``Policy`` objects (a remote server, a LeRobot policy, a test double).

Each expert is a lane of its own: a server runs it on its own worker, so a slow policy delays only
its own robots. Per episode, a policy is used in one of three ways, by what it offers:

* ``session()`` — a new policy object per episode (``RemotePolicy``: one connection per episode);
  sessions that also have ``submit(obs)`` / ``result()`` are pipelined: every row of a batch is
  sent before the first reply is awaited, so N robots on one remote expert wait one round trip,
  not N;
* ``stateless = True`` — one object serves every episode (``reset`` is never needed);
* otherwise it keeps state for one episode (``reset()`` starts one), so it serves **one episode at
  a time**: a second concurrent episode on it is refused with :class:`ExpertBusyError`, as the
  engine refuses LeRobot policies with an observation history. Give such a policy a ``session()``
  (a copy per episode) or declare ``stateless = True`` where that is true.

A row that fails (its session's server timed out, a chunk of the wrong shape) fails alone: the
others' chunks come back in :class:`BatchRowErrors`, so nothing is sent to a remote twice.

Usage::

    backend = PolicyBackend({"far": RemotePolicy("ws://10.0.0.5:8000", expert_id="far")})
    backend.begin("robot-1", "far")
    backend.infer_batch([obs], ["far"], ["robot-1"])        # (1, H, A)
    backend.end("robot-1")                                  # closes robot-1's connection
"""

from __future__ import annotations

import threading
from collections.abc import Hashable, Mapping, Sequence
from typing import Any

import numpy as np

from moira.engine.backends import Backend, BatchRowErrors
from moira.errors import BackendError, CapacityError, InputError, UnknownNameError
from moira.policies.base import Policy

__all__ = ["ExpertBusyError", "PolicyBackend"]


class ExpertBusyError(CapacityError):
    """A policy that keeps state for one episode is serving another episode."""


class PolicyBackend(Backend):
    """Experts that are ``Policy`` objects, with one policy state per episode.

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
        self._lock = threading.Lock()
        # episode id → (expert id, the object serving it); expert id → the episode holding a
        # one-episode policy.
        self._sessions: dict[str, tuple[str, Any]] = {}
        self._holder: dict[str, str] = {}

    @property
    def expert_ids(self) -> list[str]:
        return list(self.policies)

    def _policy(self, expert_id: str) -> Policy:
        try:
            return self.policies[expert_id]
        except KeyError:
            raise UnknownNameError("expert of this backend", expert_id, self.policies) from None

    def lane(self, expert_id: str) -> Hashable:
        return ("policy", expert_id)

    def prepare(self, expert_id: str) -> None:
        self._policy(expert_id)

    # -- episodes ----------------------------------------------------------------------------------
    def begin(self, episode_id: str, expert_id: str) -> None:
        policy = self._policy(expert_id)
        self.end(episode_id)  # the episode's earlier state (another expert, or the old prompt's)
        session = getattr(policy, "session", None)
        if callable(session):
            obj = session()
        elif getattr(policy, "stateless", False):
            obj = policy
        else:
            with self._lock:
                holder = self._holder.get(expert_id)
                if holder is not None:
                    raise ExpertBusyError(
                        f"expert {expert_id!r} is a policy that keeps state for one episode and is serving episode "
                        f"{holder!r}; it serves one episode at a time (give it a session() method that makes one "
                        f"policy state per episode, or stateless = True if it keeps none)")
                self._holder[expert_id] = episode_id
            policy.reset()
            obj = policy
        with self._lock:
            self._sessions[episode_id] = (expert_id, obj)

    def end(self, episode_id: str) -> None:
        with self._lock:
            held = self._sessions.pop(episode_id, None)
            if held is not None and self._holder.get(held[0]) == episode_id:
                del self._holder[held[0]]
        if held is not None and held[1] is not self.policies.get(held[0]):
            close = getattr(held[1], "close", None)
            if close is not None:
                close()

    def _serving(self, episode_id: str | None, expert_id: str) -> Any:
        """The object serving this row: the episode's own session, or (no episode) the policy.

        Never begins one here: a row whose episode has no state on this expert ended meanwhile (a
        robot gone, the reaper), and beginning it again would leak its session or hold a one-episode
        policy for a dead episode.
        """
        if episode_id is None:
            return self._policy(expert_id)
        with self._lock:
            held = self._sessions.get(episode_id)
        if held is None or held[0] != expert_id:
            raise BackendError(f"episode {episode_id!r} has no state on expert {expert_id!r}: it ended (or was "
                               f"re-routed) before its request was served")
        return held[1]

    # -- serving -------------------------------------------------------------------------------------
    def infer_batch(self, observations: Sequence[Mapping[str, Any]], expert_ids: Sequence[str],
                    episode_ids: Sequence[str] | None = None) -> np.ndarray:
        n = len(observations)
        if len(expert_ids) != n or (episode_ids is not None and len(episode_ids) != n):
            raise InputError(f"{n} observations for {len(expert_ids)} expert ids"
                             + (f" and {len(episode_ids)} episode ids" if episode_ids is not None else ""))
        errors: dict[int, BaseException] = {}
        objs: list[Any] = [None] * n
        for i in range(n):
            try:
                objs[i] = self._serving(episode_ids[i] if episode_ids is not None else None, expert_ids[i])
            except Exception as err:  # noqa: BLE001 - this row fails alone
                errors[i] = err
        replies: list[Any] = [None] * n
        # Pipelined sessions: every request goes out before the first reply is awaited.
        sent = []
        for i, obj in enumerate(objs):
            if i not in errors and hasattr(obj, "submit") and hasattr(obj, "result"):
                try:
                    obj.submit(dict(observations[i]))
                    sent.append(i)
                except Exception as err:  # noqa: BLE001
                    errors[i] = err
        for i in sent:
            try:
                replies[i] = objs[i].result()
            except Exception as err:  # noqa: BLE001
                errors[i] = err
        for i, obj in enumerate(objs):
            if i not in errors and replies[i] is None:
                try:
                    replies[i] = obj.infer(dict(observations[i]))
                except Exception as err:  # noqa: BLE001
                    errors[i] = err
        chunks = self._chunks(replies, expert_ids, errors)
        if errors:
            if len(errors) == n and n == 1:
                raise errors[0]
            raise BatchRowErrors(chunks, errors)
        assert chunks is not None
        return chunks

    def _chunks(self, replies: list[Any], expert_ids: Sequence[str], errors: dict[int, BaseException]) -> np.ndarray | None:
        """Stack the good replies; a reply of another (H, A) than the others' fails its own row."""
        out: np.ndarray | None = None
        for i, reply in enumerate(replies):
            if i in errors:
                continue
            try:
                chunk = np.asarray(reply["actions"], dtype=np.float32)
            except (KeyError, TypeError, ValueError):
                errors[i] = BackendError(f"expert {expert_ids[i]!r} returned no numeric 'actions'")
                continue
            if chunk.ndim != 2 or (self.horizon and chunk.shape != (self.horizon, self.action_dim)):
                want = f"({self.horizon}, {self.action_dim})" if self.horizon else "(H, A)"
                errors[i] = BackendError(f"expert {expert_ids[i]!r} returned an action chunk of shape {chunk.shape}; "
                                         f"this pool's experts return {want}")
                continue
            if not self.horizon:
                self.horizon, self.action_dim = int(chunk.shape[0]), int(chunk.shape[1])
            if out is None:
                out = np.zeros((len(replies), self.horizon, self.action_dim), dtype=np.float32)
            out[i] = chunk
        return out

    def add_experts(self, pool: Any, expert_ids: Sequence[str]) -> None:
        """Add remote experts of ``pool`` (a new remote policy each); other kinds need a restart."""
        from moira.errors import ConfigError
        from moira.policies.remote import RemotePolicy

        new = {}
        for eid in expert_ids:
            ref = pool[eid].policy
            if ref is None or ref.kind != "remote":
                raise ConfigError(f"expert {eid!r} of pool {pool.name!r} is not a remote expert; only remote experts "
                                  f"join a running policy backend (restart the server for the others)")
            new[eid] = RemotePolicy(ref.url, token=ref.token, timeout_s=ref.timeout_s, expert_id=eid)
        with self._lock:
            clash = sorted(set(new) & set(self.policies))
            if clash:
                raise ConfigError(f"expert(s) {clash} are served already")
            self.policies.update(new)

    def remove_experts(self, expert_ids: Sequence[str]) -> None:
        with self._lock:
            gone = [self.policies.pop(eid) for eid in expert_ids if eid in self.policies]
        for p in gone:
            close = getattr(p, "close", None)
            if close is not None:
                close()

    def close(self) -> None:
        with self._lock:
            held = list(self._sessions)
        for eid in held:
            self.end(eid)
        for p in self.policies.values():
            close = getattr(p, "close", None)
            if close is not None:
                close()
