"""Instruction normalisation (``moira.routers.normalize``) and word coverage (``moira.routers.lexical``):
what the embedding router does to a request before it embeds it, and the evidence it adds."""

from __future__ import annotations

import numpy as np
import pytest

from moira.encoders import HashingEncoder
from moira.errors import InputError
from moira.routers import make_router
from moira.routers.lexical import CoverageIndex
from moira.routers.normalize import (REAL_WORD_MAX_COUNT, SpellingCorrector, english_counts, max_edit_for, strip_fillers,
                                     words)
from moira.testing import tiny_pool


@pytest.mark.parametrize("said, meant", [
    ("Hey robot, um, could you open the window for me?", "open the window"),
    ("Would you mind dropping the thing on the plate into the pan?", "dropping the thing on the plate into the pan"),
    ("OK robot, please open the drawer, thanks", "open the drawer"),
    ("There's a wall in the way, so please reach over it.", "there's a wall in the way so reach over it"),
    ("Open the top drawer", "open the top drawer"),
])
def test_strip_fillers_keeps_the_request_and_its_context(said, meant):
    assert strip_fillers(said) == meant


def test_strip_fillers_never_empties_a_request():
    assert strip_fillers("Please, thank you!") == "please thank you"


VOCAB = ["open the window", "close the door", "press the button", "put the block on the shelf",
         "put the bowl into the drawer"]


def test_non_words_are_corrected_towards_the_pools_vocabulary():
    c = SpellingCorrector.from_texts(VOCAB, max_edit=2)
    assert c("open the windw") == "open the window"      # a dropped letter
    assert c("press the buton") == "press the button"
    assert c("put the blok on the shelf") == "put the blok on the shelf"  # "blok" is in the English list...
    assert "blok" in english_counts()
    assert c("put the bwol into the drawer") == "put the bowl into the drawer"  # a swap is one edit
    # ...and without the real-word boost, no English word is ever replaced
    assert c("open the widow") == "open the widow"


def test_real_words_change_only_when_far_rarer_than_the_pool_word():
    c = SpellingCorrector.from_texts(VOCAB, max_edit=2, real_word_boost=5.0)
    en = english_counts()
    assert c("open the widow") == "open the window"      # window is 27 x commoner: 5 * 0.01 * 27 > 1
    assert c("close the dour") == "close the door"
    assert c("put the blok on the shelf") == "put the block on the shelf"
    # "onto" is one edit from "into" and 17 x rarer (at a boost of 10 that would be a slip), but far
    # too common a word to be one
    bold = SpellingCorrector.from_texts(VOCAB, max_edit=2, real_word_boost=10.0)
    assert 10.0 * 0.01 * en["into"] / en["onto"] > 1 and en["onto"] > REAL_WORD_MAX_COUNT
    assert bold("put the bowl onto the drawer") == "put the bowl onto the drawer"
    assert bold("open the widow") == "open the window"
    # words of three letters never change by a real-word rule; two letters never change at all
    assert c("put the bowl in the drawer") == "put the bowl in the drawer"
    assert max_edit_for("in", 2) == 0 and max_edit_for("lit", 2) == 1 and max_edit_for("plait", 2) == 2


def test_corrector_refuses_bad_settings():
    with pytest.raises(ValueError, match="max_edit must be an integer from 0 to 3, got 4"):
        SpellingCorrector({"a": 1}, max_edit=4)
    with pytest.raises(ValueError, match="real_word_boost must be >= 0"):
        SpellingCorrector({"a": 1}, real_word_boost=-1.0)


def test_coverage_weighs_words_by_their_rarity_in_the_pool():
    texts = ["pick up the cream cheese and place it in the basket", "put the cream cheese in the bowl",
             "pick up the milk and place it in the basket"]
    idx = CoverageIndex.build(texts, [True, True, True])
    cov = idx.coverage("cream cheese in basket")
    # idf: the/in 0, cream/cheese/basket log(3/2); the first text has every word, the second not basket
    assert cov[0] == pytest.approx(1.0) and cov[1] == pytest.approx(2 / 3, abs=1e-6)
    assert cov[2] == pytest.approx(1 / 3, abs=1e-6)
    # a word no live text uses counts against every text (a chore shares nothing)
    assert idx.coverage("fold the laundry").max() == 0.0
    # a hidden text adds nothing to the idf: "bowl" in no live text is an unseen word
    hidden = CoverageIndex.build(texts, [True, False, True])
    assert hidden.idf.get("bowl") is None and hidden.unseen_idf == pytest.approx(np.log(4))


def _router(**kw):
    return make_router("embedding", tiny_pool(), encoder=HashingEncoder(512), descriptions="examples", cache=False, **kw)


def test_router_names_and_embeds_the_prepared_text():
    r = _router(normalize=True, spelling=2, spelling_real_words=5.0, lexical_weight=0.5)
    assert r.name == "embedding/examples+f+s2r5+w0.5"
    assert r.prepare(["Hey robot, could you open the top drawr?"], [None]) == ["open the top drawer"]
    plain = _router()
    # the prepared request scores as its clean form does (the hashing encoder has no notion of typos)
    a = r.route("Hey robot, could you open the top drawr?")
    b = _router(lexical_weight=0.5).route("open the top drawer")
    assert a.scores == pytest.approx(b.scores, abs=1e-6) and a.instruction.startswith("Hey robot")
    assert plain.route("Hey robot, could you open the top drawr?").scores != pytest.approx(b.scores, abs=1e-6)


def test_spelling_vocabulary_hides_the_left_out_task():
    # "bottom" occurs only in the close-drawer task's example: with that task hidden, "botom" stays
    pool = tiny_pool()
    r = make_router("embedding", pool, encoder=HashingEncoder(512), descriptions="examples", cache=False,
                    spelling=2, spelling_real_words=5.0)
    words = {w for e in pool for t in (e.descriptions.simple, e.descriptions.abstract) for w in t.lower().split()}
    assert "bottom" not in words  # so the hidden example is the only source of the word
    assert r.prepare(["close the botom drawer"], [None]) == ["close the bottom drawer"]
    assert r.prepare(["close the botom drawer"], ["close-drawer"]) == ["close the botom drawer"]


def test_lexical_weight_raises_the_covering_experts_score():
    base, lex = _router(), _router(lexical_weight=1.0)
    d0, d1 = base.route("black bowl plate"), lex.route("black bowl plate")
    assert d1.scores["bowl"] - d0.scores["bowl"] > d1.scores["drawer"] - d0.scores["drawer"]


@pytest.mark.parametrize("kw, msg", [({"spelling": 5}, "spelling is a number of edits from 0"),
                                     ({"lexical_weight": -1.0}, "lexical_weight must be >= 0"),
                                     ({"spelling": 2, "spelling_real_words": -2.0}, "spelling_real_words must be >= 0")])
def test_bad_options_are_refused_with_the_value(kw, msg):
    with pytest.raises(InputError, match=msg):
        _router(**kw)


def test_words_keep_apostrophes_inside_a_word_and_read_curly_ones():
    assert words("The peg\u2019s hole, it's 2 cm!") == ["the", "peg's", "hole", "it's", "2", "cm"]
    assert strip_fillers("Uhh, um\u2026 could you put it\u2019s lid on?") == "put it's lid on"


def test_corrector_leaves_numbers_short_words_and_far_words_alone():
    c = SpellingCorrector.from_texts(VOCAB, max_edit=2)
    assert c.correct_word("3rd") == "3rd" and c.correct_word("ab") == "ab"   # not alphabetic / too short
    assert c.correct_word("xylophone") == "xylophone"                        # nothing within 2 edits
    off = SpellingCorrector.from_texts(VOCAB, max_edit=0)                     # 0 edits: correction off
    assert off("open the windw") == "open the windw"
    # one edit allowed on a 4-letter word, two from 5 letters: "bttn" is 2 from "button" (6 letters)
    assert c.correct_word("butn") == "butn" and c.correct_word("buttn") == "button"


def test_coverage_of_words_every_text_holds_is_zero_not_a_division_by_zero():
    idx = CoverageIndex.build(["open the drawer", "close the drawer"], [True, True])
    assert idx.coverage("the drawer").tolist() == [0.0, 0.0]   # idf 0 for both words
    assert idx.coverage("").tolist() == [0.0, 0.0]
    assert idx.coverage("open it").tolist() == pytest.approx([np.log(2) / (np.log(2) + np.log(4)), 0.0])


def test_letters_of_any_script_are_kept_as_words():
    assert strip_fillers("please open the café door") == "open the café door"
    assert words("Öffne die Schublade") == ["öffne", "die", "schublade"]
