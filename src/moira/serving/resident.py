"""``resident``: every expert fully instantiated — its adapter merged into its own backbone copy.

The fastest forward pass (no LoRA arithmetic at all) and a switch that is a dictionary lookup, paid
for with one whole backbone of memory per expert: this is the regime the paper's memory argument
is against. A mixed-expert batch runs one forward per expert group.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from moira.serving.adapters import AdapterLayout, read_packed, tensor_view
from moira.serving.base import Inputs, Outputs, RegimeBase, call_backbone, register_regime


@register_regime("resident")
class ResidentRegime(RegimeBase):
    """One merged backbone copy per expert.

    Args:
        backbone: the base model; deep-copied per expert and left untouched.
        adapters: expert id → PEFT adapter folder (None: an unmerged copy, the bare backbone).
        device: where the copies live.
        checksums: expert id → sha256 of the weights file.
    """

    def __init__(
        self,
        backbone: nn.Module,
        adapters: Mapping[str, str | Path | None],
        device: str | torch.device = "cpu",
        checksums: Mapping[str, str | None] | None = None,
    ):
        super().__init__(backbone, adapters, device=device, checksums=checksums)
        # The caller's backbone, kept to make further copies (add_expert); the caller owns it, so
        # resident_bytes counts only the merged copies.
        self._template = backbone
        self.models: dict[str, nn.Module] = {}
        for eid, lay in self.layouts.items():
            self.models[eid] = self._merged_copy(lay)

    def _merged_copy(self, layout: AdapterLayout | None) -> nn.Module:
        model = copy.deepcopy(self._template).to(self.device).eval()
        if layout is None:
            return model  # the bare backbone: nothing to merge
        buf = read_packed(layout)
        with torch.no_grad():
            for m in layout.modules:
                layer = model.get_submodule(m.module)
                w = layer.weight
                a = tensor_view(buf, m.a, w.dtype).to(self.device)
                b = tensor_view(buf, m.b, w.dtype).to(self.device)
                w.add_(b @ a, alpha=m.scaling)  # PEFT's merge: W + scaling * B @ A
        return model

    def _register(self, expert_id: str, layout: AdapterLayout | None) -> None:
        self.models[expert_id] = self._merged_copy(layout)

    def _unregister(self, expert_id: str) -> None:
        del self.models[expert_id]

    def _install(self, expert_id: str) -> None:
        pass  # every expert is already in memory; the active id selects the copy

    def _forward(self, inputs: Inputs) -> Outputs:
        return call_backbone(self.models[self.active], inputs)

    def module_for(self, expert_id: str) -> nn.Module:
        """The merged model of one expert (e.g. to export it)."""
        self._check_known(expert_id)
        return self.models[expert_id]

    def _held_objects(self) -> list[Any]:
        # The template stays with the caller; the regime's own memory is its copies.
        return list(self.models.values())

    def _close(self) -> None:
        self.models.clear()
