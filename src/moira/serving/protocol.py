"""What callers of a regime see: the ``ServingRegime`` protocol, the handle ``activate`` returns,
and a ``Policy`` over that handle.

**Inputs.** A regime is model-agnostic: ``inputs`` is what the backbone's ``forward`` takes, with a
leading batch dimension on every tensor — either one tensor (``backbone(inputs)``) or a mapping of
keyword arguments (``backbone(**inputs)``; non-tensor values such as ``use_cache=False`` are passed
through unchanged). Tensors are moved to the regime's device. The output is whatever the backbone
returns (a tensor, or a dict / ``ModelOutput`` of tensors with the batch dimension first). A policy
(observation dict → tensors → action chunk) sits on top: see :class:`TensorPolicy`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
import torch

from moira.serving.stats import RegimeStats

if TYPE_CHECKING:
    from moira.serving.base import RegimeBase

Inputs = torch.Tensor | Mapping[str, Any]
Outputs = Any


@runtime_checkable
class ServingRegime(Protocol):
    """How experts are held in memory and made active on the shared backbone."""

    name: str

    @property
    def expert_ids(self) -> list[str]:
        """Experts this regime can serve."""
        ...

    def activate(self, expert_id: str) -> ExpertHandle:
        """Make ``expert_id`` active and return a callable running it.

        Raises:
            UnknownNameError: for an expert the regime does not know.
            AdapterError: when its adapter cannot be loaded; the previously active expert stays active.
        """
        ...

    def infer(self, inputs: Inputs, expert_id: str) -> Outputs:
        """One forward pass of the backbone with ``expert_id``'s adapter (activating it if needed)."""
        ...

    def infer_batch(self, inputs: Inputs, expert_ids: Sequence[str]) -> Outputs:
        """One batch whose sample ``i`` runs with ``expert_ids[i]``; outputs in input order."""
        ...

    def add_expert(self, expert_id: str, adapter: str | Path | None, sha256: str | None = None) -> None:
        """Register one more expert at run time (validated first; a refusal changes nothing).

        ``adapter=None`` serves the bare backbone under ``expert_id``.
        """
        ...

    def stats(self) -> RegimeStats:
        """Memory held and switch timings."""
        ...


class ExpertHandle:
    """The callable ``activate`` returns: runs the backbone with one expert.

    Calling it makes its expert active again if another was activated since (cheap for resident and
    multi-LoRA, a swap for disk-swap), so a handle never silently runs the wrong adapter.
    """

    def __init__(self, regime: RegimeBase, expert_id: str):
        self.regime = regime
        self.expert_id = expert_id

    def __call__(self, inputs: Inputs) -> Outputs:
        return self.regime.infer(inputs, self.expert_id)

    def __repr__(self) -> str:
        return f"ExpertHandle({self.regime.name!r}, {self.expert_id!r})"


class TensorPolicy:
    """A ``Policy`` (``infer(obs)`` / ``reset()``) over an expert handle.

    Args:
        handle: from ``regime.activate(expert_id)``.
        to_inputs: one observation dict → backbone inputs with a batch dimension of 1.
        to_actions: backbone outputs → an (H, A) float32 action chunk.
    """

    def __init__(
        self,
        handle: ExpertHandle,
        to_inputs: Callable[[dict[str, Any]], Inputs],
        to_actions: Callable[[Outputs], np.ndarray],
    ):
        self.handle, self.to_inputs, self.to_actions = handle, to_inputs, to_actions

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        t0 = time.perf_counter()
        out = self.handle(self.to_inputs(obs))
        actions = np.asarray(self.to_actions(out), dtype=np.float32)
        return {"actions": actions, "policy_timing": {"infer_ms": (time.perf_counter() - t0) * 1e3}}

    def reset(self) -> None:
        """Stateless: nothing to forget."""
