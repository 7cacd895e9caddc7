"""Batch plumbing shared by the regimes: batch size, device moves, row selection and reassembly."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from moira.errors import InputError
from moira.serving.protocol import Inputs, Outputs

def batch_size(inputs: Inputs) -> int:
    """The leading dimension of the inputs' tensors."""
    if isinstance(inputs, torch.Tensor):
        return int(inputs.shape[0])
    for v in inputs.values():
        if isinstance(v, torch.Tensor):
            return int(v.shape[0])
    raise InputError("inputs hold no tensor; pass a tensor or a mapping of forward kwargs with batched tensors")


def to_device(inputs: Inputs, device: torch.device) -> Inputs:
    if isinstance(inputs, torch.Tensor):
        return inputs.to(device, non_blocking=True)
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in inputs.items()}


def take(inputs: Inputs, index: torch.Tensor) -> Inputs:
    """Rows ``index`` of every batched tensor."""
    if isinstance(inputs, torch.Tensor):
        return inputs.index_select(0, index.to(inputs.device))
    return {k: (v.index_select(0, index.to(v.device)) if isinstance(v, torch.Tensor) else v) for k, v in inputs.items()}


def scatter(parts: Sequence[tuple[torch.Tensor, Outputs]], n: int) -> Outputs:
    """Reassemble per-group outputs ``[(row_index, output), ...]`` into one batch of ``n`` rows."""
    first = parts[0][1]
    if isinstance(first, torch.Tensor):
        out = first.new_empty((n, *first.shape[1:]))
        for idx, o in parts:
            out.index_copy_(0, idx.to(out.device), o)
        return out
    if isinstance(first, Mapping):
        merged = {}
        for k, v in first.items():
            if isinstance(v, torch.Tensor) and v.dim() > 0 and v.shape[0] == len(parts[0][0]):
                merged[k] = scatter([(idx, o[k]) for idx, o in parts], n)
            elif v is None:
                merged[k] = None
            else:
                raise InputError(
                    f"cannot reassemble output field {k!r} ({type(v).__name__}) of a mixed-expert batch; "
                    f"return batched tensors only (e.g. pass use_cache=False to a transformers model)"
                )
        return type(first)(**merged) if hasattr(first, "to_tuple") else type(first)(merged)
    raise InputError(f"cannot reassemble outputs of type {type(first).__name__}; return a tensor or a dict of tensors")


def groups(expert_ids: Sequence[str]) -> dict[str, list[int]]:
    """Expert id → the batch rows that use it, in first-appearance order."""
    out: dict[str, list[int]] = {}
    for i, e in enumerate(expert_ids):
        out.setdefault(e, []).append(i)
    return out


def call_backbone(module: nn.Module, inputs: Inputs) -> Outputs:
    """``module(inputs)`` for a tensor, ``module(**inputs)`` for a mapping."""
    if isinstance(inputs, torch.Tensor):
        return module(inputs)
    return module(**inputs)
