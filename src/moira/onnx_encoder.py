"""A sentence-transformers model on ONNX Runtime: the embedding router without torch.

``OnnxEncoder`` runs a BERT-style sentence-transformers model (mean pooling, then L2 normalisation,
as all-MiniLM-L6-v2 is built) with ``onnxruntime`` and ``tokenizers`` only: loading it and embedding
one sentence takes about half a second, where ``import sentence_transformers`` alone takes many
seconds on a small CPU.

The ONNX file is made once per model from its PyTorch weights (``torch.onnx.export``, TorchScript
exporter, eager attention, pooling and normalisation inside the graph) and cached in the user cache
(``<cache>/onnx/<sha256 of the weights>``), the way the SmolLM2 conversion is
(``moira.routers.lm_transformers``): written whole into a temporary folder and renamed into place,
with a marker file that records each file's size and sha256, checked at every load, so a torn or
corrupt cache is rebuilt.

**Trust, but verify.** An ONNX export can be silently wrong: an export of this model with dynamic
axes has been seen to give hidden states off by 1.07 with no error raised. So every export is checked
against the PyTorch model it came from before it is cached (``EXPORT_CHECK_TEXTS``: 1 to 256 tokens,
one at a time and as padded batches); an export whose embeddings differ by more than
``EXPORT_TOLERANCE`` in cosine is refused (``ExportCheckError``), and the caller falls back to
sentence-transformers. The tests hold the same bound against sentence-transformers itself.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from moira.errors import BackendError, MissingDependencyError
from moira.provenance import sha256_file
from moira.types import Embeddings
from moira.verified_cache import folder_is_intact, write_marker

__all__ = ["EXPORT_TOLERANCE", "ExportCheckError", "ExportError", "OnnxEncoder", "export_onnx", "onnx_cache_folder"]

CACHE_MARKER = "moira-cache.json"
# Bump when the exported graph changes (inputs, pooling, opset): older caches are then rebuilt.
CACHE_FORMAT = 1
ONNX_FILE = "model.onnx"
# 1 - cosine between the ONNX and the PyTorch embedding of one text. fp32 sums taken in another order
# (another kernel, another padding) move a unit vector by a few 1e-7 here; 1e-5 is the contract the
# shipped calibration thresholds rely on (they are 4-digit numbers: 1e-4 of a cosine).
EXPORT_TOLERANCE = 1e-5
# Texts the export is checked on: 1 to over 256 tokens (the last is cut at max_seq_length), mixed
# case, accents, surrounding spaces, so every length regime and the tokenizer's normalisation are seen.
EXPORT_CHECK_TEXTS = (
    "go",
    "  Open the drawer  ",
    "put the black bowl on the plate",
    "Pick up the alphabet soup and place it in the basket, then close the top drawer of the cabinet.",
    "Café crème: lève la tasse et pose-la sur l'assiette",
    " ".join(["push the red puck across the table to the goal marker"] * 6),
    " ".join(["turn on the stove and put the moka pot on it"] * 30),
)
# Texts per ONNX Runtime call; each batch is padded to its longest text (under the attention mask).
BATCH = 32


class ExportError(BackendError):
    """The model could not be exported to ONNX here (the exporter failed, or its output failed the check)."""


class ExportCheckError(ExportError):
    """An ONNX export's embeddings differ from its PyTorch model's by more than ``EXPORT_TOLERANCE``."""


def _weights_file(model_dir: Path) -> Path:
    for name in ("model.safetensors", "pytorch_model.bin"):
        if (model_dir / name).is_file():
            return model_dir / name
    raise MissingDependencyError(f"no model weights (model.safetensors) in {model_dir}")


def onnx_cache_folder(model_dir: Path) -> Path:
    """Where the ONNX export of ``model_dir`` lives: ``<cache>/onnx/<sha256 of its weights>``."""
    from moira.assets import cache_dir

    return cache_dir("onnx") / sha256_file(_weights_file(model_dir))[:32]


def _read_settings(model_dir: Path) -> tuple[int, bool]:
    """(max_seq_length, mean pooling and normalisation as expected) of a sentence-transformers folder."""
    try:
        cfg = json.loads((model_dir / "sentence_bert_config.json").read_text())
        pooling = json.loads((model_dir / "1_Pooling" / "config.json").read_text())
        modules = json.loads((model_dir / "modules.json").read_text())
    except (OSError, ValueError) as err:
        raise MissingDependencyError(f"{model_dir} is not a sentence-transformers model folder ({err})") from None
    kinds = [m.get("type", "").rsplit(".", 1)[-1] for m in modules]
    mean = pooling.get("pooling_mode_mean_tokens") and not any(
        pooling.get(k) for k in ("pooling_mode_cls_token", "pooling_mode_max_tokens", "pooling_mode_mean_sqrt_len_tokens"))
    return int(cfg["max_seq_length"]), bool(mean) and kinds == ["Transformer", "Pooling", "Normalize"]


def _cache_is_valid(folder: Path) -> bool:
    return folder_is_intact(folder, CACHE_MARKER, CACHE_FORMAT, required=(ONNX_FILE,))


def _tokenizer(model_dir: Path, max_len: int) -> Any:
    from tokenizers import Tokenizer

    tok = Tokenizer.from_file(str(model_dir / "tokenizer.json"))
    # The file pads and cuts at 128; sentence-transformers cuts at max_seq_length and pads per batch.
    tok.no_padding()
    tok.enable_truncation(max_len)
    return tok


def _batches(tok: Any, texts: Sequence[str]) -> list[tuple[list[int], np.ndarray, np.ndarray]]:
    """(row indices, (B, T) ids, (B, T) mask) per batch, texts sorted by length and each batch padded
    with id 0 under a zero mask. Texts are stripped, as sentence-transformers strips them."""
    enc = tok.encode_batch([t.strip() for t in texts])
    order = sorted(range(len(enc)), key=lambda i: len(enc[i].ids))
    out = []
    for s in range(0, len(order), BATCH):
        idx = order[s:s + BATCH]
        width = max(len(enc[i].ids) for i in idx)
        ids = np.zeros((len(idx), width), dtype=np.int64)
        mask = np.zeros((len(idx), width), dtype=np.int64)
        for r, i in enumerate(idx):
            n = len(enc[i].ids)
            ids[r, :n] = enc[i].ids
            mask[r, :n] = 1
        out.append((idx, ids, mask))
    return out


def _torch_module(model_dir: Path) -> Any:
    """The model as one torch module: (ids, mask) → mean-pooled, L2-normalised (B, D) embeddings."""
    import torch
    from transformers import AutoModel
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()  # its "Loading weights" bar is noise in a CLI that only wanted a decision
    bert = AutoModel.from_pretrained(str(model_dir), local_files_only=True, attn_implementation="eager",
                                     dtype=torch.float32).eval()

    class Pooled(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.bert = bert

        def forward(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
            h = self.bert(input_ids=ids, attention_mask=mask, token_type_ids=torch.zeros_like(ids)).last_hidden_state
            m = mask.unsqueeze(-1).to(h.dtype)
            # sentence-transformers' Pooling (mean, count clamped at 1e-9) and Normalize (norm clamped at 1e-12).
            v = (h * m).sum(1) / m.sum(1).clamp(min=1e-9)
            return v / v.norm(dim=1, keepdim=True).clamp(min=1e-12)

    return Pooled().eval()


def _run(session: Any, tok: Any, texts: Sequence[str], dim: int) -> np.ndarray:
    out = np.zeros((len(texts), dim), dtype=np.float32)
    for idx, ids, mask in _batches(tok, texts):
        out[idx] = session.run(None, {"ids": ids, "mask": mask})[0]
    return out


def _session(path: Path) -> Any:
    try:
        import onnxruntime as ort
    except ImportError:
        raise MissingDependencyError(
            "the torch-free embedding path needs the Python package 'onnxruntime'; install it with "
            "`pip install onnxruntime`") from None
    so = ort.SessionOptions()
    so.log_severity_level = 3  # errors only: its graph-optimisation notes are not the user's business
    threads = os.environ.get("MOIRA_NUM_THREADS")
    if threads:
        so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def export_onnx(model_dir: Path, folder: Path) -> float:
    """Export ``model_dir`` to ``folder/model.onnx``, check it against PyTorch, write the marker.

    Returns:
        The largest 1 - cosine between the ONNX and the PyTorch embeddings of ``EXPORT_CHECK_TEXTS``.

    Raises:
        ExportCheckError: that difference is above ``EXPORT_TOLERANCE`` (nothing is cached).
    """
    import warnings

    import torch

    max_len, _ = _read_settings(model_dir)
    tok = _tokenizer(model_dir, max_len)
    module = _torch_module(model_dir)
    _, ids, mask = _batches(tok, EXPORT_CHECK_TEXTS[1:3])[0]
    axes = {"ids": {0: "batch", 1: "tokens"}, "mask": {0: "batch", 1: "tokens"}, "embedding": {0: "batch"}}
    folder.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the exporter's notes on indexing and tracing, none of which apply here
        torch.onnx.export(module, (torch.from_numpy(ids), torch.from_numpy(mask)), str(folder / ONNX_FILE),
                          input_names=["ids", "mask"], output_names=["embedding"], dynamic_axes=axes,
                          opset_version=17, dynamo=False)
    dim = int(module.bert.config.hidden_size)
    session = _session(folder / ONNX_FILE)
    texts = list(EXPORT_CHECK_TEXTS)
    batched = _run(session, tok, texts, dim)
    one_by_one = np.vstack([_run(session, tok, [t], dim) for t in texts])
    with torch.no_grad():
        want = np.zeros((len(texts), dim), dtype=np.float32)
        for idx, i, m in _batches(tok, texts):
            want[idx] = module(torch.from_numpy(i), torch.from_numpy(m)).numpy()
    # Batched (padded) and one-by-one runs must both agree with PyTorch.
    err = float(max(np.max(1.0 - np.sum(got * want, axis=1)) for got in (batched, one_by_one)))
    if not err <= EXPORT_TOLERANCE:
        raise ExportCheckError(
            f"the ONNX export of {model_dir} differs from its PyTorch model by {err:.2e} in cosine "
            f"(allowed {EXPORT_TOLERANCE:g}); not cached")
    shutil.copyfile(model_dir / "tokenizer.json", folder / "tokenizer.json")
    write_marker(folder, CACHE_MARKER, CACHE_FORMAT, source=str(model_dir), max_seq_length=max_len, dim=dim,
                 check_max_cosine_error=err, torch=torch.__version__)
    return err


_LOCK = threading.Lock()


def ensure_export(model_dir: Path) -> Path:
    """The cache folder holding a checked ONNX export of ``model_dir``, exported now if missing or corrupt."""
    folder = onnx_cache_folder(model_dir)
    with _LOCK:
        if _cache_is_valid(folder):
            return folder
        tmp = Path(tempfile.mkdtemp(prefix=folder.name + ".tmp-", dir=folder.parent))
        try:
            try:
                export_onnx(model_dir, tmp)
            except ExportError:
                raise
            except Exception as err:  # an exporter that fails on this torch/transformers: say so, cache nothing
                raise ExportError(f"exporting {model_dir} to ONNX failed ({type(err).__name__}: {err})") from err
            if folder.exists():
                shutil.rmtree(folder, ignore_errors=True)
            os.replace(tmp, folder)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return folder


class OnnxEncoder:
    """A sentence-transformers model (BERT, mean pooling, normalisation) on ONNX Runtime.

    Args:
        model_dir: the sentence-transformers folder (default: the bundled all-MiniLM-L6-v2).
        name: the encoder's name. The bundled model keeps its sentence-transformers name,
            ``st:all-MiniLM-L6-v2``: its embeddings agree within ``EXPORT_TOLERANCE``, so calibration
            records and cached description embeddings made with either apply to both.

    Raises:
        ExportError: the export (made on first use, with torch) failed, or failed its check.
        MissingDependencyError: onnxruntime or tokenizers is not installed, or the folder is not a
            mean-pooled, normalised sentence-transformers model.
    """

    def __init__(self, model_dir: str | Path | None = None, name: str | None = None):
        from moira.assets import minilm_path

        self.model_dir = Path(model_dir) if model_dir is not None else minilm_path()
        max_len, supported = _read_settings(self.model_dir)
        if not supported:
            raise MissingDependencyError(
                f"{self.model_dir}: only mean-pooled, normalised sentence-transformers models run on the ONNX path")
        folder = ensure_export(self.model_dir)
        marker = json.loads((folder / CACHE_MARKER).read_text())
        self.dim = int(marker["dim"])
        self.name = name or ("st:all-MiniLM-L6-v2" if model_dir is None else f"st:{model_dir}")
        self.folder = folder
        self._tok = _tokenizer(folder, max_len)
        self._session = _session(folder / ONNX_FILE)

    def encode(self, texts: Sequence[str]) -> Embeddings:
        """(len(texts), dim) float32 unit vectors."""
        if not len(texts):
            return np.zeros((0, self.dim), dtype=np.float32)
        return _run(self._session, self._tok, texts, self.dim)

    def __repr__(self) -> str:
        return f"OnnxEncoder({self.name!r}, {self.folder})"
