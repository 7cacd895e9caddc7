"""`moira describe` drafts list content words only: no stop words or fillers among the slot words."""

import re

import pytest

from moira.experts import ExpertPool, builtin_pool_names, load_pool
from moira.routers.describe import FILLER_WORDS, describe_expert, describe_pool


def _slots(text: str) -> list[str]:
    m = re.search(r"\(with: (.*?)(?: and \d+ more)?\)$", text)
    return m.group(1).split(", ") if m else []


@pytest.mark.parametrize("name", builtin_pool_names())
def test_builtin_drafts_have_no_filler_slot_words(name):
    pool = load_pool(name)
    drafts = describe_pool(pool, objects=1000)
    assert drafts
    for eid, text in drafts.items():
        slots = _slots(text)
        assert slots, (eid, text)
        for phrase in slots:
            assert not set(phrase.split()) & FILLER_WORDS, (eid, phrase)


def test_fillers_and_politeness_never_become_slot_words():
    pool = ExpertPool.from_dict({"name": "p", "experts": [
        {"id": "obj", "name": "o", "descriptions": {"simple": "s", "abstract": "a"},
         "examples": ["please pick up the milk and place it in the basket",
                      "pick up some butter carefully and place it in the basket",
                      "pick up the ketchup and place it in the basket now",
                      "pick up the bowl between the plate and the cup and place it in the basket"]}]})
    text = describe_expert(pool, "obj")
    assert _slots(text) == ["milk", "butter", "ketchup", "bowl between", "plate", "cup"]
