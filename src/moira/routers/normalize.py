"""Instruction normalisation before a router reads it: what people add when they talk to a robot,
and what a speech recogniser or a hurried typist gets wrong.

Two steps, each an option of the embedding router (``EmbeddingOptions.normalize``, ``.spelling``):

* ``strip_fillers``: lower-case; fillers ("um", "uh"), greetings ("hey robot") and polite frames
  ("please", "could you", "would you mind", "for me") removed, punctuation dropped. "Hey robot,
  um, could you open the window for me?" → "open the window". The context a request comes with
  stays ("there's a wall in the way, so reach over it" names the task).
* ``SpellingCorrector``: every word outside the pool's own vocabulary (the words of its example
  instructions and descriptions) that lies within a small edit distance of a vocabulary word may
  be replaced by it (SymSpell's lookup; optimal-string-alignment distance, so a swap of two letters
  is one edit): "the blok" → "the block", "the faucit" → "the faucet". It corrects towards what the
  experts know and nothing else. A word that is real English ("shove", "until", "put") is not a
  typo merely for being outside a small vocabulary: English word counts (the list symspellpy ships)
  decide, as a noisy channel would, and a real word changes only when the vocabulary word is far
  more common (``real_word_boost``: a speech recogniser's "dour" for "door").

Nothing here is fitted to labelled texts; the vocabulary is recomputed with a hidden task's
examples removed under leave-one-out, so no hidden task leaves a word behind.
"""

from __future__ import annotations

import functools
import re
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["EDIT_PROB", "REAL_WORD_MAX_COUNT", "SpellingCorrector", "english_counts", "max_edit_for", "strip_fillers", "words"]

_WORD = re.compile(r"[^\W_]+(?:'[^\W_]+)?")  # letters of any script, digits

# Said before the request: a greeting, a hesitation, a polite frame. Removed wherever they stand
# as whole words (a hesitation can come anywhere).
_FILLERS = re.compile(r"\b(?:um+|uh+|erm|er|hmm+)\b")
# Polite frames ("could you", "would you mind", "i need you to", "go ahead and"), removed as
# whole phrases wherever they occur (a spoken request can start a second clause with one).
_FRAMES = re.compile(
    r"\b(?:(?:hey|hi|okay|ok)(?: there)?(?: robot)?|please|kindly|"
    r"would you mind|do you mind|(?:could|can|would|will) you(?: please)?(?: (?:just|go ahead and))?|"
    r"i(?:'d| would) like you to|i need you to|i want you to|go ahead and|be a dear and|"
    r"for me|if you (?:can|could|would|don't mind)|thanks|thank you)\b")


def words(text: str) -> list[str]:
    """The lower-cased words of ``text`` (apostrophes kept inside a word: "it's", "peg's")."""
    return _WORD.findall(text.lower().replace("\u2019", "'"))


def strip_fillers(text: str) -> str:
    """``text`` lower-cased, without fillers, polite frames or punctuation; the text's words
    unchanged when nothing would be left."""
    low = text.lower().replace("\u2019", "'")
    # The context around a request stays: "there's a wall in the way, so reach over it" names the task.
    core = _FRAMES.sub(" ", _FILLERS.sub(" ", low))
    out = " ".join(words(core))
    return out or " ".join(words(low)) or text.strip()


def max_edit_for(word: str, max_edit: int) -> int:
    """How many edits a word of this length may be corrected by: none below 3 letters, one up to 4
    letters, ``max_edit`` from 5 ("lid" ← "lit", "block" ← "blok", "plate" ← "plait")."""
    n = len(word)
    if n < 3:
        return 0
    return min(max_edit, 1 if n <= 4 else max_edit)


#: The chance of one edit (a dropped, added, swapped or replaced letter) in a word, the noisy
#: channel's error model: a candidate d edits away is weighed by EDIT_PROB ** d.
EDIT_PROB = 0.01


#: A real word more common than this in English ("onto" 26 million, "hand", "put") is never taken
#: for a slip: near-homophones of pool words that recognisers produce ("dour", "widow", "dawn") are
#: rarer, and common function words sit one edit from each other ("onto" / "into").
REAL_WORD_MAX_COUNT = 20_000_000


@functools.cache
def english_counts() -> dict[str, int]:
    """Word → count of the English unigram list that ships inside ``symspellpy`` (82,765 words,
    Google Books n-grams intersected with SCOWL): what tells a real word from a typo."""
    from importlib import resources

    path = resources.files("symspellpy") / "frequency_dictionary_en_82_765.txt"
    out: dict[str, int] = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        word, _, count = line.partition(" ")
        if count:
            out[word] = int(count)
    return out


@dataclass(frozen=True)
class SpellingCorrector:
    """Corrects each word outside the pool's vocabulary towards it, by a noisy channel.

    Candidates are the vocabulary words within ``max_edit_for`` edits (SymSpell lookup,
    optimal-string-alignment distance); the best is the one with the highest
    ``EDIT_PROB ** d × English count`` (then the pool's count, then alphabetical). A word that is
    not English (absent from ``english_counts``) becomes the best candidate. A real English word is
    replaced only when ``real_word_boost × EDIT_PROB ** d × count(candidate) > count(word)`` and both
    have four letters or more and the word is rarer than ``REAL_WORD_MAX_COUNT``: "dour" → "door"
    (the candidate is 300 × more common), never "onto" → "into" (too common) or "hand" → "and"
    (three letters). 0 keeps every real word.

    Args:
        counts: vocabulary word → how often the pool's texts use it.
        max_edit: the largest distance corrected (``max_edit_for``).
        real_word_boost: how much more likely a word is in a request to these experts when the pool
            uses it (the prior's boost of vocabulary words over plain English).
    """

    counts: Mapping[str, int]
    max_edit: int = 2
    real_word_boost: float = 0.0
    _index: Any = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.max_edit, int) or not 0 <= self.max_edit <= 3:
            raise ValueError(f"max_edit must be an integer from 0 to 3, got {self.max_edit!r}")
        if not self.real_word_boost >= 0:
            raise ValueError(f"real_word_boost must be >= 0, got {self.real_word_boost!r}")
        from symspellpy import SymSpell

        index = SymSpell(max_dictionary_edit_distance=max(self.max_edit, 1), prefix_length=7)
        for w, c in self.counts.items():
            index.create_dictionary_entry(w, c)
        object.__setattr__(self, "_index", index)

    @classmethod
    def from_texts(cls, texts: Iterable[str], max_edit: int = 2, real_word_boost: float = 0.0) -> SpellingCorrector:
        """A corrector whose vocabulary is the words of ``texts``."""
        return cls(Counter(w for t in texts for w in words(t)), max_edit, real_word_boost)

    def correct_word(self, word: str) -> str:
        """The word itself when known or nothing is close enough, else its nearest vocabulary word."""
        if word in self.counts or not word.isalpha():
            return word
        k = max_edit_for(word, self.max_edit)
        if k == 0:
            return word
        from symspellpy import Verbosity

        hits = self._index.lookup(word, Verbosity.ALL, max_edit_distance=k)
        if not hits:
            return word
        en = english_counts()
        best = max(hits, key=lambda h: (EDIT_PROB ** h.distance * en.get(h.term, 1), self.counts[h.term],
                                        [-ord(ch) for ch in h.term]))
        seen = en.get(word, 0)
        if not seen:
            return best.term
        if len(word) < 4 or len(best.term) < 4 or seen > REAL_WORD_MAX_COUNT:
            return word
        return best.term if self.real_word_boost * EDIT_PROB ** best.distance * en.get(best.term, 1) > seen else word

    def __call__(self, text: str) -> str:
        """``text``'s words, each corrected (lower-cased, punctuation dropped)."""
        return " ".join(self.correct_word(w) for w in words(text))
