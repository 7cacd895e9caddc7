"""The built-in Meta-World backbone: a language-conditioned MLP that outputs an H-step action chunk.

The instruction is embedded by a frozen sentence encoder (MiniLM by default; embeddings cached
per text), projected, and concatenated with the normalised 39-D state; an MLP of plain
``nn.Linear`` layers (the LoRA targets) maps it to ``horizon`` future 4-D actions in [-1, 1].

Usage::

    cfg = MetaWorldMLPConfig()
    net = MetaWorldMLP(cfg)                         # forward(state (B,39), text (B,384)) -> (B,H,4)
    policy = MetaWorldPolicy(net, encoder)          # Policy: infer({"observation/state", "prompt"})
    policy.infer({"observation/state": obs, "prompt": "push the puck to the goal"})["actions"]
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from moira.errors import InputError
from moira.lru import LRU
from moira.policies.metaworld_config import MetaWorldMLPConfig
from moira.types import OBS_PROMPT, OBS_STATE

__all__ = ["LORA_TARGETS", "MetaWorldMLP", "MetaWorldMLPConfig", "MetaWorldPolicy", "TextCache", "load_backbone", "save_backbone"]

#: The most memory the instruction-embedding cache takes by default (texts and embeddings).
DEFAULT_TEXT_CACHE_BYTES = 64 * 1024 * 1024

# The nn.Linear modules LoRA adapters are fitted on (PEFT ``target_modules``).
LORA_TARGETS = ["text_proj", "trunk.0", "trunk.2", "trunk.4", "head"]


class MetaWorldMLP(nn.Module):
    """state (B, S), text embedding (B, D) → action chunk (B, H, A) in [-1, 1]."""

    def __init__(self, config: MetaWorldMLPConfig):
        super().__init__()
        self.config = config
        c = config
        self.text_proj = nn.Linear(c.text_dim, c.text_proj)
        self.trunk = nn.Sequential(
            nn.Linear(c.state_dim + c.text_proj, c.hidden), nn.GELU(),
            nn.Linear(c.hidden, c.hidden), nn.GELU(),
            nn.Linear(c.hidden, c.hidden), nn.GELU(),
        )
        self.head = nn.Linear(c.hidden, c.horizon * c.action_dim)
        # Normalisation statistics of the training states (saved with the weights).
        self.register_buffer("state_mean", torch.zeros(c.state_dim))
        self.register_buffer("state_std", torch.ones(c.state_dim))

    def set_normalisation(self, mean: np.ndarray, std: np.ndarray, floor: float = 1e-2) -> None:
        """Store the state statistics; a floor keeps constant dimensions (unused object slots) finite."""
        self.state_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.state_std.copy_(torch.clamp(torch.as_tensor(std, dtype=torch.float32), min=floor))

    def forward(self, state: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        s = (state - self.state_mean) / self.state_std
        t = torch.tanh(self.text_proj(text))
        h = self.trunk(torch.cat([s, t], dim=-1))
        out = torch.tanh(self.head(h))
        return out.view(-1, self.config.horizon, self.config.action_dim)


def save_backbone(net: MetaWorldMLP, path: str | Path) -> None:
    """Write the backbone's weights and buffers as safetensors (config goes in the pool manifest)."""
    from safetensors.torch import save_file

    save_file({k: v.detach().contiguous() for k, v in net.state_dict().items()}, str(path))


def load_backbone(path: str | Path, config: MetaWorldMLPConfig | dict, sha256: str | None = None) -> MetaWorldMLP:
    """Build a backbone from its safetensors file (never pickle), checking the sha256 when given."""
    from safetensors.torch import load_file

    from moira.errors import AdapterError

    path = Path(path)
    if not path.is_file():
        raise AdapterError(f"backbone weights {path} do not exist; rebuild them with `moira train metaworld`")
    if sha256 is not None:
        from moira.provenance import sha256_file

        got = sha256_file(path)
        if got != sha256:
            raise AdapterError(f"backbone weights {path}: sha256 {got[:12]}… does not match the manifest's {sha256[:12]}…")
    cfg = config if isinstance(config, MetaWorldMLPConfig) else MetaWorldMLPConfig(**config)
    net = MetaWorldMLP(cfg)
    try:
        net.load_state_dict(load_file(str(path)))
    except RuntimeError as err:
        raise AdapterError(f"backbone weights {path} do not fit config {cfg}: {err}") from None
    net.eval()
    return net


class TextCache:
    """Instruction → embedding, computed once per text with a frozen encoder.

    Bounded in entries and in bytes (least recently used out first): a long-lived server whose
    robots send ever new prompts must not grow without end, and a prompt's text can be far larger
    than its embedding. An entry weighs its text's and its embedding's bytes (``sys.getsizeof``).
    Safe to call from several threads (engines sharing one backend): the cached rows a call uses are
    taken under a lock before it encodes, so another call evicting them meanwhile changes nothing;
    the encoder runs unlocked.

    Args:
        encoder: a text encoder (``encode(texts) -> (N, D)``).
        capacity: the most texts kept.
        max_bytes: the most memory the kept texts and embeddings may take.
    """

    def __init__(self, encoder: Any, capacity: int = 65_536, max_bytes: int = DEFAULT_TEXT_CACHE_BYTES):
        if capacity < 1 or max_bytes < 1:
            raise ValueError(f"capacity and max_bytes must be at least 1, got {capacity} and {max_bytes}")
        self.encoder, self.capacity, self.max_bytes = encoder, int(capacity), int(max_bytes)
        self._cache: LRU[str, tuple[str, np.ndarray]] = LRU(capacity, weight=_entry_bytes, max_weight=self.max_bytes)

    @property
    def nbytes(self) -> int:
        """The bytes the kept entries weigh."""
        return self._cache.weight

    def __len__(self) -> int:
        return len(self._cache)

    def __call__(self, texts: Sequence[str]) -> np.ndarray:
        uniq = list(dict.fromkeys(texts))
        rows = {t: e for t, (_, e) in self._cache.take(uniq).items()}
        missing = [t for t in uniq if t not in rows]
        if missing:
            # Copies: a row kept as a view would keep its whole encoder batch alive past the bound.
            fresh = {t: np.array(e, dtype=np.float32)
                     for t, e in zip(missing, self.encoder.encode(missing), strict=True)}
            self._cache.put({t: (t, e) for t, e in fresh.items()})
            rows.update(fresh)
        return np.stack([rows[t] for t in texts])


def _entry_bytes(entry: tuple[str, np.ndarray]) -> int:
    text, emb = entry
    return sys.getsizeof(text) + sys.getsizeof(emb)


class MetaWorldPolicy:
    """A ``Policy`` over a module ``forward(state, text) -> (B, H, A)`` (a backbone, a PEFT model,
    or a serving regime's expert handle taking a dict of kwargs).

    Args:
        forward: the module or callable; called as ``forward(state=..., text=...)`` when it is an
            ``nn.Module``, else with one dict ``{"state", "text"}``.
        text: a ``TextCache`` (or any callable texts → (N, D) embeddings).
    """

    #: Keeps no per-episode state: one object serves every episode (``moira.engine.PolicyBackend``).
    stateless = True

    def __init__(self, forward: nn.Module | Callable[[dict[str, torch.Tensor]], torch.Tensor], text: Callable[[Sequence[str]], np.ndarray]):
        self.forward = forward
        self.text = text

    def predict(self, states: np.ndarray, prompts: Sequence[str]) -> np.ndarray:
        """(B, S) states and B prompts → (B, H, A) float32 action chunks."""
        if len(states) != len(prompts):
            raise InputError(f"{len(states)} states for {len(prompts)} prompts")
        s = torch.as_tensor(np.asarray(states, dtype=np.float32))
        t = torch.as_tensor(self.text(list(prompts)))
        with torch.inference_mode():
            if isinstance(self.forward, nn.Module):
                out = self.forward(state=s, text=t)
            else:
                out = self.forward({"state": s, "text": t})
        return out.detach().cpu().numpy().astype(np.float32)

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        if OBS_STATE not in obs or OBS_PROMPT not in obs:
            raise InputError(f"a Meta-World observation needs {OBS_STATE!r} and {OBS_PROMPT!r}; got keys {sorted(obs)}")
        t0 = time.perf_counter()
        actions = self.predict(np.asarray(obs[OBS_STATE])[None], [str(obs[OBS_PROMPT])])[0]
        return {"actions": actions, "policy_timing": {"infer_ms": (time.perf_counter() - t0) * 1e3}}

    def reset(self) -> None:
        """Stateless (re-planning happens in the runner)."""
