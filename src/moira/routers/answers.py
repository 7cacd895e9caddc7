"""Reading which expert a generated answer names (the prompt router's ``generate`` mode).

A small LM answers in many shapes ("Answer: B", "expert 2", "the answer is (A)", "... so B.", or
the expert's name); ``parse_answer`` finds the one it meant, or says it cannot.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

__all__ = ["parse_answer"]

_CUE = re.compile(r"(?i:answer|expert|option|choice)\s*(?i:is|:|=|-)?\s*[\(\[\"']?\s*([A-Z]{1,2}|\d{1,3})\b")
_LONE = re.compile(r"(?<![\w'])[\(\[]?([A-Z]{1,2}|\d{1,3})[\)\]]?(?=\s*[.)\]:,;!]|\s*$)")


def parse_answer(text: str, labels: Sequence[str], names: Sequence[Sequence[str]]) -> int | None:
    """The position (in ``labels``) of the expert a generated answer names, or None.

    Tried in order, each rule taking the last match in the text:
    1. a label or 1-based number after a cue word ("Answer: B", "expert 2", "the answer is (A)");
    2. an expert's id or name, when exactly one expert is named;
    3. a label standing alone at the end of a clause ("... so B." / "(B)").

    Args:
        text: the generated text.
        labels: the answer labels in prompt order.
        names: for each label, the expert's id and name (matched case-insensitively).
    """
    def pick(token: str) -> int | None:
        if token in labels:
            return labels.index(token)
        if token.isdigit() and 1 <= int(token) <= len(labels):
            return int(token) - 1
        return None

    for m in reversed(list(_CUE.finditer(text))):
        hit = pick(m.group(1))
        if hit is not None:
            return hit
    low = text.lower()
    named = {j for j, ns in enumerate(names)
             if any(re.search(rf"(?<![\w]){re.escape(n.lower())}(?![\w])", low) for n in ns if n)}
    if len(named) == 1:
        return named.pop()
    for m in reversed(list(_LONE.finditer(text))):
        hit = pick(m.group(1))
        if hit is not None:
            return hit
    return None
