"""Prompt templates of the prompt router, addressed by name (``template="default"``).

A template renders three prompt families; each one splits into a *static* part (system text,
expert list, few-shot examples: identical for every query, so its key-value cache is computed once)
and a *query* part (the instruction and the answer cue):

- ``score`` / ``generate``: a labelled expert list, few-shot examples, the query; ``generate``
  adds a one-sentence reason before each example's answer (the paper's short chain of thought);
- ``channel``: one prefix per expert, "a robot skill that <description>. An example instruction:",
  followed by the instruction itself (noisy-channel scoring, Min et al. 2022).
"""

from __future__ import annotations

import string
from collections.abc import Sequence
from dataclasses import dataclass

from moira.registry import Registry

__all__ = ["PromptTemplate", "get_template", "template_names", "register_template", "make_labels"]


@dataclass(frozen=True)
class PromptTemplate:
    """The texts of one prompt style. ``{...}`` fields are filled by the router."""

    name: str
    # Sent as the system message in chat mode and put first in completion prompts.
    system: str = ("You are a router for a robot. Each expert is a robot skill. Read the task instruction "
                   "and answer with the letter of the one expert that can do it.")
    # Heads the labelled expert list.
    experts_intro: str = "Experts:\n"
    # One line per expert; `label` is its answer label, `description` its meta-description.
    expert_line: str = "{label}. {description}\n"
    # Separates the expert list from the examples.
    examples_intro: str = "\n"
    # A few-shot example in score mode (the answer label follows "Answer:" after a space).
    example: str = "Instruction: {instruction}\nAnswer: {label}\n\n"
    # The query in score mode: the label's log-probability is read right after it.
    query: str = "Instruction: {instruction}\nAnswer:"
    # A few-shot example in generate mode: a one-sentence reason, then the answer.
    cot_example: str = "Instruction: {instruction}\nReasoning: {reason}\nAnswer: {label}\n\n"
    # The reason of a generate-mode example (built from the expert's own description).
    cot_reason: str = "the task is to {instruction}; expert {label} {description}, so it fits."
    # The query in generate mode; the model writes the reason and the answer.
    cot_query: str = "Instruction: {instruction}\nReasoning:"
    # Noisy-channel prefix of one expert; the instruction is scored after it (leading space).
    channel: str = "a robot skill that {description}. An example instruction:"
    # Answer labels: "letters" (A, B, ...; one token each in common tokenizers) or "numbers" (1, 2, ...).
    labels: str = "letters"


#: Template name → template.
TEMPLATES: Registry[PromptTemplate] = Registry("prompt template")


def register_template(t: PromptTemplate) -> PromptTemplate:
    """Make ``t`` addressable by ``t.name``."""
    return TEMPLATES.register(t.name, t)


def template_names() -> list[str]:
    return sorted(TEMPLATES.names())


def get_template(name: str | PromptTemplate) -> PromptTemplate:
    """A registered template by name (a ``PromptTemplate`` passes through)."""
    if isinstance(name, PromptTemplate):
        return name
    return TEMPLATES[name]


register_template(PromptTemplate(name="default"))
# The paper's form: the answer is the expert's number.
register_template(PromptTemplate(
    name="numbered",
    system=("You are a router for a robot. Each expert is a robot skill. Read the task instruction and "
            "answer with the number of the one expert that can do it."),
    labels="numbers",
))


def make_labels(k: int, kind: str = "letters") -> list[str]:
    """``k`` distinct answer labels: A … Z then AA, AB, … (letters) or 1 … k (numbers)."""
    if kind == "numbers":
        return [str(i + 1) for i in range(k)]
    letters = string.ascii_uppercase
    out = list(letters[:k])
    for a in letters:
        for b in letters:
            if len(out) >= k:
                return out
            out.append(a + b)
    return out[:k]


def as_clause(description: str) -> str:
    """A description as a relative clause: first letter lower-cased, final period dropped
    ("Picks up the bowl." → "picks up the bowl"), for "a robot skill that ..." and reasons."""
    d = " ".join(description.split()).rstrip(" .")
    if len(d) > 1 and d[0].isupper() and not d[1].isupper():
        d = d[0].lower() + d[1:]
    return d


def render_expert_list(t: PromptTemplate, labels: Sequence[str], descriptions: Sequence[str]) -> str:
    lines = "".join(t.expert_line.format(label=lab, description=" ".join(d.split()))
                    for lab, d in zip(labels, descriptions, strict=True))
    return t.experts_intro + lines
