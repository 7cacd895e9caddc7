"""The serving benchmark's two backbones and their adapters.

* ``metaworld-mlp``: the shipped Meta-World pool (``load_pool("metaworld")``): its trained backbone
  and its rank-16 PEFT adapters. Where K exceeds the five shipped experts, the shipped adapter
  folders are copied under new ids (byte-identical files, so every switch still reads a file and
  every slot holds real trained weights).
* ``smollm2-135m``: the bundled SmolLM2-135M as a transformer trunk, with random rank-16 PEFT
  adapters on q/k/v/o written by PEFT (no trained adapters exist for it).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from moira.testing.serving import AdapterSpec, write_random_adapters

BACKBONES = ("metaworld-mlp", "smollm2-135m")


@dataclass
class Backbone:
    """One backbone with ``k_max`` adapter folders and a way to make inputs of any batch size."""

    name: str
    module: nn.Module
    # expert id → PEFT adapter folder, ``k_max`` of them (the first K serve the rows with K adapters).
    adapters: dict[str, Path]
    # batch size → forward inputs (a mapping of tensors with that leading dimension).
    inputs_for: Any
    # Where the adapters come from, for the result file.
    adapter_source: str
    # LoRA rank of the adapters.
    rank: int


def _with_copies(shipped: dict[str, Path], k: int, root: Path) -> dict[str, Path]:
    """``k`` adapters: the shipped ones, then copies of them under new ids (``<id>~2``, ...)."""
    out = dict(list(shipped.items())[:k])
    items = list(shipped.items())
    i = 0
    while len(out) < k:
        eid, path = items[i % len(items)]
        new = f"{eid}~{i // len(items) + 2}"
        dst = root / new
        if not dst.exists():
            shutil.copytree(path, dst)
        out[new] = dst
        i += 1
    return out


def metaworld_backbone(k_max: int, tmp: Path, seed: int = 0) -> Backbone:
    """The shipped Meta-World pool's backbone and adapters (copied beyond the shipped count)."""
    import json

    from moira.experts import load_pool
    from moira.policies.metaworld_mlp import load_backbone

    pool = load_pool("metaworld")
    bb = pool.manifest.backbone
    path = pool.root / bb.path if pool.root is not None else Path(bb.path)
    net = load_backbone(path, bb.config, bb.sha256)
    shipped = {e.id: pool.adapter_path(e.id) for e in pool if e.adapter is not None}
    shipped = {k: v for k, v in shipped.items() if v is not None}
    ranks = {json.loads((p / "adapter_config.json").read_text())["r"] for p in shipped.values()}
    root = tmp / "metaworld-copies"
    root.mkdir(parents=True, exist_ok=True)
    adapters = _with_copies(shipped, k_max, root)
    cfg = net.config

    def inputs_for(batch: int) -> dict[str, torch.Tensor]:
        g = torch.Generator().manual_seed(seed + batch)
        return {"state": torch.randn(batch, cfg.state_dim, generator=g), "text": torch.randn(batch, cfg.text_dim, generator=g)}

    source = f"shipped metaworld pool ({len(shipped)} adapters" + (
        f"; K > {len(shipped)} repeats them as file copies under new ids)" if k_max > len(shipped) else ")"
    )
    return Backbone("metaworld-mlp", net.eval(), adapters, inputs_for, source, max(ranks))


def smollm2_backbone(k_max: int, tmp: Path, rank: int = 16, tokens: int = 16, seed: int = 0) -> Backbone:
    """SmolLM2-135M with ``k_max`` random PEFT adapters of rank ``rank`` on q/k/v/o."""
    from moira.policies.lm_backbone import SMOLLM2_LORA_TARGETS, lm_inputs, load_smollm2

    model = load_smollm2()
    specs = [AdapterSpec(r=rank, alpha=2 * rank, targets=SMOLLM2_LORA_TARGETS, seed=seed + i, std=0.02) for i in range(k_max)]
    adapters = write_random_adapters(model, tmp / "smollm2-135m", specs)
    vocab = model.config.vocab_size

    def inputs_for(batch: int) -> dict[str, Any]:
        return lm_inputs(batch, tokens, vocab=vocab, seed=seed + batch)

    return Backbone(
        "smollm2-135m", model, adapters, inputs_for, f"random PEFT adapters (rank {rank}, q/k/v/o)", rank
    )


def make_backbone(name: str, k_max: int, tmp: Path, cfg: Any) -> Backbone:
    """Build one of :data:`BACKBONES` with ``k_max`` adapters."""
    if name == "metaworld-mlp":
        return metaworld_backbone(k_max, tmp, seed=cfg.seed)
    return smollm2_backbone(k_max, tmp, rank=cfg.lm_rank, tokens=cfg.lm_tokens, seed=cfg.seed)
