"""A linear probe over the embedding router's own texts, for tasks no expert has an example of.

Max-similarity over examples asks "which single example is nearest?", and for an unseen task the
nearest example is often one that shares its *objects*, not its *shape*: "place the alphabet soup
and the cream cheese box into the basket" is nearest to the Object suite's "pick up the alphabet
soup and place it in the basket", while its own suite says "put both the X and the Y in the
basket". A multinomial logistic regression fitted on the expert's texts (its examples and
descriptions, MiniLM embeddings, optionally with their template embeddings beside them) learns
which *directions* separate the experts, and those are the shapes, shared by all of an expert's
tasks, more than the objects, shared across experts.

**Slot substitution** (``slot_augment``) pushes the same way: each example's slot phrases (runs of
words outside the pool's template vocabulary, i.e. its objects and places) are replaced by slot
phrases of other examples, so the probe sees every expert's shape with every object and cannot
rely on the objects. The copies are deterministic (a fixed rotation through the sorted slot
inventory), so a router built twice decides the same way.

The probe is fitted when the router is built, from the manifest alone (a fraction of a second for
a few dozen texts; slot-substituted copies are encoded once and cached on disk like the
descriptions): adding an expert is still editing a manifest. With leave-one-task-out the probe is
refitted without the hidden task's examples (and its words leave the template vocabulary).
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np

from moira.errors import InputError

__all__ = ["LinearProbe", "slot_augment", "split_slots"]


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9']+", text.lower())


def split_slots(text: str, vocab: frozenset[str] | set[str]) -> tuple[list[str | None], list[str]]:
    """(shape, slot phrases) of ``text``: the shape lists its template words with ``None`` where a
    run of words outside ``vocab`` stood; the slots are those runs, in order.

    "pick up the alphabet soup and place it in the basket" →
    (["pick", "up", "the", None, "and", ...], ["alphabet soup"]).
    """
    shape: list[str | None] = []
    slots: list[str] = []
    run: list[str] = []
    for w in [*_words(text), None]:
        if w is not None and w not in vocab:
            run.append(w)
            continue
        if run:
            slots.append(" ".join(run))
            shape.append(None)
            run = []
        if w is not None:
            shape.append(w)
    return shape, slots


def slot_augment(
    texts: Sequence[str], labels: Sequence[int], vocab: frozenset[str] | set[str], copies: int
) -> tuple[list[str], list[int]]:
    """``copies`` slot-substituted variants of each text with slots (labels kept), deterministic.

    The slot inventory is every distinct slot phrase of ``texts``, sorted; copy ``r`` of text ``i``
    fills its ``j``-th slot with inventory entry ``(i + r * step + j) mod L``, ``step = L // copies``
    (at least 1), so the copies spread over the whole inventory. A copy equal to its source, or to
    an earlier copy, is dropped.

    Raises:
        InputError: ``copies`` < 0, or texts and labels of different lengths.
    """
    if copies < 0:
        raise InputError(f"copies must be >= 0, got {copies}")
    if len(texts) != len(labels):
        raise InputError(f"slot_augment got {len(texts)} texts and {len(labels)} labels")
    parsed = [split_slots(t, vocab) for t in texts]
    inventory = sorted({s for _, slots in parsed for s in slots})
    out_t: list[str] = []
    out_y: list[int] = []
    if copies == 0 or not inventory:
        return out_t, out_y
    L = len(inventory)
    step = max(1, L // copies)
    for i, ((shape, slots), y) in enumerate(zip(parsed, labels, strict=True)):
        if not slots:
            continue
        seen = {" ".join(_words(texts[i]))}
        for r in range(copies):
            fill = iter(inventory[(i + r * step + j) % L] for j in range(len(slots)))
            text = " ".join(w if w is not None else next(fill) for w in shape)
            if text not in seen:
                seen.add(text)
                out_t.append(text)
                out_y.append(int(y))
    return out_t, out_y


class LinearProbe:
    """Multinomial logistic regression (L2, lbfgs) from feature rows to expert indices.

    Args:
        features: (R, F) training rows.
        labels: (R,) expert index of each row, in ``range(n_experts)``.
        n_experts: K; experts with no training row get probability 0.
        c: inverse L2 strength (scikit-learn's ``C``); large: fit the texts closely.

    Raises:
        InputError: fewer than two experts have rows, c <= 0, or shapes that do not match.
    """

    def __init__(self, features: np.ndarray, labels: Sequence[int], n_experts: int, c: float = 100.0):
        from sklearn.linear_model import LogisticRegression

        if not c > 0:
            raise InputError(f"probe C must be > 0, got {c}")
        features = np.asarray(features, dtype=np.float64)
        y = np.asarray(labels, dtype=np.int64)
        if features.ndim != 2 or len(features) != len(y):
            raise InputError(f"probe features {features.shape} do not match {len(y)} labels")
        if y.size and (y.min() < 0 or y.max() >= n_experts):
            raise InputError(f"probe labels must be in [0, {n_experts}), got {y.min()}..{y.max()}")
        if len(set(y.tolist())) < 2:
            raise InputError("a probe needs texts of at least two experts")
        self.n_experts = n_experts
        self.model = LogisticRegression(C=c, max_iter=3000).fit(features, y)

    def predict_proba(self, features: np.ndarray) -> np.ndarray:
        """(N, K) expert probabilities of each feature row (rows sum to 1)."""
        p = self.model.predict_proba(np.asarray(features, dtype=np.float64))
        out = np.zeros((len(p), self.n_experts))
        out[:, self.model.classes_] = p
        return out
