"""Unseen-task routing: the embedding router's novelty test, the description weight of novel
instructions, and the cascade gated on novelty with a product of experts.

The hashing encoder's cosine is word overlap, so which instruction is novel is known exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from moira.encoders import HashingEncoder
from moira.errors import InputError
from moira.experts import ExpertPool
from moira.routers import make_router
from moira.testing.lm import KeywordLM

from test_prompt_router import POOL


@pytest.fixture
def pool() -> ExpertPool:
    return ExpertPool.from_dict(POOL)


def emb(pool, **kw):
    return make_router("embedding", pool, encoder=HashingEncoder(512), cache=False, **{"descriptions": "all", **kw})


def test_an_instruction_far_from_every_example_is_flagged_novel(pool):
    r = emb(pool, novelty_threshold=0.8)
    known = r.route("open the top drawer")  # an example: cosine 1
    unseen = r.route("rotate the blue knob clockwise")  # no example shares its words
    assert "novel" not in known.flags
    assert "novel" in unseen.flags
    # Without a threshold nothing is ever novel.
    assert "novel" not in emb(pool).route("rotate the blue knob clockwise").flags


def test_leave_one_out_hides_the_task_from_the_novelty_test(pool):
    r = emb(pool, novelty_threshold=0.8)
    assert "novel" not in r.route("open the top drawer").flags
    # With its own task hidden, no other example is within 0.8 of it.
    assert "novel" in r.route("open the top drawer", exclude_task="open-drawer").flags


def test_novel_description_weight_moves_only_novel_probabilities_and_never_scores(pool):
    plain = emb(pool, description_weight=0.3, novelty_threshold=0.8)
    heavy = emb(pool, description_weight=0.3, novelty_threshold=0.8, novel_description_weight=5.0)
    assert heavy.name == "embedding/all+d0.3+n0.8d5" and plain.name == "embedding/all+d0.3+n0.8"
    texts = ["open the top drawer", "the cabinet drawer closes", "turn on the stove", "switch the stove knob"]
    s0, p0, _, f0 = plain.score_batch(texts, [None] * len(texts))
    s1, p1, _, f1 = heavy.score_batch(texts, [None] * len(texts))
    assert np.array_equal(s0, s1)  # the calibrated quantity is the same
    assert f0 == f1
    novel = np.array(["novel" in f for f in f0])
    assert novel.any() and not novel.all()
    assert np.allclose(p0[~novel], p1[~novel])
    assert not np.allclose(p0[novel], p1[novel])


def test_a_novel_instruction_follows_the_description_when_the_examples_mislead():
    # The stove's description ("turns the stove knob on or off") fits; the nearest example is the drawer's.
    data = {**POOL, "experts": [dict(e) for e in POOL["experts"]]}
    data["experts"][1] = {**data["experts"][1],
                          "examples": [{"instruction": "pull the drawer knob", "task": "open-drawer"}]}
    p = ExpertPool.from_dict(data)
    q = "pull the knob on or off"
    light = emb(p, descriptions="examples", description_weight=0.3, novelty_threshold=0.9)
    heavy = emb(p, descriptions="examples", description_weight=0.3, novelty_threshold=0.9, novel_description_weight=3.0)
    assert "novel" in light.route(q).flags
    assert light.route(q).predicted_id == "drawer"
    assert heavy.route(q).predicted_id == "stove"


@pytest.mark.parametrize(("kw", "needle"), [
    ({"novelty_threshold": 1.5}, "novelty_threshold is a cosine"),
    ({"novelty_threshold": -1.0}, "novelty_threshold is a cosine"),
    ({"novel_description_weight": 2.0}, "needs novelty_threshold"),
    ({"novelty_threshold": 0.8, "novel_description_weight": -1.0}, "novel_description_weight must be >= 0"),
])
def test_bad_novelty_options_are_input_errors(pool, kw, needle):
    with pytest.raises(InputError, match=needle):
        emb(pool, **kw)


def test_without_examples_nothing_is_novel_and_the_name_says_so():
    data = {**POOL, "experts": [{k: v for k, v in e.items() if k not in ("examples", "tasks")} for e in POOL["experts"]]}
    r = emb(ExpertPool.from_dict(data), novelty_threshold=0.8, novel_description_weight=2.0)
    assert r.name == "embedding/all"
    assert "novel" not in r.route("rotate the blue knob clockwise").flags


# -- the cascade, gated on novelty -----------------------------------------------------------------
STAGE = {"novelty_threshold": 0.8, "description_weight": 0.3}


def cascade(pool, lm, **kw):
    return make_router("cascade", pool, encoder=HashingEncoder(512), backend=lm, mode="channel",
                       embedding_descriptions="all", embedding_options=STAGE, gate_on="novelty", **kw)


def test_only_novel_instructions_reach_the_lm(pool):
    lm = KeywordLM()
    r = cascade(pool, lm)
    calls = lm.calls
    known = r.route("open the top drawer")
    assert "embedding-decided" in known.flags and lm.calls == calls
    stage = r.embedding.route("open the top drawer")
    assert known.probabilities == pytest.approx(stage.probabilities)
    unseen = r.route("rotate the blue knob clockwise")
    assert lm.calls > calls and "novel" in unseen.flags and "embedding-decided" not in unseen.flags


def test_lm_weight_is_a_product_of_experts_over_the_shortlist(pool):
    lm = KeywordLM()
    q = "rotate the blue knob clockwise"
    replace = cascade(pool, lm, shortlist=3)
    product = cascade(pool, lm, shortlist=3, lm_weight=2.0)
    assert product.name == "cascade/channel/simple/m3/novelty/l2" and replace.name == "cascade/channel/simple/m3/novelty"
    _, p_emb, _, _ = product.embedding.score_batch([q], [None])
    p_lm = np.array([replace.route(q).probabilities[e] for e in pool.ids])
    want = p_emb[0] * p_lm ** 2
    want /= want.sum()
    got = product.route(q).probabilities
    assert [got[e] for e in pool.ids] == pytest.approx(want.tolist())
    # Weight 0: the LM is asked but changes nothing.
    zero = cascade(pool, lm, shortlist=3, lm_weight=0.0).route(q).probabilities
    assert [zero[e] for e in pool.ids] == pytest.approx(p_emb[0].tolist())


@pytest.mark.parametrize(("kw", "needle"), [
    ({"embedding_options": {}}, "needs the embedding stage's novelty_threshold"),
    ({"embedding_options": {**STAGE, "temprature": 0.1}}, "unknown keys"),
    ({"lm_weight": -1.0}, "lm_weight must be >= 0"),
])
def test_bad_novelty_cascade_options_are_input_errors(pool, kw, needle):
    with pytest.raises(InputError, match=needle):
        make_router("cascade", pool, encoder=HashingEncoder(512), backend=KeywordLM(), mode="channel",
                    embedding_descriptions="all", gate_on="novelty", **{"embedding_options": STAGE, **kw})


# -- regressions found in review -------------------------------------------------------------------
def test_examples_without_task_ids_are_examples_to_the_novelty_test():
    # An example may be a bare string (no task id); it is still an example an instruction can be near.
    data = {**POOL, "experts": [{**e, "examples": [x["instruction"] for x in e["examples"]]} for e in POOL["experts"]]}
    r = emb(ExpertPool.from_dict(data), novelty_threshold=0.8)
    assert "novel" not in r.route("open the top drawer").flags
    assert "novel" not in r.route("open the top drawer", exclude_task="open-drawer").flags  # nothing to hide
    assert "novel" in r.route("rotate the blue knob clockwise").flags


def test_examples_without_task_ids_are_examples_to_the_fusion_and_the_templates():
    # Bare-string examples are not descriptions: the description term is the expert's description
    # only, and the template similarity covers them.
    data = {**POOL, "experts": [{**e, "examples": [x["instruction"] for x in e["examples"]]} for e in POOL["experts"]]}
    p = ExpertPool.from_dict(data)
    enc = HashingEncoder(512)
    q = "open the top drawer"  # the drawer expert's (bare) example
    r = emb(p, descriptions="examples", description_weight=1.0)
    s, _, _, _ = r.score_batch([q], [None])
    desc = float(enc.encode([q])[0] @ enc.encode([p["drawer"].descriptions.simple])[0])
    k = p.ids.index("drawer")
    assert s[0, k] == pytest.approx(1.0 + desc, abs=1e-5)  # not 1 + 1: the example is no description
    t = emb(p, descriptions="examples", template_weight=1.0, template_min_df=1)
    st, _, _, _ = t.score_batch([q], [None])
    assert st[0, k] == pytest.approx(2.0, abs=1e-5)  # best example 1 + its template 1


def test_a_cascade_abstains_on_its_stages_calibration_not_on_a_record_of_its_name(pool):
    # A record under the cascade's name says nothing of the stage it was calibrated on: another
    # stage (here without the description fusion, so on another score scale) shares the name.
    name = cascade(pool, KeywordLM()).name
    model = HashingEncoder(512).name
    rec = {"router": name, "model": model, "score_threshold": 1.2, "alpha": 0.05, "n": 40}
    data = {**POOL, "calibration": [rec]}
    other = make_router("cascade", ExpertPool.from_dict(data), encoder=HashingEncoder(512), backend=KeywordLM(),
                        mode="channel", embedding_descriptions="all", embedding_options={"novelty_threshold": 0.8},
                        gate_on="novelty")
    assert other.name == name and other.score_threshold is None
    assert not other.route("open the top drawer").abstained
    # The stage's own record is the one read (its name names every option that shapes the scores).
    stage_rec = {**rec, "router": other.embedding.name, "score_threshold": 0.99}
    staged = make_router("cascade", ExpertPool.from_dict({**POOL, "calibration": [rec, stage_rec]}),
                         encoder=HashingEncoder(512), backend=KeywordLM(), mode="channel", embedding_descriptions="all",
                         embedding_options={"novelty_threshold": 0.8}, gate_on="novelty")
    assert staged.score_threshold == 0.99
    assert make_router("cascade", ExpertPool.from_dict({**POOL, "calibration": [rec, stage_rec]}),
                       encoder=HashingEncoder(512), backend=KeywordLM(), mode="channel", embedding_descriptions="all",
                       embedding_options={"novelty_threshold": 0.8}, gate_on="novelty",
                       score_threshold=0.3).score_threshold == 0.3


def test_the_embedding_router_of_a_pool_whose_default_is_a_cascade_is_the_cascades_stage():
    # Before: make_router("embedding", <LIBERO pool>) fell back to plain simple descriptions (no
    # calibration record, so no abstention), once the LIBERO defaults became a cascade.
    from moira.experts import load_pool

    pool = load_pool("libero-suites")
    enc = HashingEncoder(64)
    r = make_router("embedding", pool, encoder=enc, cache=False)
    stage = make_router(None, pool, encoder=enc, backend=KeywordLM()).embedding
    assert r.name == stage.name == "embedding/all+f+s2+d0.3+t1+w2+n0.9d2"
    # Other descriptions get the router's own defaults, as for any router.
    assert make_router("embedding", pool, encoder=enc, cache=False, descriptions="simple").name == "embedding/simple"


def test_the_product_is_renormalised_over_a_shortlist_smaller_than_the_pool(pool):
    lm = KeywordLM()
    q = "rotate the blue knob clockwise"
    product = cascade(pool, lm, shortlist=2, lm_weight=2.0)
    _, p_emb, _, _ = product.embedding.score_batch([q], [None])
    members = sorted(int(k) for k in np.argsort(-p_emb[0])[:2])
    sub = product._sub(tuple(members))
    _, p_lm, _, _ = sub.score_batch([q], [None])
    want = p_emb[0, members] * p_lm[0] ** 2
    want /= want.sum()
    got = product.route(q).probabilities
    assert [got[pool.ids[k]] for k in members] == pytest.approx(want.tolist())
    outside = set(pool.ids) - {pool.ids[k] for k in members}
    assert all(got[e] == 0.0 for e in outside)


def test_overriding_one_stage_option_of_a_cascade_default_keeps_the_others():
    data = {**POOL, "routing": {"router": "cascade", "descriptions": "simple",
                                "options": {"mode": "channel", "gate_on": "novelty", "embedding_descriptions": "all",
                                            "embedding_options": {"description_weight": 0.3, "novelty_threshold": 0.8}}}}
    p = ExpertPool.from_dict(data)
    r = make_router(None, p, encoder=HashingEncoder(512), backend=KeywordLM(),
                    embedding_options={"novelty_threshold": 0.9})
    assert r.embedding.name == "embedding/all+d0.3+n0.9"
    # The pool's embedding router is the cascade's stage.
    assert make_router("embedding", p, encoder=HashingEncoder(512)).name == "embedding/all+d0.3+n0.8"


@pytest.mark.parametrize("stage, needle", [
    ({"novel_descripton_weight": 2.0}, "Did you mean 'novel_description_weight'"),
    ({"novelty_threshold": 1.5}, "novelty_threshold"),
])
def test_a_bad_cascade_stage_option_fails_when_the_manifest_loads(stage, needle):
    """A manifest is validated whole: a typo or a bad value inside routing.options.embedding_options
    is a PoolError at load naming the field, not an error when the router is first built."""
    from moira.errors import PoolError

    data = {"name": "p", "routing": {"router": "cascade", "options": {"gate_on": "novelty", "embedding_options": stage}},
            "experts": [{"id": "a", "name": "A", "descriptions": {"simple": "opens the drawer", "abstract": "opens"}},
                        {"id": "b", "name": "B", "descriptions": {"simple": "closes the door", "abstract": "closes"}}]}
    with pytest.raises(PoolError, match="routing.options.embedding_options") as err:
        ExpertPool.from_dict(data)
    assert needle in str(err.value)
