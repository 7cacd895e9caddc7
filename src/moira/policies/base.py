"""The ``Policy`` protocol (openpi's two-method interface).

``infer`` takes one observation dict (keys as in ``moira.types``: ``observation/state``,
``prompt``, images ...) and returns a dict whose ``"actions"`` is an (H, A) float32 action chunk;
it may add ``"policy_timing"`` and other diagnostics. ``reset`` clears per-episode state (action
queues, histories). Behaviour such as action-chunk brokering or recording is added by wrapping a
policy, never by growing this interface.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class Policy(Protocol):
    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """One observation → {"actions": (H, A) float32, ...}."""
        ...

    def reset(self) -> None:
        """Forget per-episode state."""
        ...
