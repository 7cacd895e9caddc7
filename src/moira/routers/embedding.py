"""Embedding-similarity router: argmax cosine(E(instruction), E(expert text)).

The paper's router, with all-MiniLM-L6-v2 by default. With several texts per expert (``examples``,
``all``) an expert's score is its best-matching text, optionally fused with its best description
and its best *template* similarity (rare words masked). An instruction no example comes close to
(``novelty_threshold``: a task the expert was never shown) is flagged ``novel`` and may lean on the
descriptions more (``novel_description_weight``). A linear probe over the same texts
(``probe_c``, ``moira.routers.probe``) can pick the expert instead, for tasks no example covers;
the fused score then stays the score that calibrated abstention thresholds.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from moira.encoders import CachedEncoder, TextEncoder, routing_encoder
from moira.errors import InputError
from moira.experts import DESCRIPTION_KINDS, ExpertPool
from moira.routers.base import ScoringRouter, ThresholdOptions, register_router, softmax
from moira.routers.probe import LinearProbe, slot_augment


#: A word belongs to the template vocabulary when at least this many of the pool's examples use it
#: (the default of ``template_min_df``).
TEMPLATE_MIN_DF = 3


def embedding_name(descriptions: str, description_weight: float = 0.0, template_weight: float = 0.0,
                   template_min_df: int = TEMPLATE_MIN_DF, probe_c: float | None = None, probe_augment: int = 0,
                   probe_template: bool = True, novelty_threshold: float | None = None,
                   novel_description_weight: float | None = None) -> str:
    """The router's name, "embedding/all+d0.3+t1+m5+n0.85d2+p100a20s": each option that changes
    decisions, only when in use (a calibration record is keyed by it). ``n0.85d2``: instructions
    whose best example similarity is below 0.85 are novel and weigh descriptions by 2; ``s``: the
    probe sees sentence embeddings only (``probe_template=False``)."""
    tags = [f"d{description_weight:g}"] if description_weight else []
    if template_weight:
        tags.append(f"t{template_weight:g}")
    uses_vocab = template_weight or (probe_c is not None and (probe_template or probe_augment))
    if uses_vocab and template_min_df != TEMPLATE_MIN_DF:
        tags.append(f"m{template_min_df}")
    if novelty_threshold is not None:
        tags.append(f"n{novelty_threshold:g}" + ("" if novel_description_weight is None else f"d{novel_description_weight:g}"))
    if probe_c is not None:
        tags.append(f"p{probe_c:g}" + (f"a{probe_augment}" if probe_augment else "") + ("" if probe_template else "s"))
    return f"embedding/{descriptions}" + "".join(f"+{t}" for t in tags)


class EmbeddingOptions(ThresholdOptions):
    """What a pool manifest may set for the embedding router (``routing.descriptions`` / ``.options``)."""

    descriptions: Literal["simple", "abstract", "examples", "all"] = "simple"
    # A sentence-transformers model folder instead of the bundled MiniLM.
    model: str | None = None
    # Softmax temperature over cosines (small: one model's cosines live in a narrow band).
    temperature: float = Field(default=0.05, gt=0.0)
    # Cache description embeddings on disk, keyed by model and text.
    cache: bool = True
    # Weight of the expert's best description similarity added to its best text similarity
    # (``examples`` / ``all``): keeps an unseen task near its expert's description.
    description_weight: float = Field(default=0.0, ge=0.0)
    # Weight of the template similarity (``examples`` / ``all``): the instruction and the examples
    # compared with their rare words (objects) masked, so "pick up the X and place it in the basket"
    # matches its suite's shape whatever the object.
    template_weight: float = Field(default=0.0, ge=0.0)
    # A word is in the template vocabulary when at least this many of the pool's examples use it;
    # higher masks more words (objects that recur in a few tasks of several experts too).
    template_min_df: int = Field(default=3, ge=1)
    # An instruction whose best cosine to any live example is below this is *novel* (flagged
    # "novel"): most likely a task no expert was shown (``examples`` / ``all``; None: no test).
    novelty_threshold: float | None = Field(default=None, gt=-1.0, le=1.0)
    # The description weight of a novel instruction's probabilities (None: ``description_weight``):
    # with no example to go by, the expert's description is the better guide. Scores, which the
    # abstention thresholds are calibrated on, keep ``description_weight``.
    novel_description_weight: float | None = Field(default=None, ge=0.0)
    # Inverse L2 strength C of a logistic-regression probe fitted at load on the expert's texts
    # (``examples`` / ``all``; see ``moira.routers.probe``): when set, the probe's posterior picks
    # the expert and the fused score stays the score that calibrated abstention thresholds.
    probe_c: float | None = Field(default=None, gt=0.0)
    # Slot-substituted copies of each example added to the probe's texts (0: none).
    probe_augment: int = Field(default=0, ge=0)
    # The probe also sees each text's template embedding (rare words masked) beside its embedding.
    probe_template: bool = True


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
        description_weight: fusion weight of the best description similarity (see ``EmbeddingOptions``).
        template_weight: fusion weight of the template similarity (see ``EmbeddingOptions``).
        score_threshold: abstain when the best score is below this (default: the pool's calibration).
        calibrated: use the pool's calibrated score threshold for this router.
        template_min_df: how many examples must use a word for it to be a template word.
        probe_c: inverse L2 strength of the linear probe (``moira.routers.probe``); None: no probe.
        probe_augment: slot-substituted copies of each example added to the probe's texts.
        probe_template: the probe also sees each text's template embedding.
        novelty_threshold: below this best example cosine an instruction is novel (see ``EmbeddingOptions``).
        novel_description_weight: the description weight of novel instructions' probabilities.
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
        description_weight: float = 0.0,
        template_weight: float = 0.0,
        score_threshold: float | None = None,
        calibrated: bool = True,
        template_min_df: int = TEMPLATE_MIN_DF,
        probe_c: float | None = None,
        probe_augment: int = 0,
        probe_template: bool = True,
        novelty_threshold: float | None = None,
        novel_description_weight: float | None = None,
    ):
        super().__init__(pool, threshold=threshold, top=top, score_threshold=score_threshold, calibrated=calibrated)
        if description_weight < 0 or template_weight < 0:
            raise InputError(f"description_weight and template_weight must be >= 0, got {description_weight}, {template_weight}")
        if not isinstance(template_min_df, int) or template_min_df < 1:
            raise InputError(f"template_min_df must be an integer >= 1, got {template_min_df!r}")
        if probe_c is not None and not probe_c > 0:
            raise InputError(f"probe_c must be > 0 (or None: no probe), got {probe_c}")
        if not isinstance(probe_augment, int) or probe_augment < 0:
            raise InputError(f"probe_augment must be an integer >= 0, got {probe_augment!r}")
        if novelty_threshold is not None and not -1.0 < novelty_threshold <= 1.0:
            raise InputError(f"novelty_threshold is a cosine: it must be in (-1, 1], got {novelty_threshold}")
        if novel_description_weight is not None and not novel_description_weight >= 0:
            raise InputError(f"novel_description_weight must be >= 0, got {novel_description_weight}")
        if novel_description_weight is not None and novelty_threshold is None:
            raise InputError("novel_description_weight needs novelty_threshold (which instructions are novel)")
        if descriptions not in DESCRIPTION_KINDS:
            raise InputError(f"descriptions must be one of {list(DESCRIPTION_KINDS)}, got {descriptions!r}")
        if temperature <= 0:
            raise InputError(f"temperature must be > 0, got {temperature}")
        self.descriptions = descriptions
        self.temperature = temperature
        self.encoder: TextEncoder = encoder if encoder is not None else routing_encoder(
            None if model is None else str(model)
        )
        uses_examples = descriptions in ("examples", "all") and any(e.examples for e in pool)
        self.description_weight = description_weight if uses_examples else 0.0
        self.template_weight = template_weight if uses_examples else 0.0
        self.template_min_df = template_min_df
        # The novelty test needs examples to be far from; with none, no instruction is novel.
        self.novelty_threshold = novelty_threshold if uses_examples else None
        self.novel_description_weight = novel_description_weight if self.novelty_threshold is not None else None
        # The probe needs several texts per expert: like the fusion weights, it is off without examples.
        self.probe_c = probe_c if uses_examples else None
        self.probe_augment = probe_augment if self.probe_c is not None else 0
        self.probe_template = bool(probe_template)
        self.name = embedding_name(descriptions, self.description_weight, self.template_weight, template_min_df,
                                   self.probe_c, self.probe_augment, self.probe_template, self.novelty_threshold,
                                   self.novel_description_weight)
        # One row per text; each row knows its expert (column in pool.ids) and its task (for LOO).
        rows, owner, task, backup, example = [], [], [], [], []
        for k, e in enumerate(pool):
            if descriptions in ("examples", "all") and e.examples:
                if descriptions == "all":
                    for d in (e.descriptions.simple, e.descriptions.abstract):
                        rows.append(d), owner.append(k), task.append(None), backup.append(False)
                for x in e.examples:
                    rows.append(x.instruction), owner.append(k), task.append(x.task), backup.append(False)
                    example.append(len(rows) - 1)
                # Used only when leave-one-out hides every other text of this expert.
                rows.append(e.descriptions.simple), owner.append(k), task.append(None), backup.append(True)
            else:
                text = e.descriptions.abstract if descriptions == "abstract" else e.descriptions.simple
                rows.append(text), owner.append(k), task.append(None), backup.append(False)
        enc = CachedEncoder(self.encoder) if cache else self.encoder
        self._enc = enc
        self._rows = rows
        self._emb = enc.encode(rows)  # (R, D)
        self._owner = np.asarray(owner)
        self._task = np.asarray(task, dtype=object)
        self._backup = np.asarray(backup)
        self._has_tasks = any(t is not None for t in task)
        # One text per expert, in pool order: the similarity row is already the score row.
        self._one_per_expert = len(rows) == len(pool) and not self._backup.any()
        # Example instruction rows, with or without a task id (the novelty test's reference texts,
        # the template rows); every other row is a description (the simple one is also the backup
        # row in examples mode).
        self._is_example = np.zeros(len(rows), dtype=bool)
        self._is_example[example] = True
        self._live: dict[str | None, np.ndarray] = {}
        self._templates: dict[str | None, tuple[frozenset[str], np.ndarray]] = {}
        self._probes: dict[str | None, LinearProbe | None] = {}
        if self.probe_c is not None:
            self._probe(None)  # bad data fails at construction, not at the first query

    @property
    def model_name(self) -> str:
        return self.encoder.name

    # -- template similarity ----------------------------------------------------------------------
    def _template_state(self, exclude: str | None) -> tuple[frozenset[str], np.ndarray]:
        """(template vocabulary, (R, D) template embeddings of the example rows) with ``exclude``'s
        examples hidden: the vocabulary is the words of at least ``template_min_df`` live examples,
        so a hidden task leaves no trace in it."""
        hit = self._templates.get(exclude)
        if hit is not None:
            return hit
        vocab = self._vocab(exclude)
        emb = np.zeros_like(self._emb)
        ex_rows = np.flatnonzero(self._is_example).tolist()
        if ex_rows:
            emb[ex_rows] = self._enc.encode([mask_rare_words(self._rows[i], vocab) for i in ex_rows])
        self._templates[exclude] = (vocab, emb)
        return vocab, emb

    def _vocab(self, exclude: str | None) -> frozenset[str]:
        """The template vocabulary: words used by at least ``template_min_df`` live examples."""
        df: dict[str, int] = {}
        for i, t in enumerate(self._task):
            if self._is_example[i] and (t is None or t != exclude):
                for w in set(_words(self._rows[i])):
                    df[w] = df.get(w, 0) + 1
        return frozenset(w for w, c in df.items() if c >= self.template_min_df)

    def _template_sims(self, instructions: list[str], exclude_tasks: list[str | None]) -> np.ndarray:
        """(N, R) cosine between each masked instruction and each masked example (0 for other rows)."""
        out = np.zeros((len(instructions), len(self._rows)), dtype=np.float32)
        groups: dict[str | None, list[int]] = {}
        for i, ex in enumerate(exclude_tasks):
            groups.setdefault(ex if self._has_tasks else None, []).append(i)
        for ex, idx in groups.items():
            vocab, emb = self._template_state(ex)
            q = self.encoder.encode([mask_rare_words(instructions[i], vocab) for i in idx])
            out[idx] = q @ emb.T
        return out

    # -- linear probe ------------------------------------------------------------------------------
    def _probe_features(self, texts: list[str], vocab: frozenset[str], emb: np.ndarray | None = None,
                        query: bool = False) -> np.ndarray:
        """(N, D) embeddings of ``texts``, with (N, D) template embeddings beside them (``probe_template``).
        Queries are encoded without the disk cache (which is for the pool's own texts)."""
        enc = self.encoder if query else self._enc
        emb = enc.encode(texts) if emb is None else emb
        if not self.probe_template:
            return emb
        return np.hstack([emb, enc.encode([mask_rare_words(t, vocab) for t in texts])])

    def _probe(self, exclude: str | None) -> LinearProbe | None:
        """The probe fitted with ``exclude``'s examples hidden (cached); None when fewer than two
        experts have texts left (the softmax over fused scores then decides)."""
        key = exclude if self._has_tasks else None
        if key in self._probes:
            return self._probes[key]
        vocab = self._vocab(key)
        live = [i for i, t in enumerate(self._task) if (t is None and not self._backup[i]) or (t is not None and t != key)]
        have = {int(self._owner[i]) for i in live}
        live += [i for i in np.flatnonzero(self._backup) if int(self._owner[i]) not in have]
        texts = [self._rows[i] for i in live]
        labels = [int(self._owner[i]) for i in live]
        feats = self._probe_features(texts, vocab, emb=self._emb[live])
        if self.probe_augment:
            ex = [i for i in live if self._is_example[i]]
            aug_t, aug_y = slot_augment([self._rows[i] for i in ex], [int(self._owner[i]) for i in ex], vocab,
                                        self.probe_augment)
            if aug_t:
                feats = np.vstack([feats, self._probe_features(aug_t, vocab)])
                labels += aug_y
        probe = LinearProbe(feats, labels, len(self.pool), c=float(self.probe_c)) if len(set(labels)) >= 2 else None
        self._probes[key] = probe
        return probe

    def _probe_probs(self, instructions: list[str], exclude_tasks: list[str | None], q: np.ndarray,
                     probs: np.ndarray) -> np.ndarray:
        """``probs`` with each row the probe's posterior where a probe could be fitted."""
        out = np.array(probs, dtype=np.float64)
        groups: dict[str | None, list[int]] = {}
        for i, ex in enumerate(exclude_tasks):
            groups.setdefault(ex if self._has_tasks else None, []).append(i)
        for ex, idx in groups.items():
            probe = self._probe(ex)
            if probe is None:
                continue
            vocab = self._vocab(ex)
            feats = self._probe_features([instructions[i] for i in idx], vocab, emb=q[idx], query=True)
            out[idx] = probe.predict_proba(feats)
        return out

    def score_batch(self, instructions, exclude_tasks):
        q = self.encoder.encode(instructions)  # (N, D)
        scores, probs, raw, flags = self._score_batch(instructions, exclude_tasks, q)
        if self.probe_c is not None:
            probs = self._probe_probs(list(instructions), list(exclude_tasks), q, probs)
        return scores, probs, raw, flags

    def _novel(self, sim: np.ndarray, exclude_tasks) -> np.ndarray:
        """(N,) True where an instruction's best cosine to any live example row is below
        ``novelty_threshold`` (or no example is live): no example of any task comes close."""
        if self.novelty_threshold is None:
            return np.zeros(len(sim), dtype=bool)
        out = np.ones(len(sim), dtype=bool)
        for i, ex in enumerate(exclude_tasks):
            # Every live example row, with or without a task id (an example with none is never hidden).
            live = self._live_rows(ex) & self._is_example
            if live.any():
                out[i] = not float(sim[i][live].max()) >= self.novelty_threshold
        return out

    def _live_rows(self, exclude: str | None) -> np.ndarray:
        """(R,) the rows a query may match: every row but the backup descriptions and, under
        leave-one-out, ``exclude``'s examples (cached per excluded task)."""
        key = exclude if self._has_tasks else None
        hit = self._live.get(key)
        if hit is None:
            hit = ~self._backup if key is None else ~self._backup & (self._task != key)
            self._live[key] = hit
        return hit

    def _score_batch(self, instructions, exclude_tasks, q):
        sim = q @ self._emb.T  # (N, R)
        novel = self._novel(sim, exclude_tasks)
        flags = [["novel"] if n else [] for n in novel]
        if self.description_weight or self.template_weight or self.novel_description_weight is not None:
            return self._fused(instructions, exclude_tasks, sim, novel, flags)
        if self._one_per_expert:
            return sim, softmax(sim, self.temperature), [None] * len(instructions), flags
        K = len(self.pool)
        neg = np.float32(-np.inf)
        out = np.full((len(instructions), K), neg, dtype=np.float32)
        for i, ex in enumerate(exclude_tasks):
            s = np.where(self._live_rows(ex), sim[i], neg)
            np.maximum.at(out[i], self._owner, s)
            # Experts left with no live text fall back to their simple description.
            empty = np.isneginf(out[i])
            if empty.any():
                b = np.where(self._backup & empty[self._owner], sim[i], neg)
                np.maximum.at(out[i], self._owner, b)
        return out, softmax(out, self.temperature), [None] * len(instructions), flags

    def _fused(self, instructions, exclude_tasks, sim, novel, flags):
        """score_k = best text similarity + description_weight × best description similarity
        + template_weight × best template similarity over the expert's live examples. A novel
        instruction's probabilities use ``novel_description_weight`` instead (when set); its
        scores, which abstention is calibrated on, do not."""
        K = len(self.pool)
        neg = np.float32(-np.inf)
        tsim = self._template_sims(list(instructions), list(exclude_tasks)) if self.template_weight else None
        out = np.zeros((len(instructions), K), dtype=np.float32)
        # What the probabilities are computed from: the scores, except on novel rows.
        logits = out.copy()
        ndw = self.novel_description_weight
        desc = ~self._is_example
        for i, ex in enumerate(exclude_tasks):
            live = self._live_rows(ex)
            best = np.full(K, neg, dtype=np.float32)
            np.maximum.at(best, self._owner, np.where(live, sim[i], neg))
            d = np.full(K, neg, dtype=np.float32)
            np.maximum.at(d, self._owner, np.where(desc, sim[i], neg))
            best = np.where(np.isneginf(best), d, best)
            tmpl = np.zeros(K, dtype=np.float32)
            if tsim is not None:
                t = np.full(K, neg, dtype=np.float32)
                np.maximum.at(t, self._owner, np.where(live & ~desc, tsim[i], neg))
                tmpl = self.template_weight * np.where(np.isneginf(t), 0.0, t)
            out[i] = best + self.description_weight * d + tmpl
            logits[i] = best + ndw * d + tmpl if novel[i] and ndw is not None else out[i]
        return out, softmax(logits, self.temperature), [None] * len(instructions), flags



def _words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9']+", text.lower())


def mask_rare_words(text: str, vocab: frozenset[str] | set[str]) -> str:
    """``text`` with every word outside ``vocab`` replaced by "x" (runs of them by one "x"):
    "pick up the alphabet soup and place it in the basket" → "pick up the x and place it in the basket"."""
    out: list[str] = []
    for w in _words(text):
        tok = w if w in vocab else "x"
        if not (tok == "x" and out and out[-1] == "x"):
            out.append(tok)
    return " ".join(out) or "x"
