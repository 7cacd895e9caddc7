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
from moira.testing import tiny_pool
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
                                       ({"max_subrouters": 0}, "max_subrouters must be >= 1"),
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


class _Stage:
    """An embedding stage double: fixed (scores, probabilities) rows for every query."""

    def __init__(self, scores, probs):
        self.scores, self.probs = np.asarray(scores, float), np.asarray(probs, float)
        self.score_threshold = None
        self.model_name = "stage-double"

    def score_batch(self, instructions, exclude_tasks):
        n = len(instructions)
        return np.tile(self.scores, (n, 1)), np.tile(self.probs, (n, 1)), [None] * n, [[] for _ in range(n)]

    def prepare(self, instructions, exclude_tasks):
        return list(instructions)


def _with_stage(r, scores, probs):
    K = len(r.pool)
    r.embedding = _Stage(list(scores) + [0.0] * (K - len(scores)), list(probs) + [0.0] * (K - len(probs)))
    return r


def test_gate_on_probability_measures_the_probability_gap(pool):
    lm = KeywordLM()
    # Scores 0.50 / 0.49 (within the score gate) but probabilities 0.9 / 0.1 (far apart).
    clear = _with_stage(cascade(pool, lm=lm, shortlist=2, mode="channel", gate=0.5, gate_on="probability"),
                        [0.50, 0.49], [0.9, 0.1])
    assert clear.name.endswith("/g0.5")
    d = clear.route("open the drawer")
    assert "embedding-decided" in d.flags and lm.calls == 0
    close = _with_stage(cascade(pool, lm=lm, shortlist=2, mode="channel", gate=0.5, gate_on="score"),
                        [0.50, 0.49], [0.9, 0.1])
    assert close.name.endswith("/g0.5/score")
    assert "embedding-decided" not in close.route("open the drawer").flags and lm.calls > 0


def test_the_shortlist_follows_the_stage_ranking_and_a_probe_disagreement_goes_to_the_lm(pool):
    lm = KeywordLM()
    # A probe ranks expert 1 first although expert 0 has the higher score: the score gap of the
    # stage's best two (1, then 0) is negative, so even a zero-width score gate asks the LM.
    r = _with_stage(cascade(pool, lm=lm, shortlist=2, mode="channel", gate=0.0, gate_on="score"),
                    [0.6, 0.5, 0.55], [0.2, 0.7, 0.1])
    d = r.route("open the drawer")
    assert "embedding-decided" not in d.flags and lm.calls > 0
    on_list = {k for k, p in d.probabilities.items() if p > 0}
    assert on_list <= {pool.ids[0], pool.ids[1]}  # the stage's best two by probability, not by score
    # Where probe and score agree and the gap is wide, the stage decides with its own probabilities.
    r2 = _with_stage(cascade(pool, lm=KeywordLM(), shortlist=2, mode="channel", gate=0.05, gate_on="score"),
                     [0.5, 0.9], [0.1, 0.9])
    d2 = r2.route("open the drawer")
    assert "embedding-decided" in d2.flags and d2.predicted_id == pool.ids[1]


def test_bad_gate_on_is_an_input_error(pool):
    with pytest.raises(InputError, match="gate_on must be one of"):
        cascade(pool, gate_on="margin")


def test_threads_routing_through_one_cascade_with_a_tiny_sub_router_cache(pool):
    """An Engine used from several threads routes outside its lock: sub-routers built and evicted
    concurrently (a one-entry cache, every query its own shortlist) must give every thread the
    decision it would get alone, with no error. The race is a few bytecodes wide, so the threaded
    phase runs 20 times with the switch interval at its minimum; the OrderedDict cache this replaced
    failed it in 6 of 6 runs (KeyError from move_to_end after a concurrent eviction)."""
    import sys
    import threading

    r = cascade(pool, lm=KeywordLM(), shortlist=2, mode="score", max_subrouters=1, calibrate=False)
    queries = list(QUERIES) + ["water plant number 3", "water plant number 1 in the garden"]
    alone = {q: r.route(q).predicted_id for q in queries}
    errors: list[BaseException] = []
    wrong: list[str] = []

    def work(k: int, start: threading.Barrier) -> None:
        start.wait()
        try:
            for i in range(60):
                q = queries[(i + k) % len(queries)]
                if r.route(q).predicted_id != alone[q]:
                    wrong.append(q)
        except BaseException as e:  # noqa: BLE001 - the test reports any failure
            errors.append(e)

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as CPython allows: races show up here
    try:
        for _ in range(20):
            start = threading.Barrier(8)
            threads = [threading.Thread(target=work, args=(k, start)) for k in range(8)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            if errors or wrong:
                break
    finally:
        sys.setswitchinterval(interval)
    assert not errors and not wrong, (errors[:1], wrong[:3])
    assert len(r._subs) == 1


def test_the_lm_reads_the_text_the_stage_embedded():
    # A novel request with a typo: the stage corrects it and the LM is asked about the corrected text.
    seen = []

    class Recording(KeywordLM):
        def continuation_logprobs(self, prefixes, continuation):
            seen.append(continuation)
            return super().continuation_logprobs(prefixes, continuation)

    r = make_router("cascade", tiny_pool(), encoder=HashingEncoder(256), backend=Recording(), shortlist=2,
                    embedding_descriptions="examples", gate_on="novelty", lm_weight=1.0,
                    embedding_options={"novelty_threshold": 0.99, "normalize": True, "spelling": 2})
    r.route("Hey robot, could you shut the botom drawer?")
    assert seen and all("botom" not in c and "robot" not in c for c in seen)
    assert any("shut the bottom drawer" in c for c in seen)
