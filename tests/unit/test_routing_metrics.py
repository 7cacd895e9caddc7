import pytest

from moira.benchmarks.routing_eval import evaluate_routing, metrics, plot_confusion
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
