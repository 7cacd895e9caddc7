"""Calibrated abstention: the split-conformal rule, the records in a manifest, routers that read
them, and what an abstained decision does (fallback, or the engine's refusal)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from moira.engine import Engine
from moira.errors import AbstentionError, InputError
from moira.experts import ExpertPool, load_pool
from moira.routers import make_router
from moira.testing.lm import KeywordLM
from moira.routers.base import make_decision
from moira.routers.prompt import prompt_name
from moira.routers.calibration import (
    CALIBRATION_COMMENT,
    calibrate_router,
    conformal_threshold,
    in_scope_texts,
    render_calibration,
    style_threshold,
    write_calibration,
)
from moira.testing import TINY_POOL, EchoBackend, hashing_encoder, tiny_pool

OUT_OF_SCOPE = ["what is the weather tomorrow", "tell me a joke", "book a flight to paris"]

# A pool with many tasks per expert, generated from one template per expert with its own slot
# words: in-scope texts of unseen tasks are exchangeable with the examples routed leave-one-out.
TEMPLATES = {
    "drawer": ("open the {} drawer of the cabinet", ["top", "middle", "bottom", "left", "right", "small", "large",
                                                      "wooden", "metal", "front", "back", "upper", "lower", "side"]),
    "bowl": ("put the {} bowl on the plate", ["black", "white", "red", "blue", "green", "big", "small", "round",
                                               "deep", "plastic", "ceramic", "glass", "steel", "striped"]),
    "stove": ("turn the {} knob of the stove", ["left", "right", "front", "back", "first", "second", "third",
                                                 "fourth", "red", "black", "big", "small", "middle", "outer"]),
}


def _template_pool(words_per_expert: int = 10) -> dict:
    experts = []
    for eid, (tpl, words) in TEMPLATES.items():
        used = words[:words_per_expert]
        experts.append({
            "id": eid, "name": eid, "descriptions": {"simple": tpl.format("any"), "abstract": eid},
            "examples": [{"instruction": tpl.format(w), "task": f"{eid}-{w}"} for w in used],
            "tasks": [f"{eid}-{w}" for w in used],
        })
    return {"name": "templates", "experts": experts}


def _router(pool, **kw):
    return make_router("embedding", pool, encoder=hashing_encoder(512), descriptions="examples", cache=False, **kw)


# -- the conformal rule ---------------------------------------------------------------------------
def test_conformal_threshold_is_the_floor_alpha_n_plus_1_th_smallest_score():
    s = np.arange(1.0, 100.0)  # 99 scores
    assert conformal_threshold(s, 0.05) == 5.0  # floor(0.05 * 100) = 5
    assert conformal_threshold(s[::-1], 0.10) == 10.0  # order does not matter


@pytest.mark.parametrize(("n", "alpha"), [(10, 0.05), (48, 0.02)])
def test_too_few_texts_for_alpha_are_refused_with_the_count_needed(n, alpha):
    with pytest.raises(InputError, match=r"needs at least \d+ in-scope texts"):
        conformal_threshold(np.ones(n), alpha)


@pytest.mark.parametrize("alpha", [0.0, 1.0, -0.1])
def test_alpha_outside_the_open_unit_interval_is_refused(alpha):
    with pytest.raises(InputError, match="alpha"):
        conformal_threshold(np.ones(100), alpha)


@pytest.mark.parametrize("alpha", [0.02, 0.05, 0.1])
def test_held_back_in_scope_abstention_rate_stays_near_alpha(alpha):
    # Exchangeable in-scope scores: calibrate on 300, abstain on 20,000 held back; over repetitions
    # the rate is at most alpha (conformal guarantee) and not far below it (the rule is tight).
    rng = np.random.default_rng(0)
    rates = []
    for _ in range(40):
        cal, held = rng.normal(0.7, 0.1, 300), rng.normal(0.7, 0.1, 20_000)
        rates.append(np.mean(held < conformal_threshold(cal, alpha)))
    assert np.mean(rates) <= alpha + 0.005
    assert np.mean(rates) >= alpha - 1.5 / 301 - 0.005


def test_router_calibration_holds_on_unseen_in_scope_tasks():
    # Calibrate on 10 tasks per expert (leave-one-task-out), then route 4 unseen tasks per expert:
    # in-scope abstention stays near alpha while the out-of-scope requests are all abstained on.
    pool = ExpertPool.from_dict(_template_pool(10))
    rec = calibrate_router(_router(pool, calibrated=False), alpha=0.1, rephrasings=False)
    assert rec["n"] == 30 and rec["alpha"] == 0.1 and rec["model"] == "hashing-512"
    r = _router(pool, score_threshold=rec["score_threshold"])
    held = [tpl.format(w) for tpl, words in TEMPLATES.values() for w in words[10:]]
    in_rate = np.mean([r.route(t).abstained for t in held])
    assert in_rate <= 0.25
    assert all(r.route(t).abstained for t in OUT_OF_SCOPE)


# -- decisions ------------------------------------------------------------------------------------
def test_a_best_score_below_the_threshold_abstains_flagged_out_of_scope():
    pool = tiny_pool()
    scores = np.array([0.31, 0.30, 0.10])
    probs = np.array([0.9, 0.05, 0.05])  # a confident softmax over poor matches
    d = make_decision(pool, "x", scores, probs, 1.0, "r", threshold=0.0, score_threshold=0.4)
    assert d.abstained and "out-of-scope" in d.flags and d.expert_id == "generalist" and d.predicted_id == "drawer"
    d = make_decision(pool, "x", scores, probs, 1.0, "r", threshold=0.0, score_threshold=0.3)
    assert not d.abstained and d.expert_id == "drawer"


def test_without_a_fallback_the_abstained_decision_says_so():
    pool = tiny_pool(fallback=None)
    r = _router(pool, score_threshold=0.99)
    d = r.route("tell me a joke")
    assert d.abstained and "out-of-scope" in d.flags and "fallback" not in d.flags
    assert d.expert_id == d.predicted_id  # nobody to hand it to: the caller must refuse


def test_the_engine_sends_a_calibrated_abstention_to_the_fallback_or_refuses():
    data = {**TINY_POOL, "calibration": [{"router": "embedding/examples", "model": "hashing-512",
                                          "score_threshold": 0.5, "alpha": 0.05, "n": 40}]}
    pool = ExpertPool.from_dict(data)
    eng = Engine(_router(pool), EchoBackend(pool.ids))
    assert eng.start("open the top drawer", episode_id="in").expert_id == "drawer"
    d = eng.start("tell me a joke", episode_id="out")
    assert d.abstained and d.expert_id == "generalist" and "fallback" in d.flags
    lone = ExpertPool.from_dict({**data, "fallback": None})
    eng = Engine(_router(lone), EchoBackend(lone.ids))
    with pytest.raises(AbstentionError, match="no fallback"):
        eng.start("tell me a joke", episode_id="out")
    assert eng.live == []
    assert eng.start("open the top drawer").expert_id == "drawer"


# -- records in the manifest ----------------------------------------------------------------------
def test_a_router_reads_its_own_record_only():
    recs = [{"router": "embedding/examples", "model": "hashing-512", "score_threshold": 0.42, "alpha": 0.05, "n": 40},
            {"router": "embedding/examples", "model": "other-encoder", "score_threshold": 0.9, "alpha": 0.05, "n": 40},
            {"router": "embedding/simple", "model": "hashing-512", "score_threshold": 0.8, "alpha": 0.05, "n": 40}]
    pool = ExpertPool.from_dict({**TINY_POOL, "calibration": recs})
    assert _router(pool).score_threshold == 0.42
    assert _router(pool, calibrated=False).score_threshold is None
    assert _router(pool, score_threshold=0.1).score_threshold == 0.1
    assert make_router("embedding", pool, encoder=hashing_encoder(256), descriptions="examples",
                       cache=False).score_threshold is None  # another model's scale: ignored


def test_write_calibration_keeps_comments_and_other_routers_records(tmp_path):
    path = tmp_path / "pool.yaml"
    old = {"router": "embedding/simple", "model": "m", "score_threshold": 0.5, "alpha": 0.05, "n": 30, "sources": []}
    text = "# my pool\nname: tiny\n" + render_calibration([old]) + yaml.safe_dump(
        {"experts": TINY_POOL["experts"]}, sort_keys=False)
    path.write_text(text)
    new = {"router": "embedding/examples", "model": "m", "score_threshold": 0.3, "alpha": 0.05, "n": 30, "sources": ["x"]}
    write_calibration(path, [new])
    write_calibration(path, [{**new, "score_threshold": 0.25}])  # again: replaced, not duplicated
    out = path.read_text()
    assert out.startswith("# my pool\n") and out.count(CALIBRATION_COMMENT) == 1 and out.count("calibration:") == 1
    recs = load_pool(path).manifest.calibration
    assert [(r.router, r.score_threshold) for r in recs] == [("embedding/simple", 0.5), ("embedding/examples", 0.25)]


def test_style_threshold_is_the_lowest_per_style_conformal_threshold():
    plain = list(np.arange(1.0, 101.0))           # 100 rows: k = floor(0.05 * 101) = 5 -> 5.0
    noisy = list(np.arange(0.5, 20.5, 1.0))       # 20 rows: k = 1 -> 0.5
    terse = [3.0, 4.0, 9.0]                       # 3 rows: too few for alpha, k = 1 -> 3.0
    thr, by = style_threshold(plain + noisy + terse, [("plain",)] * 100 + [("noisy",)] * 20 + [("terse",)] * 3, 0.05)
    assert by == {"plain": 5.0, "noisy": 0.5, "terse": 3.0} and thr == 0.5
    # One group alone is the pooled rule; a row may be in two groups.
    s = list(np.random.default_rng(0).normal(size=60))
    assert style_threshold(s, [("pooled",)] * 60, 0.1)[0] == conformal_threshold(s, 0.1)
    thr, by = style_threshold([1.0, 2.0, 3.0], [("pooled", "plain"), ("pooled",), ("plain",)], 0.5)
    assert by == {"pooled": 1.0, "plain": 1.0}
    with pytest.raises(InputError, match="3 scores for 2 rows"):
        style_threshold([1.0, 2.0, 3.0], [("a",), ("b",)], 0.05)


def test_a_low_scoring_style_lowers_the_threshold_to_its_own():
    # Pooled, the 5 lowest of 100 rows are all "noisy" and set the threshold at the 5th; by style,
    # noisy's own 5th-of-20 threshold is lower: fewer noisy requests abstain.
    scores = [10.0 + i for i in range(80)] + [float(i) for i in range(20)]
    styles = [("pooled",)] * 80 + [("noisy",)] * 20
    thr, by = style_threshold(scores, styles, 0.05)
    assert conformal_threshold(scores, 0.05) == 4.0 and thr == by["noisy"] == 0.0
    assert by["pooled"] == 13.0  # floor(0.05 * 81) = 4th of the 80 pooled rows: the pooled rule alone


def test_style_threshold_refuses_bad_alpha_and_no_rows():
    with pytest.raises(InputError, match=r"alpha must be in \(0, 1\), got 1.0"):
        style_threshold([1.0], [("pooled",)], 1.0)
    with pytest.raises(InputError, match="no in-scope scores to calibrate on"):
        style_threshold([], [], 0.05)


class _FakeRouter:
    """What calibrate_router reads of a router: its pool, name and model (scores come from best_scores)."""

    name, model_name = "embedding/x", "hash"

    def __init__(self, pool):
        self.pool = pool


def _calibrate_with(monkeypatch, scores, groups, alpha=0.05):
    import moira.routers.calibration as cal

    rows = [(f"text {i}", None) for i in range(len(scores))]
    monkeypatch.setattr(cal, "in_scope_texts", lambda pool, rephrasings=True, styles=True: (rows, ["src"], groups))
    monkeypatch.setattr(cal, "best_scores", lambda router, rows: np.asarray(scores, dtype=float))
    return calibrate_router(_FakeRouter(tiny_pool()), alpha=alpha)


def test_calibrate_router_records_the_lowest_group_threshold_and_lists_every_group(monkeypatch):
    # 40 pooled rows scoring 10..49 (k = floor(0.05 * 41) = 2: 11.0), 20 spoken rows 5..24 routed
    # normally (k = 1: 5.0), 20 noisy ones 2..21 (2.0): the noisy group sets the pool's threshold.
    scores = [10.0 + i for i in range(40)] + [5.0 + i for i in range(20)] + [2.0 + i for i in range(20)]
    groups = [("pooled",)] * 40 + [("spoken",)] * 20 + [("noisy",)] * 20
    rec = _calibrate_with(monkeypatch, scores, groups)
    assert rec["score_threshold"] == round(2.0 - 5e-5, 4) and rec["n"] == 80
    assert rec["sources"] == ["src", "thresholds by group: pooled 11.0000 (n 40), spoken 5.0000 (n 20), "
                                     "noisy 2.0000 (n 20)"]
    # Without the style groups the record is the pooled rule's, as before issue 22.
    assert _calibrate_with(monkeypatch, scores[:40], groups[:40])["score_threshold"] == round(11.0 - 5e-5, 4)


def test_calibrate_router_refuses_too_few_pooled_rows_whatever_the_style_groups(monkeypatch):
    # 10 pooled rows are too few for alpha 0.05 (19 needed); 100 styled rows do not make up for them,
    # since a style group of any size contributes (k >= 1).
    with pytest.raises(InputError, match="19"):
        _calibrate_with(monkeypatch, [1.0] * 110, [("pooled",)] * 10 + [("noisy",)] * 100)


def test_in_scope_texts_add_the_blind_sets_dev_half_with_its_styles():
    pool = load_pool("metaworld")
    rows, sources, groups = in_scope_texts(pool)
    from moira.tasks import load_task_set
    from moira.tasks.splits import split_items

    blind = load_task_set("routing-dev", pool)
    dev = {it.instruction for it in split_items(blind, "dev")}
    test = {it.instruction for it in split_items(blind, "test")}
    assert len(rows) == len(groups) and not {x for x, _ in rows} & test
    added = [(x, t, g) for (x, t), g in zip(rows, groups, strict=True) if x in dev]
    assert len(added) == 200 and all(t is None for _, t, _ in added)
    # in their style's group only: the pooled group is the rule before issue 22
    assert {g for *_, g in added} == {(s,) for s in ("plain", "spoken", "noisy", "terse", "verbose")}
    assert groups[:46] == [("pooled",)] * 46 and "routing-dev rows (dev half: " in sources[-1]
    # rows routed with their task hidden are pooled only; normally routed rephrasings also "plain"
    assert all(g == ("pooled",) for (_, t), g in zip(rows, groups, strict=True) if t is not None)
    assert sum(g == ("pooled", "plain") for g in groups) == 50
    # A pool the blind set does not cover calibrates as before.
    assert set(in_scope_texts(tiny_pool(), rephrasings=True)[2]) == {("pooled",)}


def test_in_scope_texts_hide_each_examples_own_task_and_add_the_dev_rephrasings():
    rows, sources, _ = in_scope_texts(tiny_pool(), rephrasings=False)
    assert rows == [("open the top drawer", "open-drawer"), ("close the bottom drawer", "close-drawer"),
                    ("put the black bowl on the plate", "bowl-plate")]
    assert "own task hidden" in sources[0]
    rows, sources, groups = in_scope_texts(load_pool("libero-spatial-goal"))
    assert any("dev half" in s for s in sources) and sum(t is None for _, t in rows[:80]) == 30
    # The dev rephrasings come a second time with their task hidden (every LIBERO task has examples).
    again = rows[50:80]
    assert len(again) == 30 and all(t is not None for _, t in again)
    assert [x for x, _ in again] == [x for x, t in rows[20:50]]
    assert sources[2] == "30 of them again with their own task hidden"
    assert groups[20:50] == [("pooled", "plain")] * 30 and len(rows) == 80 + 80  # then the blind set's 80 dev rows


@pytest.mark.parametrize("name", ["libero-spatial-goal", "metaworld"])
def test_in_scope_texts_read_no_test_half_rephrasing(name):
    from moira.tasks import default_task_set, load_task_set
    from moira.tasks.splits import split_items

    pool = load_pool(name)
    items = load_task_set(default_task_set(pool), pool, perturbed=True)
    dev = {(it.instruction, it.task) for it in split_items(items, "dev")}
    test = {it.instruction for it in split_items(items, "test")} - {it.instruction for it in split_items(items, "dev")}
    examples = {(x.instruction, x.task) for e in pool for x in e.examples if x.task}
    rows, _, _ = in_scope_texts(pool)
    assert not {x for x, _ in rows} & test
    # Every row is an example (its task hidden) or a dev rephrasing (routed normally, or its task
    # hidden), or a row of the blind set's dev half (routed normally).
    from moira.tasks.splits import split_items as halves

    blind_dev = {it.instruction for it in halves(load_task_set("routing-dev", pool), "dev")}
    assert all((x, t) in examples or (t is None and x in {d for d, _ in dev}) or (x, t) in dev
               or (t is None and x in blind_dev) for x, t in rows)


@pytest.mark.parametrize("name", ["libero-spatial-goal", "libero-suites", "gr1-embodiments", "metaworld"])
def test_every_builtin_pool_ships_calibrated_for_its_default_and_the_prompt_router(name):
    pool = load_pool(name)
    routers = {r.router for r in pool.manifest.calibration}
    # The default router's own name (doubles for the encoder and the LM: names do not depend on them).
    lm = {"backend": KeywordLM()} if pool.manifest.routing.router == "cascade" else {}
    assert make_router(None, pool, encoder=hashing_encoder(64), **lm).name in routers, routers
    assert prompt_name(pool, "channel", "simple") in routers  # the prompt router's default name
    for rec in pool.manifest.calibration:
        assert rec.n >= 1 / rec.alpha - 1


def test_a_pool_whose_routing_asks_for_the_pooled_rule_is_calibrated_without_style_groups():
    from moira.routers.calibration import calibrate_router, in_scope_texts

    by_style = load_pool("metaworld")
    data = by_style.manifest.model_dump()
    data["routing"]["calibration_groups"] = "pooled"
    pooled = ExpertPool.from_dict(data, source="<pooled>")
    rows_s, _, groups_s = in_scope_texts(by_style)
    rows_p, sources_p, groups_p = in_scope_texts(pooled, styles=False)
    assert len(rows_p) < len(rows_s) and not any("routing-dev" in s for s in sources_p)
    router = make_router("embedding", pooled, encoder=hashing_encoder(256), descriptions="simple", cache=False,
                         calibrated=False)
    rec = calibrate_router(router, alpha=0.05)
    assert rec["n"] == len(rows_p) and rec["sources"][-1].startswith("thresholds by group: pooled") \
        and "plain" not in rec["sources"][-1]
