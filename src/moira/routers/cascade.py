"""Cascade router: the embedding router shortlists, the prompt router decides.

Embedding similarity is cheap at any pool size (one encoder pass per query, a matrix product over
cached description embeddings); an LM is better at telling close experts apart but costs grow with
the number of experts it reads. The cascade keeps the LM's quality at the embedding router's
scale: MiniLM picks the ``shortlist`` best experts, a ``PromptRouter`` over just those (a sub-pool,
built once per distinct shortlist and cached) chooses among them.

The LM is asked only about near-ties (``gate``: the embedding stage's best two probabilities within
0.05 by default), so the cascade keeps its embedding stage's decision wherever that stage is sure.
With ``gate_on="novelty"`` it is asked instead about the instructions the embedding stage flags
novel (no example of any task comes close: most likely a task no expert was shown), the case the
embedding stage is worst at; with ``lm_weight`` its probabilities multiply the stage's
(``p_emb · p_lm ** lm_weight``, renormalised) instead of replacing them.

The decision covers all K experts: shortlisted experts carry the LM's probabilities (they sum to
1), every other expert probability 0. ``scores`` are the embedding cosines for every expert, so the
ranking is "shortlisted by LM probability, then the rest by cosine" (ties in probability broken by
cosine).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, field_validator

from moira.encoders import TextEncoder
from moira.errors import InputError
from moira.experts import ExpertPool
from moira.lru import LRU
from moira.routers.base import ScoringRouter, ThresholdOptions, register_router, softmax
from moira.routers.embedding import EmbeddingOptions, EmbeddingRouter
from moira.routers.lm import make_backend
from moira.routers.prompt import PROMPT_DESCRIPTIONS, PromptOptions, PromptRouter
from moira.schemas import check_schema, unknown_key_message


#: The default gate, tuned on the dev half (rephrasings of every built-in pool, with and without
#: each task's own examples hidden; SmolLM2-135M channel over the best two; the widest gate at the
#: dev optimum). With the zero-shot LIBERO stages (docs/results/routing-cascade-gate-dev.json) the
#: summed macro-F1 of the eight dev cells was 7.484 for probability gates 0 and 0.05, 7.469 at 0.1,
#: 7.479 at 0.2, 7.476 at 0.3, 7.462 at 0.5: the 135M LM corrected a few dev decisions and broke as
#: many, so only the nearest ties reach it. (With the fitted probe as the LIBERO stage it had been 0.1.)
DEFAULT_GATE = 0.05
DEFAULT_GATE_ON = "probability"


#: The pool's embedding options that shape the shortlist stage, derived from EmbeddingOptions so a new
#: scoring option is never left out (thresholds are the cascade's own; texts, model and cache are set apart).
EMBEDDING_STAGE_OPTIONS = tuple(f for f in EmbeddingOptions.model_fields
                                if f not in ThresholdOptions.model_fields and f not in ("descriptions", "model", "cache"))


def embedding_stage_problem(options: Mapping[str, Any], check_values: bool = True) -> str | None:
    """What is wrong with a cascade's ``embedding_options`` (None: nothing): unknown keys, with
    did-you-mean, or (``check_values``) values ``EmbeddingOptions`` refuses."""
    unknown = sorted(set(options) - set(EMBEDDING_STAGE_OPTIONS))
    if unknown:
        return (f"unknown keys {unknown}: "
                + unknown_key_message(unknown[0], list(EMBEDDING_STAGE_OPTIONS), "option", "of the embedding stage"))
    bad = check_schema(EmbeddingOptions, options, "option", "of the embedding stage") if check_values else []
    return "; ".join(f"{p.loc}: {p.message}" + (f" (got {p.value!r})" if p.has_value else "") for p in bad) or None


class CascadeOptions(PromptOptions):
    """What a pool manifest may set for the cascade router: the prompt router's options (passed to
    every sub-router) plus the shortlist stage's."""

    shortlist: int = Field(default=4, ge=1)
    # The LM decides only when the embedding stage's best two are closer than this; 0: never (the
    # embedding router), a large value: always (the old cascade).
    gate: float = Field(default=DEFAULT_GATE, ge=0.0)
    # What the gate measures: "score" (the gap between the stage's best two scores, cosine units;
    # negative where a probe ranks an expert with the lower score first) or "probability" (the gap
    # between its best two probabilities).
    gate_on: Literal["score", "probability", "novelty"] = DEFAULT_GATE_ON
    # None: the LM's probabilities replace the stage's on the rows it is asked about; a number λ:
    # they are multiplied, p_emb · p_lm ** λ (a product of experts).
    lm_weight: float | None = Field(default=None, ge=0.0)
    # The shortlist stage's embedding options (``EmbeddingOptions``), over the pool's own when its
    # recommended router is the embedding router.
    embedding_options: dict[str, Any] = Field(default_factory=dict)
    embedding_descriptions: Literal["simple", "abstract", "examples", "all"] | None = None
    embedding_model: str | None = None
    max_subrouters: int = Field(default=256, ge=1)

    @field_validator("embedding_options")
    @classmethod
    def _known_stage_options(cls, v: dict[str, Any]) -> dict[str, Any]:
        # A manifest is validated whole at load: a typo inside embedding_options is caught there,
        # not when the router is first built.
        problem = embedding_stage_problem(v)
        if problem:
            raise ValueError(problem)
        return v


#: What ``gate`` can measure (``gate_on``).
GATE_KINDS = ("score", "probability", "novelty")

@register_router("cascade", options=CascadeOptions)
class CascadeRouter(ScoringRouter):
    """Embedding shortlist, then a prompt-LM choice among the shortlisted experts.

    Args:
        pool: the experts.
        shortlist: how many experts the embedding router passes on (m; default 4).
        descriptions: description kind for both stages (``simple``, ``abstract`` or ``all``).
        embedding_descriptions: the shortlist stage's kind when it should differ (e.g. ``examples``,
            which is strong on trained tasks).
        encoder: a ``TextEncoder`` for the shortlist stage (default the bundled MiniLM).
        embedding_model: a sentence-transformers folder instead of the bundled MiniLM.
        model: the LM's model folder or .gguf file (see ``PromptRouter``; default the bundled SmolLM2).
        backend: an ``LMBackend`` (or "transformers" / "openai"), shared by every sub-router.
        endpoint: an OpenAI-compatible server's base URL, instead of a local model.
        api_model: the model name the endpoint serves.
        api_key: the endpoint's API key.
        timeout: seconds to wait for the endpoint.
        max_subrouters: how many shortlists keep a built prompt router (LRU).
        gate: the LM decides only where the embedding stage's best two are closer than this
            (0: never, the cascade is its embedding stage); elsewhere the stage decides.
        gate_on: what ``gate`` measures: ``"score"``, the gap between the stage's best two scores
            (negative where its probe ranks the lower-scored expert first, so a disagreement
            between probe and score always goes to the LM), or ``"probability"``, their
            probability gap; ``"novelty"`` ignores ``gate`` and asks the LM about every instruction
            the stage flags novel (its ``novelty_threshold`` must be set).
        lm_weight: None: the LM's probabilities replace the stage's where it is asked; λ: the
            product ``p_emb · p_lm ** λ``, renormalised over the shortlist.
        embedding_options: the shortlist stage's ``EmbeddingRouter`` options (over the pool's own
            when its recommended router is the embedding router).
        threshold: abstention threshold on the top probability (default: the pool's).
        top: keep only the ``top`` experts in each decision record.
        **prompt_options: passed to every ``PromptRouter`` (``mode``, ``calibrate``, ``shots``, ...).
    """

    def __init__(
        self,
        pool: ExpertPool,
        shortlist: int = 4,
        descriptions: str = "simple",
        embedding_descriptions: str | None = None,
        encoder: TextEncoder | None = None,
        embedding_model: str | Path | None = None,
        model: str | Path | None = None,
        backend: Any = None,
        endpoint: str | None = None,
        api_model: str | None = None,
        api_key: str | None = None,
        timeout: float = 30.0,
        max_subrouters: int = 256,
        threshold: float | None = None,
        top: int | None = None,
        gate: float = DEFAULT_GATE,
        gate_on: str = DEFAULT_GATE_ON,
        lm_weight: float | None = None,
        embedding_options: dict[str, Any] | None = None,
        score_threshold: float | None = None,
        calibrated: bool = True,
        **prompt_options: Any,
    ):
        super().__init__(pool, threshold=threshold, top=top, score_threshold=score_threshold, calibrated=calibrated)
        if gate < 0:
            raise InputError(f"gate must be >= 0, got {gate}")
        if gate_on not in GATE_KINDS:
            raise InputError(f"gate_on must be one of {list(GATE_KINDS)}, got {gate_on!r}")
        if lm_weight is not None and not lm_weight >= 0:
            raise InputError(f"lm_weight must be >= 0 (or None: the LM's probabilities replace the stage's), got {lm_weight}")
        # Values are the stage's to check (EmbeddingRouter), as for any caller in Python.
        problem = embedding_stage_problem(embedding_options or {}, check_values=False)
        if problem:
            raise InputError(f"embedding_options has {problem}")
        self.gate = gate
        self.gate_on = gate_on
        self.lm_weight = lm_weight
        if shortlist < 1:
            raise InputError(f"shortlist must be >= 1, got {shortlist}")
        if max_subrouters < 1:
            raise InputError(f"max_subrouters must be >= 1, got {max_subrouters}")
        if descriptions not in PROMPT_DESCRIPTIONS:
            raise InputError(f"descriptions must be one of {list(PROMPT_DESCRIPTIONS)} for the cascade router, "
                             f"got {descriptions!r} (embedding_descriptions= sets the shortlist stage's kind)")
        self.shortlist = min(shortlist, len(pool))
        self.descriptions = descriptions
        # The shortlist stage defaults to the pool's recommended embedding router (its texts and
        # options), so the cascade starts from the better of its parts.
        rec = pool.manifest.routing
        emb_kw: dict[str, Any] = {}
        if embedding_descriptions is None and rec.router == "embedding":
            embedding_descriptions = rec.descriptions
            emb_kw = {k: v for k, v in rec.options.items() if k in EMBEDDING_STAGE_OPTIONS}
        emb_kw.update(embedding_options or {})
        self.embedding = EmbeddingRouter(pool, descriptions=embedding_descriptions or descriptions,
                                         encoder=encoder, model=embedding_model, **emb_kw)
        if gate_on == "novelty" and self.embedding.novelty_threshold is None:
            raise InputError("gate_on='novelty' needs the embedding stage's novelty_threshold (embedding_options="
                             "{'novelty_threshold': 0.9}) and example instructions in the pool")
        self.lm = make_backend(backend, model=model, endpoint=endpoint, api_model=api_model, api_key=api_key,
                               timeout=timeout)
        self.prompt_options = {"descriptions": descriptions, **prompt_options}
        # Thread-safe: an Engine used from several threads routes outside its own lock.
        self._subs: LRU[tuple[int, ...], PromptRouter] = LRU(max_subrouters)
        mode = prompt_options.get("mode", "channel")
        self.name = (f"cascade/{mode}/{descriptions}/m{self.shortlist}"
                     + (f"/g{gate:g}" if gate != DEFAULT_GATE and gate_on != "novelty" else "")
                     + (f"/{gate_on}" if gate_on != DEFAULT_GATE_ON else "")
                     + (f"/l{lm_weight:g}" if lm_weight is not None else ""))
        # Build one sub-router now, so bad prompt options fail at construction, not at first query
        # (a local LM given by path is not loaded by this: it loads for the first instruction that reaches it).
        self._sub(tuple(range(self.shortlist)))

    @property
    def model_name(self) -> str:
        return self.embedding.model_name

    @property
    def max_subrouters(self) -> int:
        """How many shortlists keep a built prompt router (the cache's bound)."""
        return self._subs.capacity

    @property
    def score_threshold(self) -> float | None:
        """The cascade's scores are its embedding stage's, so it abstains exactly where its embedding
        stage does: the threshold is the stage's calibration, keyed by the stage's own name, which
        names every option that shapes the scores. A record under the cascade's name is not read:
        that name does not say which stage it was calibrated on (``embedding_options`` or
        ``embedding_descriptions`` other than the calibrated ones share it), so it could carry a
        threshold on another score scale."""
        if self._score_threshold is not None or not self.calibrated:
            return self._score_threshold
        return self.embedding.score_threshold

    def _sub(self, members: tuple[int, ...]) -> PromptRouter:
        """The prompt router over the experts at ``members`` (indices into pool.ids, pool order)."""
        hit = self._subs.take([members]).get(members)
        if hit is not None:
            return hit
        experts = self.pool.experts
        sub_pool = self.pool.with_experts([experts[k] for k in members], name=f"{self.pool.name}-shortlist")
        # Not warmed: the LM loads, and its prompt prefixes run, when an instruction first reaches it.
        router = PromptRouter(sub_pool, backend=self.lm, threshold=0.0, **{"warm": False, **self.prompt_options})
        self._subs.put({members: router})
        return router

    def score_batch(self, instructions, exclude_tasks):
        emb, emb_probs, _, emb_flags = self.embedding.score_batch(instructions, exclude_tasks)  # (N, K) cosines
        N, K = emb.shape
        m = self.shortlist
        probs = np.zeros((N, K))
        raw: list[str | None] = [None] * N
        flags: list[list[str]] = [[] for _ in range(N)]
        # Group queries by (shortlist, excluded task) so each sub-router runs once per group.
        groups: dict[tuple[tuple[int, ...], str | None], list[int]] = {}
        for i in range(N):
            # The stage's own ranking: by probability, ties by score (as its decisions rank; with a
            # probe the two can differ, and the shortlist must hold the stage's pick).
            best = np.lexsort((-emb[i], -emb_probs[i]))[:m]
            if self.gate_on == "novelty":
                sure = "novel" not in emb_flags[i]
            else:
                gap = emb_probs[i] if self.gate_on == "probability" else emb[i]
                sure = gap[best[0]] - gap[best[1]] >= self.gate
            if m < 2 or sure:
                # A clear embedding decision: the LM is not asked (the cascade is never worse than
                # its embedding stage where that stage is sure).
                probs[i] = emb_probs[i]
                flags[i] = [*emb_flags[i], "embedding-decided"]
                continue
            groups.setdefault((tuple(sorted(int(k) for k in best)), exclude_tasks[i]), []).append(i)
        for (members, ex), rows in groups.items():
            sub = self._sub(members)
            _, p, r, f = sub.score_batch([instructions[i] for i in rows], [ex] * len(rows))
            cols = list(members)
            for j, i in enumerate(rows):
                if self.lm_weight is None:
                    probs[i, cols] = p[j]
                else:
                    # Product of experts over the shortlist, in log space (either factor may
                    # underflow to 0 for some expert; 1e-300 keeps the other's ranking there).
                    tiny = 1e-300
                    logj = (np.log(np.maximum(emb_probs[i, cols], tiny))
                            + self.lm_weight * np.log(np.maximum(np.asarray(p[j], dtype=np.float64), tiny)))
                    probs[i, cols] = softmax(logj)
                raw[i], flags[i] = r[j], [*emb_flags[i], *f[j]]
        return emb.astype(np.float64), probs, raw, flags
