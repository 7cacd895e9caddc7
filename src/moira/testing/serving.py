"""Test doubles for serving: a tiny MLP backbone and genuine PEFT adapter files with random weights.

The adapters are written by PEFT itself (``get_peft_model`` + ``save_pretrained``), so tests and the
benchmark exercise real PEFT files. ``lora_B`` is randomised too: PEFT initialises it to zero, which
would make every adapter a no-op and every equality test vacuous.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn


class TinyMLP(nn.Module):
    """A small MLP policy head stand-in: (B, in) → (B, out)."""

    def __init__(self, d_in: int = 12, hidden: int = 32, d_out: int = 8, depth: int = 2, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        dims = [d_in] + [hidden] * depth
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims, dims[1:], strict=False))
        self.head = nn.Linear(dims[-1], d_out)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = torch.tanh(layer(x))
        return self.head(x)


@dataclass(frozen=True)
class AdapterSpec:
    """How to make one random adapter."""

    # LoRA rank.
    r: int = 4
    # LoRA alpha; scaling is alpha / r (alpha / sqrt(r) with rsLoRA).
    alpha: float = 8.0
    # Module-name suffixes to adapt (PEFT's target_modules).
    targets: tuple[str, ...] = ("layers.0", "layers.1", "head")
    # Seed of the random A and B.
    seed: int = 0
    # Standard deviation of the random factors.
    std: float = 0.2
    use_rslora: bool = False


def write_random_adapters(
    backbone: nn.Module, root: str | Path, specs: Sequence[AdapterSpec], names: Sequence[str] | None = None
) -> dict[str, Path]:
    """Write one PEFT adapter folder per spec under ``root`` (``root/<name>``).

    Adapters sharing targets, rank and alpha reuse one PEFT model, so writing 64 adapters of a
    135M-parameter model costs one copy of it.

    Returns:
        name → adapter folder.
    """
    from peft import LoraConfig, get_peft_model

    root = Path(root)
    names = list(names) if names is not None else [f"expert{i:02d}" for i in range(len(specs))]
    out: dict[str, Path] = {}
    models: dict[tuple, nn.Module] = {}
    for name, spec in zip(names, specs, strict=True):
        key = (spec.r, spec.alpha, spec.targets, spec.use_rslora)
        if key not in models:
            cfg = LoraConfig(
                r=spec.r, lora_alpha=spec.alpha, target_modules=list(spec.targets), lora_dropout=0.0,
                use_rslora=spec.use_rslora,
            )
            models[key] = get_peft_model(copy.deepcopy(backbone), cfg)
        model = models[key]
        g = torch.Generator().manual_seed(spec.seed)
        with torch.no_grad():
            for pname, p in model.named_parameters():
                if "lora_A" in pname or "lora_B" in pname:
                    p.copy_(torch.randn(p.shape, generator=g, dtype=torch.float32).to(p.dtype) * spec.std)
        folder = root / name
        with warnings.catch_warnings():  # PEFT warns that a bare nn.Module has no config file
            warnings.simplefilter("ignore", UserWarning)
            model.save_pretrained(str(folder))
        out[name] = folder
    return out


def peft_reference(backbone: nn.Module, adapter: str | Path) -> nn.Module:
    """PEFT's own ``PeftModel`` of a copy of ``backbone`` with one adapter (the ground truth)."""
    from peft import PeftModel

    return PeftModel.from_pretrained(copy.deepcopy(backbone), str(adapter)).eval()


def tiny_regime_backend(root: str | Path, pool: object = None, regime: str = "multi-lora",
                        text_cache_bytes: int | None = None) -> object:
    """The tiny pool's experts as genuine PEFT adapters on a ``TinyMLP``, behind a ``RegimeBackend``
    whose text features come through a ``TextCache`` of the hashing encoder (as the Meta-World
    backbone's come through MiniLM): actions depend on the expert, the state and the prompt.

    Observations: ``observation/state`` (3,) and ``prompt``; chunks (4, 2).

    Args:
        root: where the adapter folders are written.
        pool: the pool whose experts get adapters (default ``moira.testing.tiny_pool()``).
        regime: the serving regime.
        text_cache_bytes: the text cache's memory bound (default its own).
    """
    import numpy as np

    from moira.engine import RegimeBackend, check_state
    from moira.policies.metaworld_mlp import TextCache
    from moira.serving import make_regime
    from moira.testing import hashing_encoder, tiny_pool

    pool = pool if pool is not None else tiny_pool()
    backbone = TinyMLP(d_in=3 + 8, hidden=32, d_out=8)
    specs = [AdapterSpec(seed=s + 1) for s in range(len(pool.ids))]
    adapters = write_random_adapters(backbone, root, specs, pool.ids)
    reg = make_regime(regime, backbone, adapters)
    text = TextCache(hashing_encoder(8)) if text_cache_bytes is None else TextCache(hashing_encoder(8), max_bytes=text_cache_bytes)

    def encode(observations):
        states = np.stack([np.asarray(o["observation/state"], np.float32) for o in observations])
        emb = text([str(o["prompt"]) for o in observations])
        return torch.from_numpy(np.concatenate([states, emb], axis=1))

    def decode(out):
        return out.detach().numpy().reshape(-1, 4, 2)

    spec = {"observation/state": {"shape": [3], "dtype": "float32"}, "prompt": {"shape": [], "dtype": "str"}}
    return RegimeBackend(reg, encode, decode, 4, 2, check=lambda o: check_state(o, "observation/state", 3),
                         spec=spec, warm=text)
