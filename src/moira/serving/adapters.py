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

Finding the files and parsing the config live in :mod:`moira.serving.peft_config`, the file's
header and raw reads in :mod:`moira.serving.packed`; this module validates an adapter against a
backbone (``inspect_adapter`` → ``AdapterLayout``) and reads validated files (``read_packed``).
"""

from __future__ import annotations

import os
import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from moira.errors import AdapterError
from moira.provenance import sha256_file
from moira.serving.packed import TensorEntry, empty_buffer, parse_header, read_head, read_into, tensor_view
from moira.serving.peft_config import CONFIG_NAME, AdapterConfig, adapter_files, read_config

_PREFIX = "base_model.model."
_KEY = re.compile(r"^base_model\.model\.(?P<module>.+)\.lora_(?P<which>[AB])\.weight$")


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
    head, size = read_head(weights)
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


# -- reading validated files ---------------------------------------------------------------------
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
