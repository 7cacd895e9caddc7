"""Prompted-LM router: a causal LM reads the experts' meta-descriptions and picks one.

Three modes (``mode=``):

- ``channel`` (default): noisy-channel scoring (Min et al., 2022). Each expert's score is the
  mean per-token log P(instruction | "a robot skill that <description>. An example
  instruction:"); the probabilities are the Bayes posterior under a uniform prior, softmax of the
  summed log-likelihoods. Each expert's prefix is cached and the K continuations run as one batch.
  Robust to the label and position biases of tiny LMs, because no label is ever generated; its
  cost grows with K, which the ``cascade`` router bounds.
- ``score``: a labelled expert list plus few-shot examples, then "Instruction: ...\\nAnswer:"; the
  log-probability of each expert's label token gives the distribution. The static part (system
  text, expert list, examples) is run once and its key-value cache reused, so a query costs about
  the same at 2 and at 32 experts. Debiasing: ``calibrate`` (content-free calibration, Zhao et al.
  2021: divide out the label distribution the prompt gives to "N/A", "" and "[MASK]") and
  ``permutations`` (average over that many cyclic rotations of the expert order, each with its own
  cached prefix).
- ``generate``: the paper's form: few-shot examples with a one-sentence reason, the model writes a
  reason and an answer, parsed robustly (``parse_answer``). **Unparseable rule**: when no
  rotation's answer parses, the decision is flagged ``"unparseable"`` and takes ``score`` mode's
  distribution on the same prompt (so routing still works, at score mode's quality).

Which default and why (measured on ``libero-spatial-goal`` with the bundled SmolLM2-135M,
macro-F1 original / perturbed): plain label scoring collapses onto one expert (0.33 / 0.37);
calibration lifts one ordering to 0.85 / 0.76 (simple) and 0.95 / 0.90 (abstract), but averaging
two orderings falls back to about 0.33-0.67, because the 135M model's preference follows the label
letter, not the expert behind it. ``channel`` with simple descriptions reaches 1.00 / 0.95, so it
is the default mode, uncalibrated (calibration measured 0.95 / 0.86 there). Each expert's channel
prefix also lists up to ``CHANNEL_EXAMPLES`` (6) of its example instructions, so the LM sees the
expert's instruction shape: on the dev half of the four-suite rephrasings 0.77 without them, 0.97
with six.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from moira.errors import InputError
from moira.experts import ExpertPool
from moira.routers.answers import parse_answer
from moira.routers.base import ScoringRouter, ThresholdOptions, register_router
from moira.routers.lm import LMBackend, TransformersLM, make_backend
from moira.routers.templates import PromptTemplate, as_clause, get_template, make_labels, render_expert_list

# make_backend and parse_answer lived here before the split; they stay importable from here.
__all__ = ["CHANNEL_EXAMPLES", "CONTENT_FREE", "MODES", "PROMPT_DESCRIPTIONS", "PromptOptions", "PromptRouter",
           "make_backend", "parse_answer", "prompt_name"]

MODES = ("channel", "score", "generate")
PROMPT_DESCRIPTIONS = ("simple", "abstract", "all")
# Content-free inputs of Zhao et al. (2021); channel mode skips the empty one (nothing to score).
CONTENT_FREE = ("N/A", "", "[MASK]")


#: Channel mode's default number of example instructions in each expert's prefix. Chosen on the dev
#: half of the rephrasings (SmolLM2-135M, macro-F1): four LIBERO suites 0.77 (0) / 0.85 (2) / 0.87 (4)
#: / 0.97 (6) / 0.95 (10); libero-spatial-goal 0.97 (0) / 0.97 (6); gr1-embodiments 0.95 (0) / 1.00 (6);
#: metaworld 0.87 (0) / 0.87 (6).
CHANNEL_EXAMPLES = 6


def prompt_name(pool: ExpertPool, mode: str, descriptions: str, channel_examples: int = CHANNEL_EXAMPLES) -> str:
    """The prompt router's name ("prompt/channel/simple+x6"); the example count is part of it only
    where it changes the prompts: channel mode over a pool with example instructions."""
    uses = mode == "channel" and channel_examples and any(e.examples for e in pool)
    return f"prompt/{mode}/{descriptions}" + (f"+x{channel_examples}" if uses else "")


class PromptOptions(ThresholdOptions):
    """What a pool manifest may set for the prompt router (see ``PromptRouter`` for each one)."""

    mode: Literal["channel", "score", "generate"] = "channel"
    # "examples" is not a prompt description kind: few-shot examples come in through ``shots``.
    descriptions: Literal["simple", "abstract", "all"] = "simple"
    model: str | None = None
    backend: Literal["transformers", "openai"] | None = None
    endpoint: str | None = None
    api_model: str | None = None
    api_key: str | None = None
    timeout: float = Field(default=30.0, gt=0.0)
    shots: int = Field(default=2, ge=0)
    calibrate: bool | None = None
    permutations: int | None = Field(default=None, ge=1)
    content_free: list[str] = Field(default_factory=lambda: list(CONTENT_FREE))
    template: str = "default"
    max_new_tokens: int = Field(default=48, ge=1)
    warm: bool = True
    # Channel mode: this many of the expert's example instructions in its prefix (0: description only).
    channel_examples: int = Field(default=CHANNEL_EXAMPLES, ge=0)


#: The channel mode's expert-free prefix (the denominator of its log-likelihood ratio scores).
NULL_CHANNEL_PREFIX = "A robot instruction:"


def _log_normalise(lp: np.ndarray) -> np.ndarray:
    m = lp.max(axis=-1, keepdims=True)
    return lp - (m + np.log(np.exp(lp - m).sum(axis=-1, keepdims=True)))


@register_router("prompt", options=PromptOptions)
class PromptRouter(ScoringRouter):
    """A causal LM prompted with the experts' meta-descriptions.

    Args:
        pool: the experts.
        mode: ``channel`` (default), ``score`` or ``generate`` (see the module docstring).
        descriptions: ``simple``, ``abstract`` or ``all`` (both, joined).
        model: a local model folder or ``.gguf`` file; default the bundled SmolLM2-135M-Instruct.
        backend: ``"transformers"``, ``"openai"`` or an ``LMBackend`` object (tests, sharing one
            loaded model between routers). Default: ``openai`` when ``endpoint`` is set.
        endpoint: an OpenAI-compatible server URL (vLLM, llama.cpp server, Ollama).
        api_model: the model name the server serves (default: the first in ``/v1/models``).
        api_key: bearer token for the server, if it wants one.
        timeout: seconds per HTTP request.
        shots: few-shot examples per expert in ``score`` / ``generate`` prompts (from the pool's
            ``examples``; leave-one-out drops the excluded task's).
        calibrate: content-free calibration (``score``, ``generate``'s fallback; in ``channel``
            mode it subtracts each expert's mean log-likelihood of the content-free inputs).
            Default: on for ``score`` / ``generate``, off for ``channel`` (where it measured worse).
        permutations: cyclic rotations of the expert order averaged over (``score``, ``generate``;
            default 2, capped at K; channel mode has no order and ignores it).
        content_free: the content-free inputs for ``calibrate``.
        template: a prompt template name or object (``moira.routers.templates``).
        max_new_tokens: generation budget in ``generate`` mode.
        threshold: abstention threshold on the top probability (default: the pool's).
        top: keep only the ``top`` experts in each decision record.
        warm: with a local model, run the static prompt parts (and the content-free inputs) at
            construction, so that the first decision's latency is a query's cost, not a build's.
    """

    def __init__(
        self,
        pool: ExpertPool,
        mode: str = "channel",
        descriptions: str = "simple",
        model: str | Path | None = None,
        backend: str | LMBackend | None = None,
        endpoint: str | None = None,
        api_model: str | None = None,
        api_key: str | None = None,
        timeout: float = 30.0,
        shots: int = 2,
        calibrate: bool | None = None,
        permutations: int | None = None,
        content_free: Sequence[str] = CONTENT_FREE,
        template: str | PromptTemplate = "default",
        max_new_tokens: int = 48,
        threshold: float | None = None,
        top: int | None = None,
        warm: bool = True,
        score_threshold: float | None = None,
        calibrated: bool = True,
        channel_examples: int = CHANNEL_EXAMPLES,
    ):
        super().__init__(pool, threshold=threshold, top=top, score_threshold=score_threshold, calibrated=calibrated)
        if channel_examples < 0:
            raise InputError(f"channel_examples must be >= 0, got {channel_examples}")
        self.channel_examples = channel_examples if mode == "channel" else 0
        if mode not in MODES:
            raise InputError(f"mode must be one of {list(MODES)}, got {mode!r}")
        if descriptions not in PROMPT_DESCRIPTIONS:
            hint = " (few-shot examples come in through shots=N)" if descriptions == "examples" else ""
            raise InputError(f"descriptions must be one of {list(PROMPT_DESCRIPTIONS)} for the prompt router, "
                             f"got {descriptions!r}{hint}")
        if shots < 0:
            raise InputError(f"shots must be >= 0, got {shots}")
        if max_new_tokens < 1:
            raise InputError(f"max_new_tokens must be >= 1, got {max_new_tokens}")
        if permutations is None:
            permutations = min(len(pool), 2) if mode != "channel" else 1
        if permutations < 1:
            raise InputError(f"permutations must be >= 1, got {permutations}")
        self.mode = mode
        self.descriptions = descriptions
        self.shots = shots
        # Measured on libero-spatial-goal: calibration lifts score mode but costs channel mode
        # (1.00 -> 0.95 original, 0.95 -> 0.86 perturbed), so each mode gets its better default.
        self.calibrate = (mode != "channel") if calibrate is None else bool(calibrate)
        self.permutations = min(permutations, len(pool))
        self.content_free = tuple(content_free)
        self.template = get_template(template)
        self.max_new_tokens = max_new_tokens
        self.lm = make_backend(backend, model=model, endpoint=endpoint, api_model=api_model,
                               api_key=api_key, timeout=timeout)
        self.name = prompt_name(pool, mode, descriptions, self.channel_examples)
        K = len(pool)
        self.labels = self._pick_labels(K)
        self._desc = [self._description(e) for e in pool]
        self._names = [(e.id, e.name) for e in pool]
        # Rotations of the expert order: rotation r lists expert (j + shift_r) % K under label j.
        shifts = sorted({int(round(r * K / self.permutations)) % K for r in range(self.permutations)})
        self._orders = [[(j + s) % K for j in range(K)] for s in shifts]
        self._cf_cache: dict[str, np.ndarray] = {}
        self._channel_prefixes = self.channel_prefixes(None)
        self._prefix_cache: dict[str | None, list[str]] = {None: self._channel_prefixes}
        # The expert-free prefix: channel scores are log-likelihood ratios against it, so "how much
        # better does this expert explain the instruction than no expert" is comparable across
        # instructions (what calibrated abstention thresholds).
        self._null_prefix = NULL_CHANNEL_PREFIX
        self._channel_cf: np.ndarray | None = None
        if warm and isinstance(self.lm, TransformersLM):
            self.warm()

    @property
    def model_name(self) -> str:
        return self.lm.name

    def warm(self) -> None:
        """Compute and cache every static prompt part of the no-exclusion case."""
        if self.mode == "channel":
            self._channel_logliks(self.content_free[0] or "N/A")
            if self.calibrate:
                self._channel(["N/A"])
            return
        for order in self._orders:
            prefix = self.score_prefix(order)
            if self.calibrate:
                self._content_free_logprobs(prefix)
            else:
                self.lm.label_logprobs(prefix, [self.template.query.format(instruction="N/A")], self.labels)
            if self.mode == "generate" and hasattr(self.lm, "chat_parts"):
                head, _ = self.lm.chat_parts(self.template.system, self.generate_prefix(order))
                self.lm._prefix(head)

    def _pick_labels(self, k: int) -> list[str]:
        """Answer labels; past Z, prefer the two-letter labels the local tokenizer keeps as one
        token, so score mode stays one forward pass per query at any K."""
        labels = make_labels(k, self.template.labels)
        if self.template.labels == "letters" and k > 26 and hasattr(self.lm, "label_ids"):
            cands = make_labels(26 * 27)
            one = [c for c in cands if len(self.lm.label_ids(c)) == 1]
            labels = (one + [c for c in cands if c not in set(one)])[:k]
        return labels

    def _description(self, e: Any) -> str:
        d = e.descriptions
        text = {"simple": d.simple, "abstract": d.abstract}.get(self.descriptions)
        return " ".join((text or f"{d.simple.rstrip('. ')}; {d.abstract}").split())

    def describe(self) -> dict[str, Any]:
        """The settings that shape this router's decisions (for result files)."""
        return {"mode": self.mode, "descriptions": self.descriptions, "lm": self.lm.name, "shots": self.shots,
                "calibrate": self.calibrate, "permutations": len(self._orders), "template": self.template.name}

    # -- prompts -----------------------------------------------------------------------------------
    def _shot_list(self, order: Sequence[int], exclude: str | None) -> list[tuple[str, int]]:
        """(instruction, label position) few-shot pairs, round-robin over experts in ``order``."""
        per: list[list[str]] = []
        for k in order:
            ex = [x.instruction for x in self.pool.experts[k].examples if exclude is None or x.task != exclude]
            per.append(ex[: self.shots])
        out = []
        for i in range(self.shots):
            for pos, ex in enumerate(per):
                if i < len(ex):
                    out.append((ex[i], pos))
        return out

    def score_prefix(self, order: Sequence[int], exclude: str | None = None) -> str:
        """The static part of the ``score`` prompt for one expert ordering."""
        t = self.template
        text = t.system + "\n\n" + render_expert_list(t, self.labels, [self._desc[k] for k in order])
        shots = self._shot_list(order, exclude)
        if shots:
            text += t.examples_intro
            text += "".join(t.example.format(instruction=x, label=self.labels[p]) for x, p in shots)
        else:
            text += "\n"
        return text

    def generate_prefix(self, order: Sequence[int], exclude: str | None = None) -> str:
        """The static part of the user message in ``generate`` mode (the system text goes apart)."""
        t = self.template
        text = render_expert_list(t, self.labels, [self._desc[k] for k in order])
        shots = self._shot_list(order, exclude)
        text += t.examples_intro
        for x, p in shots:
            reason = t.cot_reason.format(instruction=x.rstrip(" ."), label=self.labels[p],
                                         description=as_clause(self._desc[order[p]]))
            text += t.cot_example.format(instruction=x, reason=reason, label=self.labels[p])
        return text

    # -- modes ---------------------------------------------------------------------------------------
    def _content_free_logprobs(self, prefix: str) -> np.ndarray:
        """(K,) log of the mean label distribution the prompt gives to content-free inputs."""
        if prefix not in self._cf_cache:
            qs = [self.template.query.format(instruction=c) for c in self.content_free]
            lp = _log_normalise(self.lm.label_logprobs(prefix, qs, self.labels))
            self._cf_cache[prefix] = np.log(np.exp(lp).mean(axis=0))
        return self._cf_cache[prefix]

    def _score(self, texts: list[str], exclude: str | None) -> np.ndarray:
        """(N, K) expert probabilities of score mode, averaged over rotations."""
        K = len(self.pool)
        probs = np.zeros((len(texts), K))
        qs = [self.template.query.format(instruction=t) for t in texts]
        for order in self._orders:
            prefix = self.score_prefix(order, exclude)
            lp = _log_normalise(self.lm.label_logprobs(prefix, qs, self.labels))
            if self.calibrate:
                lp = _log_normalise(lp - self._content_free_logprobs(prefix))
            probs[:, order] += np.exp(lp) / len(self._orders)
        return probs

    def channel_prefixes(self, exclude: str | None) -> list[str]:
        """Each expert's channel prefix: its description, then (``channel_examples``) up to that many
        of its example instructions, ``exclude``'s hidden, so the LM sees the expert's instruction shape."""
        out = []
        for k, d in enumerate(self._desc):
            text = self.template.channel.format(description=as_clause(d))
            if self.channel_examples:
                ex = [x.instruction for x in self.pool.experts[k].examples if exclude is None or x.task != exclude]
                ex = ex[: self.channel_examples]
                if ex:
                    head = text.removesuffix(" An example instruction:").removesuffix("An example instruction:")
                    text = f"{head} Example instructions: {'; '.join(ex)}. Another example instruction:"
            out.append(text)
        return out

    def _channel_logliks(self, text: str, exclude: str | None = None) -> list[np.ndarray]:
        """Per-token log-likelihoods of ``text`` after each expert's prefix, then the null prefix."""
        if exclude not in self._prefix_cache:
            self._prefix_cache[exclude] = self.channel_prefixes(exclude)
        return self.lm.continuation_logprobs([*self._prefix_cache[exclude], self._null_prefix], " " + text)

    def _channel(self, texts: list[str], excludes: Sequence[str | None] | None = None) -> tuple[np.ndarray, np.ndarray]:
        K = len(self.pool)
        scores = np.zeros((len(texts), K))
        probs = np.zeros((len(texts), K))
        bias = np.zeros(K)
        if self.calibrate:
            if self._channel_cf is None:
                cf = [c for c in self.content_free if c.strip()]
                rows = [[float(np.mean(x)) for x in self._channel_logliks(c)[:K]] for c in cf]
                self._channel_cf = np.mean(rows, axis=0) if rows else np.zeros(K)
            bias = self._channel_cf
        excludes = list(excludes) if excludes is not None and self.channel_examples else [None] * len(texts)
        for i, t in enumerate(texts):
            *ll, null = self._channel_logliks(t, excludes[i])
            n = len(ll[0])
            mean = np.array([float(np.mean(x)) for x in ll]) - bias
            # Scores: mean per-token log-likelihood ratio against the expert-free prefix (the same
            # ranking as the raw log-likelihoods; > 0 where an expert explains the text better).
            scores[i] = mean - float(np.mean(null))
            z = mean * n  # the summed log-likelihood: posterior under a uniform prior
            probs[i] = np.exp(z - z.max()) / np.exp(z - z.max()).sum()
        return scores, probs

    def _generate(self, texts: list[str], exclude: str | None) -> tuple[np.ndarray, list[str], list[list[str]]]:
        K = len(self.pool)
        votes = np.zeros((len(texts), K))
        raws: list[list[str]] = [[] for _ in texts]
        # Not "\n\n": a model may put a blank line between its reason and "Answer: X".
        stop = ("\nInstruction:",)
        for order in self._orders:
            prefix = self.generate_prefix(order, exclude)
            labels = self.labels
            names = [self._names[k] for k in order]
            for i, t in enumerate(texts):
                out = self.lm.generate(self.template.system, prefix, self.template.cot_query.format(instruction=t),
                                       max_new_tokens=self.max_new_tokens, stop=stop)
                raws[i].append(out)
                pos = parse_answer(out, labels, names)
                if pos is not None:
                    votes[i, order[pos]] += 1
        flags: list[list[str]] = [[] for _ in texts]
        probs = np.zeros((len(texts), K))
        lost = [i for i in range(len(texts)) if votes[i].sum() == 0]
        if lost:
            # The documented rule: no rotation parsed -> score mode's distribution, flagged.
            fallback = self._score([texts[i] for i in lost], exclude)
            for j, i in enumerate(lost):
                probs[i] = fallback[j]
                flags[i] = ["unparseable", "fallback:score"]
        for i in range(len(texts)):
            if votes[i].sum() > 0:
                probs[i] = votes[i] / votes[i].sum()
        raw = [" || ".join(r) for r in raws]
        return probs, raw, flags

    def score_batch(self, instructions, exclude_tasks):
        N, K = len(instructions), len(self.pool)
        scores = np.zeros((N, K))
        probs = np.zeros((N, K))
        raw: list[str | None] = [None] * N
        flags: list[list[str]] = [[] for _ in range(N)]
        if self.mode == "channel":
            scores, probs = self._channel(list(instructions), exclude_tasks)
            return scores, probs, raw, flags
        # The static prompt depends on the excluded task (leave-one-out): group rows by it.
        groups: dict[str | None, list[int]] = {}
        for i, ex in enumerate(exclude_tasks):
            groups.setdefault(ex, []).append(i)
        for ex, rows in groups.items():
            texts = [instructions[i] for i in rows]
            if self.mode == "score":
                p = self._score(texts, ex)
                f = [[] for _ in rows]
                r: list[str | None] = [None] * len(rows)
            else:
                p, r, f = self._generate(texts, ex)  # type: ignore[assignment]
            for j, i in enumerate(rows):
                probs[i], raw[i], flags[i] = p[j], r[j], f[j]
        scores = np.log(np.maximum(probs, 1e-12))  # finite, so JSON output stays valid
        return scores, probs, raw, flags
