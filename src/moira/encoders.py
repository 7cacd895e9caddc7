"""Text encoders: instruction and description text → L2-normalised embeddings.

Routers use them to compare instructions with meta-descriptions; the built-in policy backbone uses
them (frozen) to condition on the instruction. ``HashingEncoder`` is the in-library test double:
deterministic, dependency-free, and good enough to tell word-overlapping texts apart.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from moira.assets import cache_dir, minilm_path
from moira.types import Embeddings


@runtime_checkable
class TextEncoder(Protocol):
    """Anything that turns texts into unit-norm vectors."""

    #: identifies the model (part of every cache key)
    name: str
    dim: int

    def encode(self, texts: Sequence[str]) -> Embeddings:
        """(len(texts), dim) float32, each row of unit norm."""
        ...


class HashingEncoder:
    """Bag of word uni- and bigrams hashed into ``dim`` buckets (signed), L2-normalised."""

    def __init__(self, dim: int = 256):
        self.dim = dim
        self.name = f"hashing-{dim}"

    def encode(self, texts: Sequence[str]) -> Embeddings:
        out = np.zeros((len(texts), self.dim), dtype=np.float32)
        for i, text in enumerate(texts):
            words = re.findall(r"[a-z0-9]+", text.lower())
            grams = words + [f"{a} {b}" for a, b in zip(words, words[1:], strict=False)]
            for g in grams:
                h = int.from_bytes(hashlib.blake2b(g.encode(), digest_size=8).digest(), "little")
                out[i, h % self.dim] += 1.0 if (h >> 63) & 1 else -1.0
        norms = np.linalg.norm(out, axis=1, keepdims=True)
        return out / np.maximum(norms, 1e-12)


class SentenceTransformerEncoder:
    """A sentence-transformers model loaded from disk (default: the bundled all-MiniLM-L6-v2).

    Args:
        model: a local folder, or a model name already in the local Hugging Face cache.
            None loads the bundled all-MiniLM-L6-v2.
        device: torch device string.
        batch_size: encoding batch size.
    """

    def __init__(self, model: str | Path | None = None, device: str = "cpu", batch_size: int = 64):
        from sentence_transformers import SentenceTransformer

        from moira.errors import MissingDependencyError

        path = Path(model) if model is not None else minilm_path()
        label = "all-MiniLM-L6-v2" if model is None else str(model)
        try:
            # local_files_only: never reach for a hub at run time.
            self.model = SentenceTransformer(str(path), device=device, local_files_only=True)
        except OSError as err:
            raise MissingDependencyError(
                f"could not load the sentence-transformers model {label!r} from disk ({err}); "
                "pass a local folder, or a model already in the Hugging Face cache"
            ) from None
        self.name = f"st:{label}"
        get_dim = getattr(self.model, "get_embedding_dimension", None) or self.model.get_sentence_embedding_dimension
        self.dim = int(get_dim())
        self.batch_size = batch_size

    def encode(self, texts: Sequence[str]) -> Embeddings:
        emb = self.model.encode(
            list(texts), batch_size=self.batch_size, normalize_embeddings=True, convert_to_numpy=True,
            show_progress_bar=False,
        )
        return np.asarray(emb, dtype=np.float32).reshape(len(texts), self.dim)


class CachedEncoder:
    """Wraps an encoder with an on-disk cache keyed by the model name and the exact texts.

    Description embeddings are computed once per pool and model; a changed description changes
    the key, so a stale cache can never be read.
    """

    def __init__(self, inner: TextEncoder, folder: Path | None = None):
        self.inner = inner
        self.name, self.dim = inner.name, inner.dim
        self.folder = folder or cache_dir("embeddings")

    def key(self, texts: Sequence[str]) -> str:
        h = hashlib.sha256(self.name.encode())
        for t in texts:
            h.update(b"\x00" + t.encode())
        return h.hexdigest()[:32]

    def encode(self, texts: Sequence[str]) -> Embeddings:
        path = self.folder / f"{self.key(texts)}.npy"
        if path.is_file():
            try:
                emb = np.load(path)
                if emb.shape == (len(texts), self.dim):
                    return emb
            except (OSError, ValueError):
                pass  # a torn or foreign file: recompute and overwrite
        emb = self.inner.encode(texts)
        tmp = path.with_suffix(".tmp.npy")
        np.save(tmp, emb)
        tmp.replace(path)  # atomic: readers never see half a file
        return emb


@lru_cache(maxsize=4)
def default_encoder(model: str | None = None) -> SentenceTransformerEncoder:
    """The bundled MiniLM (or ``model``) through sentence-transformers, one instance per model per process.

    This is the text conditioning of the built-in policy backbone, in training and in serving: its
    adapters were trained on these exact embeddings, and the shipped pool is rebuilt bit for bit from
    them, so it stays on the arithmetic it was trained with. Routers use ``routing_encoder``.
    """
    return SentenceTransformerEncoder(model)


@lru_cache(maxsize=4)
def routing_encoder(model: str | None = None) -> TextEncoder:
    """The embedding router's encoder, one instance per model per process.

    The bundled MiniLM runs on ONNX Runtime (``moira.onnx_encoder``: no torch, no
    sentence-transformers; exported once on first use, then cached), with embeddings within 1e-5
    cosine of sentence-transformers', so the shipped calibration thresholds hold for it. A ``model``
    folder is loaded by sentence-transformers. Where the ONNX path cannot run (onnxruntime missing, an
    exporter that fails, or an export that fails its check against PyTorch) the bundled model falls
    back to sentence-transformers, with a warning.
    """
    if model is not None:
        return default_encoder(model)
    import warnings

    from moira.errors import MissingDependencyError
    from moira.onnx_encoder import ExportError, OnnxEncoder

    minilm_path()  # a missing model package is an error on either path, not a reason to fall back
    try:
        return OnnxEncoder()
    except (ExportError, MissingDependencyError) as err:
        warnings.warn(f"{err}; embedding with sentence-transformers instead (slower to start)", RuntimeWarning,
                      stacklevel=2)
        return default_encoder()
