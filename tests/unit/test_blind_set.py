"""The blind development set (issue 22): its loader, and the dev / test rule, pinned.

The halves were fixed (``moira.tasks.splits.blind_parts``) before any routing result on the set was
read; defaults are chosen on the dev half and reported on the test half. If the pin below fails,
the rule or the packaged copy of the set changed: the reported test figures no longer describe rows
no choice was made on.
"""

import collections
import hashlib

import pytest

from moira.errors import InputError, TaskSetError
from moira.experts import ExpertPool, load_pool
from moira.tasks import load_task_set, task_set_names
from moira.tasks.blind import BLIND_SET
from moira.tasks.splits import blind_parts, load_out_of_scope, split_items

# Test half of the whole set: rows, and digest of "task<TAB>style<TAB>instruction" lines in file order.
PINNED_TEST = (468, "5700317588648d6a")


def test_rule_alternates_within_each_style_of_a_task_and_across_tasks():
    rows = [("a", "plain"), ("a", "plain"), ("a", "terse"), ("a", "noisy"), ("a", "noisy"),
            ("b", "plain"), ("b", "plain"), ("b", "terse"), ("a", "verbose")]
    # task a is j=0: k+0; task b is j=1: k+1; verbose rows one more (a's comes late but is still
    # task 0's first verbose row), so a task's terse and verbose rows fall in different halves
    assert blind_parts(rows) == ["dev", "test", "dev", "dev", "test", "test", "dev", "test", "test"]


def _all_rows():
    # metaworld + libero-suites + gr1 own every task of the set between them
    return [it for p in ("libero-suites", "gr1-embodiments", "metaworld") for it in load_task_set(BLIND_SET, load_pool(p))]


def test_halves_hold_every_task_and_style_and_half_the_rows():
    rows = _all_rows()
    assert len(rows) == 936 and len({it.task for it in rows}) == 117
    dev, test = split_items(rows, "dev"), split_items(rows, "test")
    assert len(dev) == len(test) == 468
    for half in (dev, test):
        assert {it.task for it in half} >= {it.task for it in rows if it.style == "plain"}
        by_style = collections.Counter(it.style for it in half)
        assert by_style["plain"] == by_style["spoken"] == by_style["noisy"] == 117
        assert by_style["terse"] + by_style["verbose"] == 117
    for task in {it.task for it in rows}:  # four rows of every task in each half
        assert sum(it.task == task for it in dev) == sum(it.task == task for it in test) == 4
    assert split_items(rows, "all") == rows


def test_the_test_half_is_pinned():
    test = [it for it in split_items(_all_rows(), "test")]
    text = "\n".join(f"{it.task}\t{it.style}\t{it.instruction}" for it in test)
    assert (len(test), hashlib.sha256(text.encode()).hexdigest()[:16]) == PINNED_TEST


def test_halves_do_not_depend_on_the_pool():
    sg = {(it.task, it.instruction): it.part for it in load_task_set(BLIND_SET, load_pool("libero-spatial-goal"))}
    suites = {(it.task, it.instruction): it.part for it in load_task_set(BLIND_SET, load_pool("libero-suites"))}
    assert sg and all(suites[k] == v for k, v in sg.items())


def test_rows_carry_expert_style_and_variant():
    pool = load_pool("metaworld")
    rows = load_task_set(BLIND_SET, pool)
    assert len(rows) == 400 and {it.variant for it in rows} == {"blind"}
    assert all(it.expert == pool.expert_for_task(it.task) for it in rows)
    assert {it.style for it in rows} == {"plain", "spoken", "noisy", "terse", "verbose"}


def test_out_of_scope_rows_by_kind_and_half():
    rows = load_out_of_scope(BLIND_SET)
    assert collections.Counter(r.kind for r in rows) == {"chore": 35, "non_robot": 30, "near_miss": 35}
    dev, test = load_out_of_scope(BLIND_SET, "dev"), load_out_of_scope(BLIND_SET, "test")
    assert len(dev) + len(test) == 100 and not {r.instruction for r in dev} & {r.instruction for r in test}


def test_errors_name_the_problem():
    assert BLIND_SET in task_set_names()
    toy = ExpertPool.from_dict({"name": "toy", "experts": [
        {"id": "a", "name": "a", "descriptions": {"simple": "does a", "abstract": "a"}, "tasks": ["sweep"]}]})
    with pytest.raises(TaskSetError, match="has no task of pool 'toy'"):
        load_task_set(BLIND_SET, toy)
    with pytest.raises(InputError, match="drop --perturbed"):
        load_task_set(BLIND_SET, load_pool("metaworld"), perturbed=True)


def test_a_malformed_row_names_the_file_the_line_the_field_and_the_value(tmp_path, monkeypatch):
    import moira.tasks.blind as blind

    (tmp_path / "rephrasings.jsonl").write_text(
        '{"catalogue": "metaworld", "task": "reach-v3", "style": "plain", "instruction": "reach the goal"}\n'
        '{"catalogue": "metaworld", "task": "reach-v3", "style": "shouted", "instruction": "REACH"}\n')
    monkeypatch.setattr(blind, "BLIND_DATA", tmp_path)
    with pytest.raises(TaskSetError, match=r"rephrasings.jsonl:2: style: .*\(got 'shouted'\)"):
        load_task_set(BLIND_SET, load_pool("metaworld"))
