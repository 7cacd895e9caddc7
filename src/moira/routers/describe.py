"""Automatic meta-descriptions from an expert's example instructions (``moira describe``).

The paper names automatic descriptions from demonstration logs as future work. This is the
deterministic, model-free version: the pool's **template vocabulary** (words used by at least
``TEMPLATE_MIN_DF`` of its examples, as in the embedding router's template similarity) splits each
example into its shape ("pick up the x and place it in the basket") and its slot words ("alphabet
soup"); an expert's description lists its most frequent shapes, then the objects that fill them.
It reads only the pool's examples (a LeRobot dataset's task strings can be turned into examples
first), so it is reproducible and never downloads a model; a local LM can rewrite its output.

Slot words are content words only: a run of rare words is cut at every ``FILLER_WORDS`` word
(articles, pronouns, prepositions, conjunctions, auxiliaries, and the politeness and hedging a user
adds: "please", "some", "carefully"), so "pick up some milk please" gives "milk", never "some" or
"please". Spatial words ("between", "behind", "top") and verbs stay: they are what tells tasks apart.
"""

from __future__ import annotations

from collections import Counter

from moira.errors import InputError
from moira.experts import ExpertPool
from moira.routers.embedding import TEMPLATE_MIN_DF, _words, mask_rare_words

__all__ = ["FILLER_WORDS", "describe_expert", "describe_pool"]

#: Words that are never slot words (see the module docstring): function words, and the fillers
#: people put into instructions. Not a general stop list: spatial relations and verbs are kept.
FILLER_WORDS = frozenset("""
a an the this that these those it its it's them they their there here
i me my we our you your he she his her
and or but nor so then than also too as if
of in into onto on off from to at by for with without within about over under up down out
is are be been being was were am do does did done have has had will would can could should shall may might must
please kindly thanks thank just now again still even only really very quite rather much many
some any each every all both either neither one another other others more most less few
carefully gently slowly quickly softly firmly properly nicely well
""".split())


def _vocab(pool: ExpertPool) -> frozenset[str]:
    df: Counter[str] = Counter(w for e in pool for x in e.examples for w in set(_words(x.instruction)))
    return frozenset(w for w, c in df.items() if c >= TEMPLATE_MIN_DF)


def describe_expert(pool: ExpertPool, expert_id: str, shapes: int = 3, objects: int = 10) -> str:
    """A one-sentence description of ``expert_id`` from its examples (see the module docstring).

    Raises:
        InputError: the expert has no example instructions to describe it from.
    """
    e = pool[expert_id]
    if not e.examples:
        raise InputError(f"expert {expert_id!r} has no example instructions to describe it from")
    vocab = _vocab(pool)
    counts = Counter(" ".join("…" if t == "x" else t for t in mask_rare_words(x.instruction, vocab).split())
                     for x in e.examples)
    top = [t for t, _ in counts.most_common(shapes)]
    slots: list[str] = []
    for x in e.examples:
        run: list[str] = []
        for w in [*_words(x.instruction), ""]:
            if w and w not in vocab and w not in FILLER_WORDS:
                run.append(w)
            elif run:
                phrase = " ".join(run)
                if phrase not in slots:
                    slots.append(phrase)
                run = []
    text = "; ".join(top)
    if slots:
        more = f" and {len(slots) - objects} more" if len(slots) > objects else ""
        text += f" (with: {', '.join(slots[:objects])}{more})"
    return text


def describe_pool(pool: ExpertPool, **kw: int) -> dict[str, str]:
    """``describe_expert`` for every expert with examples, in pool order."""
    return {e.id: describe_expert(pool, e.id, **kw) for e in pool if e.examples}
