"""Out-of-scope evaluation (``moira eval routing --ood``) and the dev/test split rule."""

from __future__ import annotations

import json

import pytest

from moira.benchmarks.routing_eval import evaluate_ood, plot_ood
from moira.errors import TaskSetError
from moira.experts import load_pool
from moira.routers import make_router
from moira.tasks import TaskItem, load_task_set
from moira.tasks.splits import load_out_of_scope, split_items
from moira.testing import hashing_encoder, tiny_pool

IN_SCOPE = [TaskItem("open the top drawer", "drawer", "open-drawer"),
            TaskItem("close the bottom drawer", "drawer", "close-drawer"),
            TaskItem("put the black bowl on the plate", "bowl", "bowl-plate")]


def _ood_rows(tmp_path, texts):
    path = tmp_path / "ood.jsonl"
    path.write_text("".join(json.dumps({"instruction": t, "kind": "request"}) + "\n" for t in texts))
    return load_out_of_scope(path)


def _router(**kw):
    return make_router("embedding", tiny_pool(), encoder=hashing_encoder(512), descriptions="examples", cache=False, **kw)


def test_shares_and_auroc_of_a_threshold_that_separates_them(tmp_path):
    ood = _ood_rows(tmp_path, ["tell me a joke", "book a flight to paris", "what is the weather tomorrow"])
    res = evaluate_ood(_router(score_threshold=0.5), IN_SCOPE, ood, progress=False)
    assert (res.n_in, res.n_out) == (3, 3)
    assert res.out_abstained == 1.0 and res.in_abstained == 0.0 and res.auroc == 1.0
    assert res.out_abstained_by_kind == {"request": 1.0} and res.score_threshold == 0.5
    assert [r.expert for r in res.rows] == ["drawer", "drawer", "bowl", None, None, None]
    # Without calibration nothing abstains, but the score still ranks them (AUROC is the router's).
    res = evaluate_ood(_router(), IN_SCOPE, ood, progress=False)
    assert res.out_abstained == 0.0 and res.auroc == 1.0 and res.score_threshold is None


def test_in_scope_abstention_is_reported_per_style(tmp_path):
    ood = _ood_rows(tmp_path, ["tell me a joke"])
    styled = [TaskItem(it.instruction, it.expert, it.task, "blind", style=s)
              for it, s in zip(IN_SCOPE, ["noisy", "plain", "noisy"], strict=True)]
    # a threshold between the rows' scores: find it from an uncalibrated run
    sup = {r.instruction: r.support for r in evaluate_ood(_router(), styled, ood, progress=False).rows}
    thr = (sup["open the top drawer"] + sup["put the black bowl on the plate"]) / 2
    lo, hi = sorted([sup["open the top drawer"], sup["put the black bowl on the plate"]])
    assert lo < hi  # the hashing encoder gives them different scores
    res = evaluate_ood(_router(score_threshold=thr), styled, ood, progress=False)
    by_row = {r.instruction: r.abstained for r in res.rows if r.expert is not None}
    expect_noisy = (by_row["open the top drawer"] + by_row["put the black bowl on the plate"]) / 2
    assert res.in_abstained_by_style == {"plain": float(by_row["close the bottom drawer"]), "noisy": expect_noisy}
    assert evaluate_ood(_router(), IN_SCOPE, ood, progress=False).in_abstained_by_style == {}


def test_plot_is_written(tmp_path):
    ood = _ood_rows(tmp_path, ["tell me a joke", "sing a song"])
    path = plot_ood(evaluate_ood(_router(score_threshold=0.5), IN_SCOPE, ood, progress=False), tmp_path / "ood.png")
    assert path.stat().st_size > 1000


def test_an_out_of_scope_row_naming_an_expert_is_refused(tmp_path):
    path = tmp_path / "bad.jsonl"
    path.write_text(json.dumps({"instruction": "open the drawer", "expert": "drawer"}) + "\n")
    with pytest.raises(TaskSetError, match="names no expert"):
        load_out_of_scope(path)


@pytest.mark.parametrize("suffix", [".txt", ".yaml"])
def test_text_and_yaml_files(tmp_path, suffix):
    path = tmp_path / f"ood{suffix}"
    path.write_text("tell me a joke\nsing a song\n" if suffix == ".txt" else "request: [tell me a joke, sing a song]\n")
    rows = load_out_of_scope(path)
    assert [r.instruction for r in rows] == ["tell me a joke", "sing a song"]
    assert [r.part for r in rows] == ["dev", "test"]


def test_builtin_out_of_scope_set_has_three_kinds_split_in_halves():
    rows = load_out_of_scope()
    kinds = {r.kind for r in rows}
    assert kinds == {"chore", "request", "near-miss"}
    dev, test = load_out_of_scope(part="dev"), load_out_of_scope(part="test")
    assert len(dev) + len(test) == len(rows) and not {r.instruction for r in dev} & {r.instruction for r in test}
    for k in kinds:
        assert abs(sum(r.kind == k for r in dev) - sum(r.kind == k for r in test)) <= 1


def test_no_out_of_scope_row_is_a_task_of_a_builtin_pool():
    texts = {r.instruction for r in load_out_of_scope()}
    for name in ("libero-suites", "gr1-embodiments", "metaworld"):
        pool = load_pool(name)
        catalogue = {"libero-suites": "libero", "gr1-embodiments": "gr1", "metaworld": "metaworld"}[name]
        for perturbed in (False, True):
            assert not texts & {it.instruction for it in load_task_set(catalogue, pool, perturbed=perturbed)}


def test_rephrasing_split_is_disjoint_covers_every_task_and_keeps_originals():
    pool = load_pool("libero-suites")
    items = load_task_set("libero", pool, perturbed=True)
    dev, test = split_items(items, "dev"), split_items(items, "test")
    assert len(dev) + len(test) == len(items) and not set(dev) & set(test)
    assert abs(len(dev) - len(test)) <= 1
    assert {it.task for it in dev} == {it.task for it in test} == {it.task for it in items}
    orig = load_task_set("libero", pool)
    assert split_items(orig, "dev") == split_items(orig, "test") == orig


def test_describe_writes_each_experts_shape_and_slot_words():
    from moira.experts import ExpertPool
    from moira.routers.describe import describe_expert, describe_pool

    data = {"name": "p", "experts": [
        {"id": "obj", "name": "o", "descriptions": {"simple": "s", "abstract": "a"},
         "examples": [f"pick up the {x} and place it in the basket" for x in ("milk", "butter", "ketchup")]},
        {"id": "gen", "name": "g", "descriptions": {"simple": "s", "abstract": "a"}}]}
    pool = ExpertPool.from_dict(data)
    assert describe_expert(pool, "obj") == "pick up the … and place it in the basket (with: milk, butter, ketchup)"
    assert list(describe_pool(pool)) == ["obj"]
    with pytest.raises(Exception, match="no example instructions"):
        describe_expert(pool, "gen")
