"""Embedding-similarity router: argmax cosine(E(instruction), E(expert text)).

The paper's router, with all-MiniLM-L6-v2 by default. With several texts per expert (``examples``,
``all``) an expert's score is its best-matching text.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from moira.encoders import CachedEncoder, TextEncoder, default_encoder
from moira.errors import InputError
from moira.experts import DESCRIPTION_KINDS, ExpertPool
from moira.routers.base import ScoringRouter, ThresholdOptions, register_router, softmax


class EmbeddingOptions(ThresholdOptions):
    """What a pool manifest may set for the embedding router (``routing.descriptions`` / ``.options``)."""

    descriptions: Literal["simple", "abstract", "examples", "all"] = "simple"
    # A sentence-transformers model folder instead of the bundled MiniLM.
    model: str | None = None
    # Softmax temperature over cosines (small: one model's cosines live in a narrow band).
    temperature: float = Field(default=0.05, gt=0.0)
    # Cache description embeddings on disk, keyed by model and text.
    cache: bool = True


@register_router("embedding", options=EmbeddingOptions)
class EmbeddingRouter(ScoringRouter):
    """Cosine similarity between the instruction and each expert's meta-description(s).

    Args:
        pool: the experts.
        descriptions: "simple", "abstract", "examples" (max over example instructions) or "all".
        encoder: a ``TextEncoder``; default the bundled MiniLM (or ``model``).
        model: a sentence-transformers model folder, instead of the bundled MiniLM.
        temperature: softmax temperature turning cosines into probabilities (confidence). Cosines
            of one sentence model live in a narrow band, so a small temperature is needed for the
            probabilities to mean anything.
        threshold: abstention threshold on the top probability (default: the pool's).
        cache: cache description embeddings on disk, keyed by model and text.
        top: keep only the ``top`` experts in each decision record.
    """

    def __init__(
        self,
        pool: ExpertPool,
        descriptions: str = "simple",
        encoder: TextEncoder | None = None,
        model: str | Path | None = None,
        temperature: float = 0.05,
        threshold: float | None = None,
        cache: bool = True,
        top: int | None = None,
    ):
        super().__init__(pool, threshold=threshold, top=top)
        if descriptions not in DESCRIPTION_KINDS:
            raise InputError(f"descriptions must be one of {list(DESCRIPTION_KINDS)}, got {descriptions!r}")
        if temperature <= 0:
            raise InputError(f"temperature must be > 0, got {temperature}")
        self.descriptions = descriptions
        self.temperature = temperature
        self.encoder: TextEncoder = encoder if encoder is not None else default_encoder(
            None if model is None else str(model)
        )
        self.name = f"embedding/{descriptions}"
        # One row per text; each row knows its expert (column in pool.ids) and its task (for LOO).
        rows, owner, task, backup = [], [], [], []
        for k, e in enumerate(pool):
            if descriptions in ("examples", "all") and e.examples:
                if descriptions == "all":
                    for d in (e.descriptions.simple, e.descriptions.abstract):
                        rows.append(d), owner.append(k), task.append(None), backup.append(False)
                for x in e.examples:
                    rows.append(x.instruction), owner.append(k), task.append(x.task), backup.append(False)
                # Used only when leave-one-out hides every other text of this expert.
                rows.append(e.descriptions.simple), owner.append(k), task.append(None), backup.append(True)
            else:
                text = e.descriptions.abstract if descriptions == "abstract" else e.descriptions.simple
                rows.append(text), owner.append(k), task.append(None), backup.append(False)
        enc = CachedEncoder(self.encoder) if cache else self.encoder
        self._emb = enc.encode(rows)  # (R, D)
        self._owner = np.asarray(owner)
        self._task = np.asarray(task, dtype=object)
        self._backup = np.asarray(backup)
        self._has_tasks = any(t is not None for t in task)
        # One text per expert, in pool order: the similarity row is already the score row.
        self._one_per_expert = len(rows) == len(pool) and not self._backup.any()

    def score_batch(self, instructions, exclude_tasks):
        q = self.encoder.encode(instructions)  # (N, D)
        sim = q @ self._emb.T  # (N, R)
        if self._one_per_expert:
            return sim, softmax(sim, self.temperature), [None] * len(instructions), [[] for _ in instructions]
        K = len(self.pool)
        neg = np.float32(-np.inf)
        out = np.full((len(instructions), K), neg, dtype=np.float32)
        for i, ex in enumerate(exclude_tasks):
            live = ~self._backup
            if ex is not None and self._has_tasks:
                live &= self._task != ex
            s = np.where(live, sim[i], neg)
            np.maximum.at(out[i], self._owner, s)
            # Experts left with no live text fall back to their simple description.
            empty = np.isneginf(out[i])
            if empty.any():
                b = np.where(self._backup & empty[self._owner], sim[i], neg)
                np.maximum.at(out[i], self._owner, b)
        return out, softmax(out, self.temperature), [None] * len(instructions), [[] for _ in instructions]
