"""``multi-lora``: one backbone, every adapter resident, switching by reference, mixed batches fused.

Each targeted ``nn.Linear`` is wrapped by a :class:`MultiLoraLinear` that holds the A and B factors
of *all* adapters stacked, ranks zero-padded to the largest (zero rows and columns add exact zeros,
so padding does not change results), and a per-adapter scaling (alpha / r, or alpha / sqrt(r) for
rsLoRA). All wrappers share one :class:`Selector`:

* a switch sets ``selector.index`` — one attribute, whatever the number of adapters;
* a mixed-expert batch runs *sorted by adapter* (inputs gathered once, outputs scattered back once)
  with ``selector.groups`` set: each group is then a contiguous run of rows, padded to the largest
  group, (U groups x G rows). Every wrapper computes ``bmm(bmm(x_g, A[slots]), B[slots])`` (scaling
  folded into B) for all U adapters at once — on views of its input, added in place with
  ``baddbmm_``, when the groups are equal in size, through a padding gather otherwise; the factors
  are read in place when the batch's adapters sit in consecutive slots, gathered otherwise. One
  forward pass for the whole batch, with exactly the LoRA FLOPs of the rows (plus padding), in the
  spirit of Punica's SGMV / S-LoRA's MBGMM, written with ``index_select`` + ``torch.bmm`` instead of
  custom kernels and without a Python loop over sub-batches. (Gathering A and B per *sample*
  instead would copy B x in x r weights per layer, which costs more than the LoRA product itself
  for short inputs.)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from moira.serving.adapters import AdapterLayout, read_packed, tensor_view
from moira.serving.base import (
    Inputs,
    Outputs,
    RegimeBase,
    call_backbone,
    register_regime,
    to_device,
)
from moira.serving.tensor_batches import scatter, take


class Groups:
    """A mixed batch's rows sorted by adapter, and how the layers see them (computed once per batch).

    ``infer_batch`` runs the backbone on the batch *sorted by adapter* (one gather of the inputs,
    one scatter of the outputs), so inside the layers every group is a contiguous run of rows. When
    the groups are equal in size the layers read them as (U, G*T, in) views and add the LoRA term
    in place (``baddbmm_``): no gather at all per layer. Otherwise each layer pads the groups to the
    largest one with a gather and reads the result back with another. The index arithmetic runs in
    numpy: a dozen tiny array operations, where torch's per-call cost showed on a ~1 ms MLP forward.

    Args:
        rows: adapter slot of every sample, in batch order.
        device: where the index tensors go.
    """

    __slots__ = ("first_slot", "gather", "in_order", "inverse", "n_groups", "order", "size", "slots")

    def __init__(self, rows: Sequence[int], device: torch.device):
        r = np.asarray(rows, dtype=np.int64)
        n = r.size
        order = np.argsort(r, kind="stable")  # batch row of every sorted position
        slots, starts, counts = np.unique(r[order], return_index=True, return_counts=True)
        self.n_groups, self.size = int(slots.size), int(counts.max())
        # True when the batch already comes sorted (no gather of the inputs, no scatter of the outputs).
        self.in_order = bool(np.array_equal(order, np.arange(n)))
        self.order = torch.from_numpy(order).to(device, non_blocking=True)
        # (U,) adapter slot of every group.
        self.slots = torch.from_numpy(slots).to(device, non_blocking=True)
        # The first slot when the groups' slots are consecutive (the factors are then a view), else None.
        self.first_slot = int(slots[0]) if int(slots[-1]) - int(slots[0]) == self.n_groups - 1 else None
        if self.n_groups * self.size == n:  # equal groups: the sorted rows are the padded layout
            self.gather = self.inverse = None
            return
        group = np.repeat(np.arange(self.n_groups), counts)  # group of each sorted row
        padded = group * self.size + (np.arange(n) - starts[group])  # its padded position
        # Padding repeats the group's first member; those positions are never read back.
        gather = np.repeat(starts, self.size)
        gather[padded] = np.arange(n)
        # (U*G,) sorted row of every padded group position; (B,) padded position of every sorted row.
        self.gather: torch.Tensor | None = torch.from_numpy(gather).to(device, non_blocking=True)
        self.inverse: torch.Tensor | None = torch.from_numpy(padded).to(device, non_blocking=True)


class Selector:
    """The adapter choice every wrapper of one regime reads (shared, so a switch is one assignment)."""

    __slots__ = ("groups", "index")

    def __init__(self) -> None:
        # Slot of the active adapter for the whole batch, or None: the plain backbone.
        self.index: int | None = None
        # Per-sample adapters of a mixed batch; overrides ``index`` while set.
        self.groups: Groups | None = None


class MultiLoraLinear(nn.Module):
    """An ``nn.Linear`` plus the stacked LoRA factors of N adapters.

    Args:
        base: the wrapped layer (its weights are shared, not copied).
        selector: the regime's shared adapter choice.
        n: number of adapter slots.
        rank: the padded rank (largest rank of any adapter at this layer).
    """

    def __init__(self, base: nn.Linear, selector: Selector, n: int, rank: int):
        super().__init__()
        self.base = base
        # The same layer's parameter dict as a plain attribute: ``self.base.weight`` goes through
        # two ``nn.Module.__getattr__`` calls, microseconds that add up over 120 layers per step.
        object.__setattr__(self, "_base_params", base._parameters)
        self.selector = selector
        w = base.weight
        # A stored transposed, (N, in, r), and B as (N, r, out) with the adapter's scaling folded in:
        # x @ A @ B with no transposes or scaling at run time.
        self.register_buffer("lora_a", torch.zeros(n, base.in_features, rank, dtype=w.dtype, device=w.device))
        self.register_buffer("lora_b", torch.zeros(n, rank, base.out_features, dtype=w.dtype, device=w.device))
        # Per slot: the real rank at this layer (0: the adapter does not target it) and its scaling.
        self.ranks: list[int] = [0] * n
        self.scales: list[float] = [0.0] * n
        # Per slot, the (in, r) and (out-side) views of its real rank, or None (rank 0), made once:
        # slicing them in every forward cost more than the LoRA product itself on short inputs.
        # Rebuilt whenever the stacked buffers are replaced (grow, or a move with ``.to()``).
        self._views: list[tuple[torch.Tensor, torch.Tensor] | None] = []
        self._views_of: tuple[torch.Tensor, torch.Tensor] | None = None

    def set_slot(self, i: int, a: torch.Tensor, b: torch.Tensor, scaling: float) -> None:
        """Copy one adapter's PEFT-layout factors (a: (r, in), b: (out, r)) into slot ``i``."""
        r = a.shape[0]
        self.lora_a[i].zero_()
        self.lora_b[i].zero_()
        self.lora_a[i, :, :r].copy_(a.t())
        self.lora_b[i, :r, :].copy_(b.t() * scaling)
        self.ranks[i], self.scales[i] = r, float(scaling)
        self._views_of = None

    def clear_slot(self, i: int) -> None:
        """Zero slot ``i`` (a removed adapter): it adds nothing until it is filled again."""
        self.lora_a[i].zero_()
        self.lora_b[i].zero_()
        self.ranks[i], self.scales[i] = 0, 0.0
        self._views_of = None

    def grow(self, n: int, rank: int) -> None:
        """Enlarge to ``n`` slots and padded rank ``rank`` (existing slots keep their values)."""
        n0, _, r0 = self.lora_a.shape
        if n == n0 and rank == r0:
            return
        a = self.lora_a.new_zeros(n, self.base.in_features, max(rank, r0))
        b = self.lora_b.new_zeros(n, max(rank, r0), self.base.out_features)
        a[:n0, :, :r0] = self.lora_a
        b[:n0, :r0, :] = self.lora_b
        self.lora_a, self.lora_b = a, b
        self.ranks += [0] * (n - n0)
        self.scales += [0.0] * (n - n0)

    def _slot_views(self) -> list[tuple[torch.Tensor, torch.Tensor] | None]:
        a, b = self._buffers["lora_a"], self._buffers["lora_b"]
        src = self._views_of
        if src is None or src[0] is not a or src[1] is not b:
            self._views = [(a[i, :, :r], b[i, :r, :]) if r else None for i, r in enumerate(self.ranks)]
            self._views_of = (a, b)
        return self._views

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p = self._base_params
        y = F.linear(x, p["weight"], p.get("bias"))
        g = self.selector.groups
        if g is not None:  # rows arrive sorted by adapter (see Groups)
            n = x.shape[0]
            xb = x.reshape(n, -1, x.shape[-1])  # (B, T, in): per-sample adapter on dim 0
            t = xb.shape[1]
            if g.first_slot is not None:  # consecutive slots: the stacked factors in place
                a = self.lora_a.narrow(0, g.first_slot, g.n_groups)  # (U, in, r)
                b = self.lora_b.narrow(0, g.first_slot, g.n_groups)  # (U, r, out); scaling folded into B
            else:
                a = self.lora_a.index_select(0, g.slots)
                b = self.lora_b.index_select(0, g.slots)
            if g.gather is None:  # equal groups: views in, the update lands in y in place
                xa = torch.bmm(xb.view(g.n_groups, g.size * t, -1), a)
                y.view(g.n_groups, g.size * t, -1).baddbmm_(xa, b)
                return y
            xg = xb.index_select(0, g.gather).view(g.n_groups, g.size * t, -1)  # (U, G*T, in)
            d = torch.bmm(torch.bmm(xg, a), b).view(g.n_groups * g.size, t, -1)
            return y.add_(d.index_select(0, g.inverse).view(y.shape))  # back to sorted row order
        i = self.selector.index
        if i is None:
            return y
        ab = self._slot_views()[i]
        if ab is None:
            return y
        # y += (x A) B in place, as one addmm: no temporary for the LoRA term, no separate add.
        x2 = x.reshape(-1, x.shape[-1])
        y.view(-1, y.shape[-1]).addmm_(x2.mm(ab[0]), ab[1])
        return y

    def extra_repr(self) -> str:
        n, _, r = self.lora_a.shape
        return f"adapters={n}, padded_rank={r}"


def set_submodule(root: nn.Module, name: str, new: nn.Module) -> None:
    """Replace the module at dotted ``name`` inside ``root``."""
    parent_name, _, child = name.rpartition(".")
    parent = root.get_submodule(parent_name) if parent_name else root
    setattr(parent, child, new)


@register_regime("multi-lora")
class MultiLoraRegime(RegimeBase):
    """One backbone with every adapter stacked in its layers; see the module docstring.

    Args:
        backbone: wrapped in place (targeted ``nn.Linear`` modules replaced; weights shared).
        adapters: expert id → PEFT adapter folder (None: the bare backbone, a slot of zero factors).
        device: where the backbone and the stacked adapters live.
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
        self.backbone = backbone.to(self.device).eval()
        self.selector = Selector()
        # The last mixed batch's grouping, keyed by its slot of every row: a fleet's batch keeps its
        # composition from step to step (it changes when an episode starts or ends), and building
        # the grouping costs a tenth of a ~1 ms MLP step once caches are cold.
        self._last_groups: tuple[tuple[int, ...], Groups] | None = None
        self.slots: dict[str, int] = {}
        # Slots of removed experts (zeros), reused by the next registration.
        self._free: list[int] = []
        self.layers: dict[str, MultiLoraLinear] = {}
        self._originals: dict[str, nn.Linear] = {}
        n = len(self.layouts)
        ranks: dict[str, int] = {}
        for lay in self.layouts.values():
            for m in lay.modules if lay is not None else ():
                ranks[m.module] = max(ranks.get(m.module, 0), m.rank)
        for name, r in ranks.items():
            self._wrap(name, n, r)
        for i, (eid, lay) in enumerate(self.layouts.items()):
            if lay is not None:  # the bare backbone's slot stays zero: rank 0 at every layer
                self._fill(i, lay)
            self.slots[eid] = i

    def _wrap(self, name: str, n: int, rank: int) -> None:
        base = self.backbone.get_submodule(name)
        layer = MultiLoraLinear(base, self.selector, n, rank)
        set_submodule(self.backbone, name, layer)
        self._originals[name] = base
        self.layers[name] = layer

    def _fill(self, slot: int, layout: AdapterLayout) -> None:
        buf = read_packed(layout)  # one read of the whole file; tensors are views into it
        for m in layout.modules:
            layer = self.layers[m.module]
            dtype = layer.lora_a.dtype
            a = tensor_view(buf, m.a, dtype).to(self.device)
            b = tensor_view(buf, m.b, dtype).to(self.device)
            layer.set_slot(slot, a, b, m.scaling)

    def _register(self, expert_id: str, layout: AdapterLayout | None) -> None:
        # A slot freed by a removed expert is reused (it holds zeros); else the stacks grow by one.
        slot = self._free.pop() if self._free else len(self.slots)
        n = max(len(self.slots) + len(self._free) + 1, slot + 1)
        modules = layout.modules if layout is not None else ()  # None: the bare backbone, zeros
        for m in modules:
            if m.module not in self.layers:
                self._wrap(m.module, n, m.rank)
        for name, layer in self.layers.items():
            need = next((m.rank for m in modules if m.module == name), 0)
            layer.grow(max(n, layer.lora_a.shape[0]), max(need, layer.lora_a.shape[2]))
        if layout is not None:
            self._fill(slot, layout)
        self.slots[expert_id] = slot

    def _unregister(self, expert_id: str) -> None:
        slot = self.slots.pop(expert_id)
        for layer in self.layers.values():
            layer.clear_slot(slot)
        self._free.append(slot)
        if self.selector.index == slot:
            self.selector.index = None
        self._last_groups = None

    def _install(self, expert_id: str) -> None:
        self.selector.index = self.slots[expert_id]

    def _forward(self, inputs: Inputs) -> Outputs:
        return call_backbone(self.backbone, inputs)

    def infer_batch(self, inputs: Inputs, expert_ids: Sequence[str]) -> Outputs:
        """One forward pass; sample ``i`` uses ``expert_ids[i]``'s adapter.

        The batch runs sorted by adapter (inputs gathered once, outputs scattered back once; see
        :class:`Groups`), so every output field must be a batched tensor or None, as in the other
        regimes (pass ``use_cache=False`` to a transformers model).
        """
        n, distinct = self._batch_groups(inputs, expert_ids)
        if len(distinct) == 1:
            return self.infer(inputs, expert_ids[0])
        slots = self.slots
        with self._lock, torch.inference_mode():
            rows = tuple(slots[e] for e in expert_ids)
            last = self._last_groups
            if last is not None and last[0] == rows:
                g = last[1]
            else:
                g = Groups(rows, self.device)
                self._last_groups = (rows, g)
            inputs = to_device(inputs, self.device)
            if not g.in_order:
                inputs = take(inputs, g.order)
            self.selector.groups = g
            try:
                out = call_backbone(self.backbone, inputs)
            finally:
                self.selector.groups = None
            return out if g.in_order else scatter([(g.order, out)], n)

    def _held_objects(self) -> list[Any]:
        return [self.backbone]

    def _extra_stats(self) -> dict[str, Any]:
        padded = max((layer.lora_a.shape[2] for layer in self.layers.values()), default=0)
        return {"wrapped_layers": len(self.layers), "padded_rank": padded}

    def _close(self) -> None:
        """Put the original ``nn.Linear`` modules back; the regime is unusable afterwards."""
        for name, base in self._originals.items():
            set_submodule(self.backbone, name, base)
        self._originals.clear()
        self.layers.clear()
        self.selector.index = None
