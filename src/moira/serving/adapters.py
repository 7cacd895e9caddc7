"""Safe loading and validation of PEFT LoRA adapters, without PEFT and without pickle.

An adapter is a folder written by PEFT's ``save_pretrained``: ``adapter_config.json`` and
``adapter_model.safetensors`` whose keys look like ``base_model.model.<module>.lora_A.weight``
(shape ``(r, in_features)``) and ``...lora_B.weight`` (shape ``(out_features, r)``). Every regime
reads adapters through this module, so every regime refuses the same things with the same message:

* a missing folder, config or weights file;
* a pickle file (``adapter_model.bin`` / ``.pt`` / ``.pth`` / ``.pkl``) instead of safetensors: it is
  never opened, because unpickling runs arbitrary code;
* a corrupt safetensors file (bad header, offsets outside the file, sizes that disagree with shapes);
* a checksum (sha256 of the weights file) that differs from the manifest's;
* PEFT options whose forward pass is not plain LoRA (DoRA, LoRA bias, ``modules_to_save``, rank or
  alpha patterns, ...): refused by name rather than served wrongly;
* target modules that are not ``nn.Linear`` modules of the backbone, or whose shapes do not fit.

The weights file is parsed from its documented layout (8-byte little-endian header length, a JSON
header, then the raw tensor bytes) so that a swap is one ``readinto`` of the whole file into one
(optionally pinned) buffer and zero-copy tensor views into it — no per-tensor allocations.
"""

from __future__ import annotations

import json
import math
import os
import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from moira.errors import AdapterError
from moira.provenance import sha256_file

CONFIG_NAME = "adapter_config.json"
WEIGHTS_NAME = "adapter_model.safetensors"
# Files PEFT (or torch.save) may leave where safetensors belongs; loading them would unpickle.
PICKLE_NAMES = ("adapter_model.bin", "adapter_model.pt", "adapter_model.pth", "adapter_model.pkl")
_PREFIX = "base_model.model."
_KEY = re.compile(r"^base_model\.model\.(?P<module>.+)\.lora_(?P<which>[AB])\.weight$")

_DTYPES: dict[str, torch.dtype] = {
    "F64": torch.float64,
    "F32": torch.float32,
    "F16": torch.float16,
    "BF16": torch.bfloat16,
}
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


@dataclass(frozen=True)
class TensorEntry:
    """Where one tensor lies in a safetensors file (offsets are absolute, from the file's start)."""

    dtype: torch.dtype
    shape: tuple[int, ...]
    start: int
    end: int


@dataclass(frozen=True)
class ModuleLayout:
    """One LoRA-targeted module: where its A and B live in the file, and its scaling."""

    # Dotted name of the nn.Linear in the backbone (``layers.0.self_attn.q_proj``).
    module: str
    rank: int
    in_features: int
    out_features: int
    scaling: float
    a: TensorEntry
    b: TensorEntry


@dataclass(frozen=True)
class AdapterLayout:
    """A validated adapter: its config and, per target module, where A and B lie in its file.

    Validation happens once, against a given backbone; a swap re-reads only the file and compares
    its header bytes to ``header`` (a changed file is validated again before it is used).
    """

    path: Path
    weights: Path
    config: AdapterConfig
    modules: tuple[ModuleLayout, ...]
    # The raw JSON header, to recognise an unchanged file cheaply at swap time.
    header: bytes
    # Size of the weights file in bytes (what a swap reads).
    file_bytes: int

    @property
    def nbytes(self) -> int:
        """Bytes of the A and B tensors (what an adapter costs when held in memory)."""
        return sum((m.a.end - m.a.start) + (m.b.end - m.b.start) for m in self.modules)

    @property
    def max_rank(self) -> int:
        return max(m.rank for m in self.modules)


@dataclass(frozen=True)
class LoraTensors:
    """One module's LoRA factors as tensors: ``a`` is (r, in), ``b`` is (out, r), PEFT's layout."""

    a: torch.Tensor
    b: torch.Tensor
    scaling: float


# -- files ---------------------------------------------------------------------------------------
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


def parse_header(path: Path, head: bytes | memoryview, file_bytes: int) -> tuple[bytes, dict[str, TensorEntry]]:
    """Parse a safetensors header from the file's first bytes; every inconsistency is an AdapterError.

    Args:
        path: the file, for messages.
        head: at least the first ``8 + header_len`` bytes of the file.
        file_bytes: the file's size.

    Returns:
        (the raw JSON header bytes, name → entry with absolute offsets).
    """
    if file_bytes < 8 or len(head) < 8:
        raise AdapterError(f"{path}: corrupt safetensors file (only {file_bytes} bytes, no header)")
    (n,) = struct.unpack("<Q", bytes(head[:8]))
    if n == 0 or 8 + n > file_bytes or n > 100_000_000:
        raise AdapterError(f"{path}: corrupt safetensors file (header length {n} does not fit a {file_bytes}-byte file)")
    if len(head) < 8 + n:
        raise AdapterError(f"{path}: corrupt safetensors file (truncated header)")
    header = bytes(head[8 : 8 + n])
    try:
        meta = json.loads(header)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise AdapterError(f"{path}: corrupt safetensors file (header is not valid JSON)") from None
    if not isinstance(meta, dict):
        raise AdapterError(f"{path}: corrupt safetensors file (header is not a JSON object)")
    base = 8 + n
    entries: dict[str, TensorEntry] = {}
    spans = []
    for name, info in meta.items():
        if name == "__metadata__":
            continue
        try:
            dtype_name, shape, (lo, hi) = info["dtype"], tuple(int(s) for s in info["shape"]), info["data_offsets"]
            lo, hi = int(lo), int(hi)
        except (KeyError, TypeError, ValueError):
            raise AdapterError(f"{path}: corrupt safetensors file (bad header entry for {name!r})") from None
        if dtype_name not in _DTYPES:
            raise AdapterError(f"{path}: tensor {name!r} has dtype {dtype_name}; LoRA factors must be floating point")
        dtype = _DTYPES[dtype_name]
        size = math.prod(shape) * dtype.itemsize
        if lo < 0 or hi < lo or hi - lo != size or base + hi > file_bytes:
            raise AdapterError(
                f"{path}: corrupt safetensors file (tensor {name!r} of shape {list(shape)} has offsets "
                f"[{lo}, {hi}] that do not fit its size or the {file_bytes}-byte file; truncated?)"
            )
        entries[name] = TensorEntry(dtype, shape, base + lo, base + hi)
        spans.append((lo, hi))
    spans.sort()
    for (_, h1), (l2, _) in zip(spans, spans[1:], strict=False):
        if l2 < h1:
            raise AdapterError(f"{path}: corrupt safetensors file (tensor data overlaps)")
    return header, entries


def _read_head(path: Path) -> tuple[bytes, int]:
    size = path.stat().st_size
    with open(path, "rb") as f:
        first = f.read(8)
        if len(first) < 8:
            return first, size
        (n,) = struct.unpack("<Q", first)
        rest = f.read(min(n, max(size - 8, 0), 100_000_000))
    return first + rest, size


# -- validation against a backbone ---------------------------------------------------------------
def linear_modules(backbone: nn.Module) -> dict[str, nn.Linear]:
    """The backbone's nn.Linear modules by dotted name (LoRA targets)."""
    return {n: m for n, m in backbone.named_modules() if isinstance(m, nn.Linear)}


def _matches(name: str, target: str) -> bool:
    return name == target or name.endswith("." + target)


def inspect_adapter(
    folder: str | Path,
    backbone: nn.Module | Mapping[str, nn.Module],
    sha256: str | None = None,
) -> AdapterLayout:
    """Validate an adapter folder against a backbone without loading its tensors.

    Args:
        folder: the PEFT adapter folder.
        backbone: the backbone module (or its ``named_modules`` as a mapping).
        sha256: expected sha256 of the weights file (from the pool manifest); checked when given.

    Returns:
        The adapter's layout: config, and per target module its rank, shapes and file offsets.

    Raises:
        AdapterError: with the file and the problem, for every refusal listed in the module docstring.
    """
    folder = Path(folder)
    config_path, weights = adapter_files(folder)
    config = read_config(config_path)
    if sha256 is not None:
        got = sha256_file(weights)
        if got.lower() != sha256.lower():
            raise AdapterError(
                f"{weights}: checksum mismatch (sha256 {got[:16]}…, manifest says {sha256[:16]}…); "
                f"the file changed or is corrupt — re-create it or update the manifest"
            )
    head, size = _read_head(weights)
    header, entries = parse_header(weights, head, size)
    # Cross-check with the reference parser too: a header it rejects is corrupt whatever we think.
    try:
        from safetensors import safe_open

        with safe_open(str(weights), framework="pt") as f:
            keys = set(f.keys())
    except Exception as err:  # safetensors raises its own SafetensorError / OSError
        raise AdapterError(f"{weights}: corrupt safetensors file ({err})") from None
    if keys != set(entries):
        raise AdapterError(f"{weights}: corrupt safetensors file (header keys disagree with the reference parser)")

    modules = dict(backbone.named_modules()) if isinstance(backbone, nn.Module) else dict(backbone)
    pairs: dict[str, dict[str, TensorEntry]] = {}
    for key, entry in entries.items():
        m = _KEY.match(key)
        if m is None:
            raise AdapterError(
                f"{weights}: unexpected tensor {key!r}; a plain LoRA adapter holds only "
                f"'{_PREFIX}<module>.lora_A.weight' / '.lora_B.weight' (DoRA magnitudes, biases or "
                f"modules_to_save are not supported)"
            )
        pairs.setdefault(m["module"], {})[m["which"]] = entry
    if not pairs:
        raise AdapterError(f"{weights}: the adapter holds no LoRA tensors")
    layouts = []
    for name in sorted(pairs):
        ab = pairs[name]
        if set(ab) != {"A", "B"}:
            missing = "lora_B" if "A" in ab else "lora_A"
            raise AdapterError(f"{weights}: module {name!r} has no {missing} tensor")
        target = modules.get(name)
        if target is None:
            linear = sorted(n for n, mod in modules.items() if isinstance(mod, nn.Linear))
            raise AdapterError(
                f"{weights}: target module {name!r} does not exist in the backbone "
                f"({type(backbone).__name__}; its nn.Linear modules: {', '.join(linear[:8])}"
                f"{', ...' if len(linear) > 8 else ''}); was the adapter trained on another backbone?"
            )
        if not isinstance(target, nn.Linear):
            raise AdapterError(
                f"{weights}: target module {name!r} is a {type(target).__name__}, not an nn.Linear; only "
                f"LoRA on linear layers is supported"
            )
        a, b = ab["A"], ab["B"]
        if len(a.shape) != 2 or len(b.shape) != 2 or a.shape[0] != b.shape[1]:
            raise AdapterError(
                f"{weights}: module {name!r} has lora_A {list(a.shape)} and lora_B {list(b.shape)}; expected "
                f"(r, in) and (out, r) with the same r"
            )
        rank = a.shape[0]
        if a.shape[1] != target.in_features or b.shape[0] != target.out_features:
            raise AdapterError(
                f"{weights}: shapes do not match the backbone at {name!r}: lora_A {list(a.shape)}, lora_B "
                f"{list(b.shape)} but the layer is Linear(in={target.in_features}, out={target.out_features}); "
                f"was the adapter trained on another backbone size?"
            )
        layouts.append(ModuleLayout(name, rank, target.in_features, target.out_features, config.scaling(rank), a, b))
    _check_targets(weights, config, [n for n, mod in modules.items() if isinstance(mod, nn.Linear)])
    return AdapterLayout(folder, weights, config, tuple(layouts), header, size)


def _check_targets(weights: Path, config: AdapterConfig, linear_names: list[str]) -> None:
    """Every target named in the config must exist in the backbone (a list); a regex must match one."""
    t = config.target_modules
    if t is None or t == "all-linear":
        return
    if isinstance(t, str):
        try:
            if not any(re.fullmatch(t, n) for n in linear_names):
                raise AdapterError(f"{weights.parent / CONFIG_NAME}: target_modules regex {t!r} matches no nn.Linear of the backbone")
        except re.error:
            raise AdapterError(f"{weights.parent / CONFIG_NAME}: target_modules {t!r} is not a valid regex") from None
        return
    absent = [x for x in t if not any(_matches(n, x) for n in linear_names)]
    if absent:
        raise AdapterError(
            f"{weights.parent / CONFIG_NAME}: target modules {absent} do not exist in the backbone "
            f"(no nn.Linear named so); was the adapter trained on another backbone?"
        )


# -- reading tensors -----------------------------------------------------------------------------
def empty_buffer(nbytes: int, pin: bool = False) -> torch.Tensor:
    """A flat uint8 host buffer (page-locked when ``pin`` and CUDA is available)."""
    pin = pin and torch.cuda.is_available()
    return torch.empty(nbytes, dtype=torch.uint8, pin_memory=pin)


def read_into(path: Path, buffer: torch.Tensor) -> int:
    """Read a whole file into the front of a preallocated uint8 host buffer with one ``readinto``."""
    view = memoryview(buffer.numpy()).cast("B")
    with open(path, "rb", buffering=0) as f:
        got = 0
        while got < len(view):
            n = f.readinto(view[got:])
            if not n:
                break
            got += n
    return got


def read_packed(layout: AdapterLayout, buffer: torch.Tensor | None = None, pin: bool = False) -> torch.Tensor:
    """Read an adapter's weights file into one host buffer and check it is the validated file.

    Args:
        layout: the validated layout (from ``inspect_adapter``).
        buffer: a preallocated uint8 buffer of at least the file's size, or None to allocate one.
        pin: allocate page-locked memory (faster, asynchronous host→device copies).

    Returns:
        The buffer, holding the whole file.

    Raises:
        AdapterError: when the file disappeared, shrank or its header changed since validation.
    """
    weights = layout.weights
    try:
        size = os.stat(weights).st_size
    except OSError:
        raise AdapterError(f"{weights}: adapter weights file is missing (it was there when the regime started)") from None
    if size != layout.file_bytes:
        raise AdapterError(
            f"{weights}: adapter file changed since it was validated ({size} bytes, was {layout.file_bytes}); "
            f"corrupt or replaced — refusing it"
        )
    if buffer is None or buffer.numel() < size:
        buffer = empty_buffer(size, pin=pin)
    got = read_into(weights, buffer[:size])
    if got != size:
        raise AdapterError(f"{weights}: short read ({got} of {size} bytes); the file is truncated or being written")
    n = len(layout.header)
    if bytes(buffer[8 : 8 + n].numpy()) != layout.header or struct.unpack("<Q", bytes(buffer[:8].numpy()))[0] != n:
        raise AdapterError(f"{weights}: adapter file changed since it was validated (different header); refusing it")
    return buffer


def tensor_view(buffer: torch.Tensor, entry: TensorEntry, dtype: torch.dtype | None = None) -> torch.Tensor:
    """A tensor over ``buffer`` bytes (zero-copy when aligned and of the wanted dtype, else a copy)."""
    raw = buffer[entry.start : entry.end]
    if entry.start % entry.dtype.itemsize == 0:
        t = raw.view(entry.dtype).view(entry.shape)
    else:  # unaligned data: copy out (never happens with files written by safetensors)
        t = raw.clone().view(entry.dtype).view(entry.shape)
    return t if dtype is None or dtype == entry.dtype else t.to(dtype)


def load_tensors(
    layout: AdapterLayout, dtype: torch.dtype | None = None, device: torch.device | str = "cpu"
) -> dict[str, LoraTensors]:
    """Read an adapter into separate tensors on ``device`` (for regimes that copy them somewhere)."""
    buf = read_packed(layout)
    out = {}
    for m in layout.modules:
        a = tensor_view(buf, m.a, dtype).to(device, copy=True)
        b = tensor_view(buf, m.b, dtype).to(device, copy=True)
        out[m.module] = LoraTensors(a, b, m.scaling)
    return out


def module_bytes(*objs: Any) -> int:
    """Bytes of the distinct tensor storages held by modules / tensors (shared storage counted once)."""
    seen: set[tuple[str, int]] = set()
    total = 0

    def add(t: torch.Tensor) -> None:
        nonlocal total
        s = t.untyped_storage()
        key = (str(t.device), s.data_ptr())
        if key not in seen and s.nbytes():
            seen.add(key)
            total += s.nbytes()

    for o in objs:
        if isinstance(o, nn.Module):
            for t in [*o.parameters(), *o.buffers()]:
                add(t)
        elif isinstance(o, torch.Tensor):
            add(o)
        elif isinstance(o, Mapping):
            for v in o.values():
                if isinstance(v, torch.Tensor):
                    add(v)
    return total
