"""How the disk-swap regime installs an adapter: swap slots in the backbone's layers, and per adapter
a plan of where its factors lie in the packed file.

A swap must cost about one raw read of the file, so installing the bytes is a handful of attribute
writes: the factors of all layers whose A (or B) matrices are evenly spaced in the file share one
strided view into the packed buffer, and a layer keeps a reference and an index into that view.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from moira.serving.adapters import AdapterLayout, tensor_view
from moira.serving.packed import TensorEntry


class Factors:
    """The active adapter's factors at one layer, a plain object so that a swap is a few attribute
    writes (``nn.Module.__setattr__`` costs microseconds per write).

    ``a`` and ``b`` are stacks of same-shaped factors (views into the packed file, one strided view
    for all layers whose factors are evenly spaced in it) and ``ia`` / ``ib`` this layer's index in
    them: a swap then creates a handful of views instead of two per layer.
    """

    __slots__ = ("a", "b", "ia", "ib", "scaling")

    def __init__(self) -> None:
        # (n, r, in) and (n, out, r) stacks in PEFT's layout, or None when no adapter targets the layer.
        self.a: torch.Tensor | None = None
        self.b: torch.Tensor | None = None
        self.ia = self.ib = 0
        self.scaling = 0.0


class SwapLoraLinear(nn.Module):
    """An ``nn.Linear`` plus at most one adapter's factors, set by reference."""

    def __init__(self, base: nn.Linear):
        super().__init__()
        self.base = base
        self.factors = Factors()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.base(x)
        f = self.factors
        if f.a is None:
            return y
        return y + F.linear(F.linear(x, f.a[f.ia]), f.b[f.ib]) * f.scaling  # PEFT: lora_B(lora_A(x)) * scaling


@dataclass(frozen=True)
class ViewGroup:
    """Same-shaped factors evenly spaced in the file: one strided view serves them all."""

    # (n, rows, cols) of the view, its strides and its start, in elements of the plan's dtype.
    shape: tuple[int, int, int]
    stride: tuple[int, int, int]
    offset: int
    # (factors, index) of the layers reading their A (or B) from this view.
    a_members: tuple[tuple[Factors, int], ...]
    b_members: tuple[tuple[Factors, int], ...]


@dataclass(frozen=True)
class SwapPlan:
    """How to install one adapter: where its factors lie in the packed file, grouped into views."""

    # Strided views to create (fast path: one dtype, aligned), else empty.
    groups: tuple[ViewGroup, ...]
    # Slow path (mixed dtypes, unaligned data): (factors, a entry, b entry, dtype) per layer.
    singles: tuple[tuple[Factors, TensorEntry, TensorEntry, torch.dtype], ...]
    # (factors, scaling) per targeted layer.
    scales: tuple[tuple[Factors, float], ...]
    # Layers the adapter does not target (cleared at install).
    clears: tuple[Factors, ...]
    # dtype of the fast path's views (None: slow path).
    dtype: torch.dtype | None


def _runs(items: list[tuple[int, Factors]]) -> list[list[tuple[int, Factors]]]:
    """Split (start, factors) sorted by start into maximal runs with constant spacing."""
    runs: list[list[tuple[int, Factors]]] = []
    for item in items:
        run = runs[-1] if runs else None
        if run is not None and (len(run) == 1 or item[0] - run[-1][0] == run[1][0] - run[0][0]):
            run.append(item)
        else:
            runs.append([item])
    return runs


def make_plan(layout: AdapterLayout, layers: dict[str, SwapLoraLinear]) -> SwapPlan:
    targeted = {m.module for m in layout.modules}
    clears = tuple(layer.factors for name, layer in layers.items() if name not in targeted)
    scales = tuple((layers[m.module].factors, m.scaling) for m in layout.modules)
    dtypes = {layers[m.module].base.weight.dtype for m in layout.modules}
    one = dtypes.pop() if len(dtypes) == 1 else None
    entries = [e for m in layout.modules for e in (m.a, m.b)]
    if one is None or layout.file_bytes % one.itemsize or any(e.dtype != one or e.start % one.itemsize for e in entries):
        singles = tuple(
            (layers[m.module].factors, m.a, m.b, layers[m.module].base.weight.dtype) for m in layout.modules
        )
        return SwapPlan((), singles, scales, clears, None)
    size = one.itemsize
    # The same module of every layer ("layers.#.self_attn.q_proj") is evenly spaced in a PEFT file.
    by_kind: dict[tuple[str, str, tuple[int, ...]], list[tuple[int, Factors]]] = {}
    for m in layout.modules:
        f = layers[m.module].factors
        kind = re.sub(r"\.\d+(?=\.|$)", ".#", m.module)
        by_kind.setdefault(("a", kind, m.a.shape), []).append((m.a.start // size, f))
        by_kind.setdefault(("b", kind, m.b.shape), []).append((m.b.start // size, f))
    groups = []
    for (which, _, shape), items in by_kind.items():
        for run in _runs(sorted(items, key=lambda t: t[0])):
            step = run[1][0] - run[0][0] if len(run) > 1 else shape[0] * shape[1]
            members = tuple((f, i) for i, (_, f) in enumerate(run))
            groups.append(
                ViewGroup(
                    (len(run), shape[0], shape[1]), (step, shape[1], 1), run[0][0],
                    members if which == "a" else (), members if which == "b" else (),
                )
            )  # fmt: skip
    return SwapPlan(tuple(groups), (), scales, clears, one)


def apply_plan(plan: SwapPlan, packed: torch.Tensor, nbytes: int) -> None:
    """Point every layer at its factors inside ``packed`` (a uint8 buffer holding the file's
    ``nbytes`` bytes, on the backbone's device); layers the adapter does not target are cleared."""
    for f in plan.clears:
        f.a = f.b = None
    if plan.dtype is not None:
        flat = packed[:nbytes].view(plan.dtype)
        for g in plan.groups:
            view = flat.as_strided(g.shape, g.stride, g.offset)
            for f, i in g.a_members:
                f.a, f.ia = view, i
            for f, i in g.b_members:
                f.b, f.ib = view, i
    else:
        for f, ea, eb, dtype in plan.singles:
            f.a, f.b = tensor_view(packed, ea, dtype)[None], tensor_view(packed, eb, dtype)[None]
            f.ia = f.ib = 0
    for f, scaling in plan.scales:
        f.scaling = scaling


def clear_all(layers: dict[str, SwapLoraLinear]) -> None:
    """No adapter at any layer: the backbone alone."""
    for layer in layers.values():
        f = layer.factors
        f.a = f.b = None
        f.scaling = 0.0
