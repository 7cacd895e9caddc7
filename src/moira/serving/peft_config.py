"""PEFT's ``adapter_config.json``: which files an adapter folder holds, and which options we serve.

An adapter folder (PEFT's ``save_pretrained``) holds ``adapter_config.json`` and
``adapter_model.safetensors``. This module finds those two files (refusing a pickle-only folder
without opening it: unpickling runs arbitrary code) and parses the config, refusing by name every
PEFT option whose forward pass is not plain LoRA (DoRA, LoRA bias, ``modules_to_save``, rank or
alpha patterns, PiSSA-style initialisations, ...) rather than serving it wrongly.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from moira.errors import AdapterError

CONFIG_NAME = "adapter_config.json"
WEIGHTS_NAME = "adapter_model.safetensors"
# Files PEFT (or torch.save) may leave where safetensors belongs; loading them would unpickle.
PICKLE_NAMES = ("adapter_model.bin", "adapter_model.pt", "adapter_model.pth", "adapter_model.pkl")

# adapter_config.json keys that do not change the forward pass of a loaded LoRA adapter (metadata,
# initialisation schemes, dropout which is off at inference). Any other key set to a truthy value
# is an option we do not implement, and the adapter is refused rather than served wrongly.
_HARMLESS_OPTIONS = frozenset(
    {
        "r", "lora_alpha", "target_modules", "use_rslora", "fan_in_fan_out", "lora_dropout",
        "inference_mode", "init_lora_weights", "base_model_name_or_path", "revision", "task_type",
        "peft_type", "peft_version", "auto_mapping", "layers_pattern", "layers_to_transform",
        "exclude_modules", "loftq_config", "eva_config", "corda_config", "lora_ga_config",
        "qalora_group_size", "megatron_core", "ensure_weight_tying", "bias", "use_dora",
    }
)  # fmt: skip


@dataclass(frozen=True)
class AdapterConfig:
    """The parts of ``adapter_config.json`` that define a plain LoRA forward pass."""

    # Nominal rank; the real per-module rank is read from the tensors' shapes.
    r: int
    # Scaling numerator: delta = (alpha / r) * B @ A (or alpha / sqrt(r) with rsLoRA).
    lora_alpha: float
    # rsLoRA (Kalajdzievski, 2023) scales by alpha / sqrt(r) so that large ranks stay stable.
    use_rslora: bool
    # As written in the config: a list of module-name suffixes, a regex string, or "all-linear".
    target_modules: tuple[str, ...] | str | None

    def scaling(self, rank: int) -> float:
        """PEFT's scaling factor for a module of the given rank."""
        return self.lora_alpha / (math.sqrt(rank) if self.use_rslora else rank)


def adapter_files(folder: str | Path) -> tuple[Path, Path]:
    """(config, weights) of an adapter folder; refuses missing files and pickle-only folders."""
    folder = Path(folder)
    if not folder.is_dir():
        raise AdapterError(
            f"{folder}: adapter folder does not exist (expected a PEFT folder with {CONFIG_NAME} and {WEIGHTS_NAME})"
        )
    config, weights = folder / CONFIG_NAME, folder / WEIGHTS_NAME
    if not weights.is_file():
        pickles = [p.name for p in (folder / n for n in PICKLE_NAMES) if p.exists()]
        if pickles:
            raise AdapterError(
                f"{folder / pickles[0]}: adapter weights are a pickle file, which MoIRA never loads (unpickling "
                f"runs arbitrary code); re-save the adapter with safetensors, e.g. "
                f"`model.save_pretrained(folder, safe_serialization=True)`"
            )
        raise AdapterError(f"{weights}: adapter weights file is missing")
    if not config.is_file():
        raise AdapterError(f"{config}: adapter config is missing (needed for r, lora_alpha, target_modules)")
    return config, weights


def read_config(path: Path) -> AdapterConfig:
    """Parse and check ``adapter_config.json``; unsupported PEFT options are refused by name."""
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise AdapterError(f"{path}: not a readable JSON adapter config ({err})") from None
    if not isinstance(raw, dict):
        raise AdapterError(f"{path}: adapter config must be a JSON object, got {type(raw).__name__}")
    peft_type = raw.get("peft_type", "LORA")
    if str(peft_type).upper() != "LORA":
        raise AdapterError(f"{path}: peft_type {peft_type!r} is not supported; only LoRA adapters are")
    if raw.get("use_dora"):
        raise AdapterError(f"{path}: DoRA adapters (use_dora=true) are not supported; train a plain LoRA adapter")
    init = raw.get("init_lora_weights", True)
    if isinstance(init, str) and init.lower() != "gaussian":
        raise AdapterError(
            f"{path}: init_lora_weights={init!r} changes the base weights (PiSSA/OLoRA/LoftQ-style); save the adapter "
            f"converted to plain LoRA (PEFT's path_initial_model_for_weight_conversion) to serve it on the original backbone"
        )
    if raw.get("bias", "none") != "none":
        raise AdapterError(f"{path}: bias={raw['bias']!r} is not supported; only bias='none' adapters are")
    unsupported = sorted(k for k, v in raw.items() if k not in _HARMLESS_OPTIONS and v)
    if unsupported:
        shown = ", ".join(f"{k}={raw[k]!r}" for k in unsupported)
        raise AdapterError(f"{path}: unsupported PEFT LoRA option(s) {shown}; only plain LoRA adapters can be served")
    try:
        r = int(raw["r"])
        alpha = float(raw.get("lora_alpha", r))
    except (KeyError, TypeError, ValueError):
        raise AdapterError(f"{path}: 'r' (and 'lora_alpha') must be numbers, got r={raw.get('r')!r}") from None
    if r <= 0:
        raise AdapterError(f"{path}: rank r must be positive, got {r}")
    targets = raw.get("target_modules")
    if isinstance(targets, list):
        targets = tuple(str(t) for t in targets)
    elif targets is not None and not isinstance(targets, str):
        raise AdapterError(f"{path}: target_modules must be a list or a string, got {targets!r}")
    return AdapterConfig(r=r, lora_alpha=alpha, use_rslora=bool(raw.get("use_rslora", False)), target_modules=targets)
