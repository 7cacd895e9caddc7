"""Word coverage: how much of an instruction's wording a text of the pool contains.

A sentence embedding of a two-to-five-word request ("cream cheese in basket") lands between its
expert's examples and another expert's that share an object; the words themselves are plainer
evidence: every content word of the request is in "pick up the cream cheese and place it in the
basket", one fewer in "put the cream cheese in the bowl". ``CoverageIndex.coverage`` is the share of
an instruction's words a text contains, each word weighted by its inverse document frequency over
the pool's live texts (log(N / df)), so a word every text uses ("the", "pick") weighs nothing and
an object or a verb that singles out a task weighs most. A word no live text uses counts against
every text alike (idf log(2N)). The embedding router adds ``lexical_weight`` × each expert's best
coverage to its fused score (``moira.routers.embedding``). Sparse lexical evidence beside dense
similarity is the hybrid retrieval of search engines (BM25 beside embeddings); this is its
query-side recall form, with nothing fitted.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from moira.routers.normalize import words

__all__ = ["CoverageIndex"]


@dataclass(frozen=True)
class CoverageIndex:
    """The word sets of a pool's texts and their inverse document frequencies.

    Args:
        rows: the words of each text, in router row order.
        live: which rows are live (the IDF counts only them; under leave-one-out the hidden task's
            examples are not).
    """

    rows: tuple[frozenset[str], ...]
    idf: dict[str, float]
    unseen_idf: float

    @classmethod
    def build(cls, texts: Sequence[str], live: Sequence[bool] | np.ndarray) -> CoverageIndex:
        rows = tuple(frozenset(words(t)) for t in texts)
        live_rows = [r for r, ok in zip(rows, live, strict=True) if ok]
        n = max(len(live_rows), 1)
        df: dict[str, int] = {}
        for r in live_rows:
            for w in r:
                df[w] = df.get(w, 0) + 1
        return cls(rows, {w: math.log(n / c) for w, c in df.items()}, math.log(2 * n))

    def coverage(self, text: str) -> np.ndarray:
        """(R,) the idf-weighted share of ``text``'s distinct words that each row contains, in [0, 1]."""
        q = {w: self.idf.get(w, self.unseen_idf) for w in set(words(text))}
        total = sum(q.values())
        out = np.zeros(len(self.rows), dtype=np.float32)
        if total <= 0:
            return out
        for i, r in enumerate(self.rows):
            out[i] = sum(v for w, v in q.items() if w in r) / total
        return out
