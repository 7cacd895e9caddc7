"""The cascade router: embedding shortlist, prompt-LM choice, decisions over every expert."""

from __future__ import annotations

import re

import numpy as np
import pytest

from moira.encoders import HashingEncoder
from moira.errors import InputError
from moira.experts import ExpertPool
from moira.routers import make_router
from moira.routers.cascade import CascadeRouter
from moira.testing.lm import KeywordLM, tiny_causal_lm

from test_prompt_router import POOL, QUERIES

EXTRA = [
    {"id": f"filler{i}", "name": f"Filler {i}",
     "descriptions": {"simple": f"waters plant number {i} in the garden", "abstract": f"garden care {i}"}}
    for i in range(5)
]


@pytest.fixture
def pool() -> ExpertPool:
    return ExpertPool.from_dict({**POOL, "experts": POOL["experts"] + EXTRA})


def cascade(pool, lm=None, **kw) -> CascadeRouter:
    # gate=10: the LM decides every query (the tests of the LM stage); the gate has its own tests.
    return make_router("cascade", pool, encoder=HashingEncoder(), backend=lm or KeywordLM(), **{"gate": 10.0, **kw})


def test_registered_and_named_by_mode_and_shortlist(pool):
    r = cascade(pool, shortlist=3, mode="score")
    assert isinstance(r, CascadeRouter) and r.name == "cascade/score/simple/m3/g10"


def test_decision_covers_every_expert_with_lm_probabilities_on_the_shortlist(pool):
    r = cascade(pool, shortlist=3, mode="score", calibrate=True, permutations=1)
    emb, _, _, _ = r.embedding.score_batch(["open the drawer"], [None])
    short = {pool.ids[k] for k in np.argsort(-emb[0])[:3]}
    d = r.route("open the drawer")
    assert set(d.probabilities) == set(pool.ids)
    assert sum(d.probabilities.values()) == pytest.approx(1.0)
    assert {e for e, p in d.probabilities.items() if p > 0} <= short
    # Shortlisted experts rank first; the rest follow by embedding score.
    assert set(d.ranking[:3]) == short
    rest = d.ranking[3:]
    assert [d.scores[e] for e in rest] == sorted((d.scores[e] for e in rest), reverse=True)
    assert d.predicted_id == "drawer"


def test_the_lm_reads_only_the_shortlisted_descriptions(pool):
    lm = KeywordLM()
    r = cascade(pool, lm=lm, shortlist=2, mode="score", permutations=1, calibrate=False)
    r.route("turn the stove on")
    prompt = lm.prefixes[-1]
    assert "turns the stove knob" in prompt
    assert sum(f"waters plant number {i}" in prompt for i in range(5)) <= 1
    assert len(re.findall(r"^[A-Z]\. ", prompt, flags=re.M)) == 2  # two labelled expert lines


def test_sub_routers_are_cached_per_shortlist_and_share_one_lm(pool):
    lm = KeywordLM()
    r = cascade(pool, lm=lm, shortlist=2, mode="score")
    r.route_batch(list(QUERIES) + list(QUERIES))
    assert 1 <= len(r._subs) <= 1 + len(QUERIES)
    assert all(s.lm is lm for s in r._subs.values())
    again = r.route("open the drawer")
    assert again.predicted_id == "drawer"


def test_routes_like_the_prompt_router_when_the_shortlist_is_the_whole_pool():
    small = ExpertPool.from_dict(POOL)
    lm = KeywordLM()
    c = cascade(small, lm=lm, shortlist=10, mode="score", permutations=3)
    p = make_router("prompt", small, backend=lm, mode="score", permutations=3)
    for q in QUERIES:
        assert c.route(q).probabilities == pytest.approx(p.route(q).probabilities)


def test_leave_one_out_reaches_the_sub_router(pool):
    lm = KeywordLM()
    r = cascade(pool, lm=lm, shortlist=3, mode="score", permutations=1)
    r.route("open the drawer", exclude_task="open-drawer")
    assert "open the top drawer" not in lm.prefixes[-1]


def test_runs_on_a_real_tiny_transformer_in_channel_mode(pool):
    r = cascade(pool, lm=tiny_causal_lm(seed=2), shortlist=3)
    d = r.route("open the drawer")
    assert sum(d.probabilities.values()) == pytest.approx(1.0)
    assert sum(p > 0 for p in d.probabilities.values()) <= 3


@pytest.mark.parametrize("kw, match", [({"shortlist": 0}, "shortlist must be >= 1"),
                                       ({"descriptions": "examples"}, "embedding_descriptions"),
                                       ({"mode": "nope"}, "mode must be one of")])
def test_bad_options_are_input_errors(pool, kw, match):
    with pytest.raises(InputError, match=match):
        cascade(pool, **kw)


def test_clear_embedding_decisions_skip_the_lm_and_equal_the_embedding_router(pool):
    lm = KeywordLM()
    r = cascade(pool, lm=lm, shortlist=3, mode="channel", gate=0.0)
    emb = make_router("embedding", pool, encoder=HashingEncoder())
    for q in QUERIES:
        d, e = r.route(q), emb.route(q)
        assert d.predicted_id == e.predicted_id and "embedding-decided" in d.flags
    assert lm.calls == 0


def test_ambiguous_decisions_go_to_the_lm(pool):
    lm = KeywordLM()
    r = cascade(pool, lm=lm, shortlist=3, mode="channel", gate=10.0)
    before = lm.calls
    d = r.route("open the drawer")
    assert lm.calls > before and "embedding-decided" not in d.flags


def test_cascade_abstains_where_its_embedding_stage_does(pool):
    r = cascade(pool, shortlist=3, mode="channel", gate=0.0)
    emb = make_router("embedding", pool, encoder=HashingEncoder(), score_threshold=0.2)
    r2 = cascade(pool, shortlist=3, mode="channel", gate=0.0, score_threshold=0.2)
    assert r.score_threshold is None
    for q in ["open the drawer", "what is the capital of France"]:
        assert r2.route(q).abstained == emb.route(q).abstained
