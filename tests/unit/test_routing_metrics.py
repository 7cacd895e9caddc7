import pytest

from moira.benchmarks.routing_eval import RoutingResult, evaluate_routing, metrics, plot_confusion
from moira.benchmarks.stats import macro_f1_task_bootstrap
from moira.tasks import TaskItem
from moira.encoders import HashingEncoder
from moira.errors import InputError
from moira.routers import make_router
from moira.testing import tiny_pool


def test_metrics_macro_f1_by_hand():
    y_true = ["a", "a", "b", "b"]
    y_pred = ["a", "b", "b", "b"]
    macro, acc, per, conf = metrics(y_true, y_pred, ["a", "b", "c"])
    # a: p=1, r=.5, f=2/3; b: p=2/3, r=1, f=.8; c has no support and is not averaged.
    assert macro == pytest.approx((2 / 3 + 0.8) / 2)
    assert acc == 0.75
    assert per["c"].support == 0 and per["a"].recall == 0.5
    assert conf.matrix == [[1, 1, 0], [0, 2, 0], [0, 0, 0]]


def test_predicting_a_never_true_expert_costs_precision():
    macro, *_ = metrics(["a", "a"], ["a", "c"], ["a", "c"])
    assert macro == pytest.approx(2 / 3)  # only 'a' is averaged: p=1, r=.5


def _items():
    return [
        TaskItem("open the top drawer", "drawer", "open-drawer", "original"),
        TaskItem("put the black bowl on the plate", "bowl", "bowl-plate", "original"),
        TaskItem("close the bottom drawer", "drawer", "close-drawer", "original"),
    ]


def test_evaluate_routing_rows_and_plot(tmp_path):
    r = make_router("embedding", tiny_pool(), encoder=HashingEncoder(512), descriptions="examples", cache=False)
    res = evaluate_routing(r, _items(), progress=False, tasks_name="toy")
    assert res.n == 3 and res.macro_f1 == 1.0 and res.accuracy == 1.0
    assert [row.predicted for row in res.rows] == ["drawer", "bowl", "drawer"]
    assert res.latency_ms.p50 >= 0 and res.confusion.labels == ["drawer", "bowl", "generalist"]
    out = plot_confusion(res, tmp_path / "c.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_leave_one_out_changes_scores():
    r = make_router("embedding", tiny_pool(), encoder=HashingEncoder(512), descriptions="examples", cache=False)
    full = evaluate_routing(r, _items(), progress=False)
    loo = evaluate_routing(r, _items(), leave_one_out=True, progress=False)
    assert loo.leave_one_out and full.rows[1].confidence != loo.rows[1].confidence


def test_empty_and_taskless_sets_are_refused():
    r = make_router("embedding", tiny_pool(), encoder=HashingEncoder(64), cache=False)
    with pytest.raises(InputError, match="empty"):
        evaluate_routing(r, [], progress=False)
    with pytest.raises(InputError, match="needs task ids"):
        evaluate_routing(r, [TaskItem("open the drawer", "drawer", None, "original")], leave_one_out=True, progress=False)


def test_macro_f1_interval_is_reported_and_can_be_turned_off():
    r = make_router("embedding", tiny_pool(), encoder=HashingEncoder(512), descriptions="examples", cache=False)
    res = evaluate_routing(r, _items(), progress=False)
    assert res.macro_f1_ci is not None and res.macro_f1_ci[0] <= res.macro_f1 <= res.macro_f1_ci[1]
    assert evaluate_routing(r, _items(), progress=False, bootstrap=0).macro_f1_ci is None
    assert RoutingResult.model_validate_json(res.model_dump_json()).macro_f1_ci == res.macro_f1_ci
    with pytest.raises(InputError, match="bootstrap"):
        evaluate_routing(r, _items(), progress=False, bootstrap=-1)


def test_macro_f1_interval_resamples_the_routed_rows_by_task():
    # Two rows per task, some misrouted: the interval is the task bootstrap of these very rows
    # (their predictions, their task ids, the pool's experts, ``bootstrap`` replicates).
    r = make_router("embedding", tiny_pool(), encoder=HashingEncoder(512), descriptions="examples", cache=False)
    items = [TaskItem(text, expert, task, variant) for expert, task, pair in (
        ("drawer", "open-drawer", ("open the top drawer", "pull the top drawer open")),
        ("drawer", "close-drawer", ("close the bottom drawer", "push the bottom drawer shut")),
        ("bowl", "bowl-plate", ("put the black bowl on the plate", "place the black bowl onto the plate")),
        ("bowl", "bowl-drawer", ("put the black bowl in the drawer", "put the bowl in the top drawer")),
        ("drawer", "bowl-on-drawer", ("put the black bowl on the drawer", "set the black bowl on top of the drawer")),
    ) for text, variant in zip(pair, ("original", "perturbed"), strict=True)]
    res = evaluate_routing(r, items, progress=False, bootstrap=500)
    assert res.macro_f1 < 1
    y_true, y_pred = [row.expert for row in res.rows], [row.predicted for row in res.rows]
    by_task = macro_f1_task_bootstrap(y_true, y_pred, [it.task for it in items], r.pool.ids, n_boot=500)
    assert res.macro_f1_ci == pytest.approx(by_task)
    assert by_task != macro_f1_task_bootstrap(y_true, y_pred, [None] * len(items), r.pool.ids, n_boot=500)
    assert by_task != macro_f1_task_bootstrap(y_true, y_pred, [it.task for it in items], r.pool.ids, n_boot=2000)


def test_interval_table_shows_each_default_cell_with_its_interval():
    from moira.benchmarks.routing_table import interval_table

    cells = [{"row": "default", "pool": "p", "variant": "orig", "macro_f1": 1.0, "macro_f1_ci": [1.0, 1.0]},
             {"row": "default", "pool": "p", "variant": "pert test LOO", "macro_f1": 0.8333, "macro_f1_ci": [0.7, 0.93]},
             {"row": "other", "pool": "p", "variant": "orig LOO", "macro_f1": 0.5, "macro_f1_ci": [0.1, 0.9]},
             {"row": "default", "pool": "q", "variant": "orig", "macro_f1": 0.9, "macro_f1_ci": None}]
    md = interval_table({"pools": ["p", "q"], "variants": ["orig", "orig LOO", "pert test", "pert test LOO"],
                         "cells": cells})
    lines = md.splitlines()
    assert lines[0].endswith("| orig | orig LOO | pert test | pert test LOO |")
    assert lines[2] == "| p | 1.00 [1.00, 1.00] | – | – | 0.83 [0.70, 0.93] |"  # "other" rows never leak in
    assert lines[3] == "| q | 0.90 | – | – | – |"


def _row(expert, predicted, style, abstained=False):
    from moira.benchmarks.routing_eval import RoutingRow

    return RoutingRow(instruction="x", expert=expert, predicted=predicted, task=None, variant="blind",
                      confidence=1.0, abstained=abstained, flags=[], style=style)


def test_style_scores_by_hand():
    from moira.benchmarks.routing_eval import style_scores

    rows = [_row("a", "a", "noisy"), _row("a", "b", "noisy", abstained=True), _row("b", "b", "noisy"),
            _row("a", "a", "plain"), _row("b", "b", "plain", abstained=True), _row("b", "b", None)]
    out = style_scores(rows, ["a", "b"])
    assert list(out) == ["plain", "noisy"]  # STYLES order, unstyled rows in none
    # noisy: a p=1 r=.5 f=2/3; b p=.5 r=1 f=2/3
    assert out["noisy"].macro_f1 == pytest.approx(2 / 3) and out["noisy"].n == 3
    assert out["noisy"].accuracy == pytest.approx(2 / 3)
    assert (out["noisy"].abstained, out["noisy"].abstained_share) == (1, pytest.approx(1 / 3))
    assert out["plain"].macro_f1 == 1.0 and out["plain"].abstained_share == 0.5


def test_evaluate_routing_reports_each_style_and_none_for_unstyled_sets():
    r = make_router("embedding", tiny_pool(), encoder=HashingEncoder(512), descriptions="examples", cache=False)
    styled = [TaskItem(it.instruction, it.expert, it.task, "blind", style=s)
              for it, s in zip(_items(), ["spoken", "terse", "spoken"], strict=True)]
    res = evaluate_routing(r, styled, progress=False, bootstrap=0)
    assert [row.style for row in res.rows] == ["spoken", "terse", "spoken"]
    assert {k: v.n for k, v in res.by_style.items()} == {"spoken": 2, "terse": 1}
    assert evaluate_routing(r, _items(), progress=False, bootstrap=0).by_style == {}
    # abstention counted per style: every decision abstains at a threshold above any cosine
    strict = make_router("embedding", tiny_pool(), encoder=HashingEncoder(512), descriptions="examples", cache=False,
                         score_threshold=2.0)
    res = evaluate_routing(strict, styled, progress=False, bootstrap=0)
    assert all(v.abstained_share == 1.0 for v in res.by_style.values())


def test_routing_table_reports_the_blind_set_by_style_beside_out_of_scope_by_kind(monkeypatch, tmp_path):
    import moira.routers.embedding as emb
    from moira.benchmarks.routing_table import BLIND_VARIANTS, run_table, style_table

    # The hashing encoder stands in for MiniLM: what is checked is the table's arrangement, not MiniLM.
    monkeypatch.setattr(emb, "routing_encoder", lambda model=None: HashingEncoder(256))
    test, test_loo = BLIND_VARIANTS[0], BLIND_VARIANTS[1]
    assert (test.split, test.leave_one_out, test_loo.leave_one_out) == ("test", False, True)
    res = run_table([], pools=("metaworld",), variants=(test, test_loo), out=tmp_path)
    by = {c["variant"]: c for c in res["cells"]}
    assert set(by) == {"blind test", "blind test LOO"}
    for c in by.values():
        assert list(c["by_style"]) == ["plain", "spoken", "noisy", "terse", "verbose"]
        assert sum(s["n"] for s in c["by_style"].values()) == c["n"] == 200
    assert set(by["blind test"]["ood"]["out_abstained_by_kind"]) == {"chore", "non_robot", "near_miss"}
    assert "ood" not in by["blind test LOO"]  # out-of-scope rows have no task to hide
    md = style_table(res)
    assert "| metaworld blind test |" in md and "out-of-scope near_miss abstained" in md
    assert "routing-dev" in (tmp_path / "table.md").read_text()


def test_batched_evaluation_makes_the_same_decisions():
    r = make_router("embedding", tiny_pool(), encoder=HashingEncoder(512), descriptions="examples", cache=False)
    for loo in (False, True):
        one = evaluate_routing(r, _items(), leave_one_out=loo, progress=False, bootstrap=0)
        many = evaluate_routing(r, _items(), leave_one_out=loo, progress=False, bootstrap=0, batch=True)
        assert [x.predicted for x in one.rows] == [x.predicted for x in many.rows]
        assert [x.confidence for x in one.rows] == pytest.approx([x.confidence for x in many.rows], abs=1e-5)
