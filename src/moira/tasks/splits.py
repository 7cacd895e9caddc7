"""The dev / test split of everything a router may be tuned on, and the out-of-scope sets.

Descriptions, abstention thresholds and router options are tuned on the **dev** half; tables report
the **test** half (and the whole set, for comparison with older figures). The rule is positional
and needs no stored list, so a rephrasing or task *appended* at the end keeps every old assignment
(one inserted mid-catalogue moves every later one: ``tests/unit/test_split_pinned.py`` pins the
built-in test halves):

- rephrasings (``variant == "perturbed"``): the i-th rephrasing of the j-th task (catalogue order)
  is dev when ``i + j`` is even, test otherwise, so tasks with three rephrasings alternate 2/1 and
  1/2 and each half holds about half of every expert's rephrasings;
- out-of-scope rows: within each kind, even positions are dev, odd positions test;
- original instructions belong to both halves (they are the benchmark's strings, never tuned on
  beyond what the experts' examples already are);
- the **blind development set** (``moira.tasks.blind``, issue 22; rows carry ``part``, set by
  ``blind_parts`` over the whole file before any pool filters it): number the tasks 0, 1, 2, ... in
  order of first appearance in ``rephrasings.jsonl``; the k-th row (file order, from 0) of style s
  of task j is dev when ``k + j + v`` is even (``v`` = 1 for the verbose style, else 0), test
  otherwise. Each task's two plain, two spoken and two noisy rows fall one in each half, and its
  single terse and verbose rows one in each (terse in the dev half for even j), so every task has
  four rows in each half, each half holds 468 of the 936 rows, and every style of every task but
  terse and verbose is in both. The set's out-of-scope rows follow the out-of-scope rule above
  (within each kind, even positions dev). This rule was fixed and committed before any routing
  result on the set was read.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from moira.errors import InputError, TaskSetError
from moira.tasks.catalog import DATA, TaskInfo, TaskItem, read_data_yaml
from moira.tasks.files import read_jsonl

__all__ = ["PARTS", "OutOfScopeItem", "blind_parts", "load_out_of_scope", "rephrasings_by_task", "split_items"]

#: The halves ``split_items`` and ``load_out_of_scope`` understand (``all``: no split).
PARTS: tuple[str, ...] = ("dev", "test", "all")


def _check(part: str) -> None:
    if part not in PARTS:
        raise InputError(f"split must be one of {list(PARTS)}, got {part!r}")


def split_items(items: Sequence[TaskItem], part: str) -> list[TaskItem]:
    """The rows of ``items`` in half ``part`` (``dev``, ``test`` or ``all``), order kept."""
    _check(part)
    if part == "all":
        return list(items)
    task_pos: dict[str | None, int] = {}
    seen: dict[str | None, int] = {}
    out = []
    for it in items:
        if it.part is not None:  # the task set fixed the row's half (the blind set)
            if it.part == part:
                out.append(it)
            continue
        if it.variant != "perturbed":
            out.append(it)
            continue
        j = task_pos.setdefault(it.task, len(task_pos))
        i = seen.get(it.task, 0)
        seen[it.task] = i + 1
        if ((i + j) % 2 == 0) == (part == "dev"):
            out.append(it)
    return out


def rephrasings_by_task(tasks: Sequence[TaskInfo], part: str) -> dict[str, tuple[str, ...]]:
    """Task id → its rephrasings in half ``part``, by the rule above over ``tasks`` in the order given.

    Pass the whole catalogue in catalogue order (``metaworld_tasks()``), not a subset: the rule is
    positional, and a subset would renumber the tasks. Over a pool that owns every task of the
    catalogue this is what ``split_items(load_task_set(..., perturbed=True), part)`` gives.
    """
    _check(part)
    items = [TaskItem(text, t.suite, t.id, "perturbed") for t in tasks for text in t.perturbed]
    out: dict[str, list[str]] = {t.id: [] for t in tasks}
    for it in split_items(items, part):
        out[str(it.task)].append(it.instruction)
    return {k: tuple(v) for k, v in out.items()}


def blind_parts(rows: Sequence[tuple[str, str]]) -> list[str]:
    """The half ("dev" / "test") of each row of the blind set, from its ``(task, style)`` pairs in
    file order: the k-th row of style s of the j-th task (tasks numbered by first appearance) is dev
    when ``k + j + v`` is even, ``v`` = 1 for "verbose" (the rule in this module's docstring)."""
    task_pos: dict[str, int] = {}
    seen: dict[tuple[str, str], int] = {}
    out = []
    for task, style in rows:
        j = task_pos.setdefault(task, len(task_pos))
        k = seen.get((task, style), 0)
        seen[(task, style)] = k + 1
        out.append("dev" if (k + j + (style == "verbose")) % 2 == 0 else "test")
    return out


@dataclass(frozen=True)
class OutOfScopeItem:
    """One request no expert should take."""

    instruction: str
    # chore | request | near-miss (built-in set), or whatever the file says.
    kind: str = "unknown"
    # dev or test (the split rule above).
    part: str = "test"


BUILTIN_OOD = "out-of-scope"


def load_out_of_scope(source: str | Path = BUILTIN_OOD, part: str = "all") -> list[OutOfScopeItem]:
    """Out-of-scope rows from the built-in set (``"out-of-scope"``), the blind development set's
    (``"routing-dev"``: kinds chore, non_robot, near_miss) or a file.

    A file is YAML (``kind: [instruction, ...]``, like the built-in set), JSON Lines
    (``{"instruction": ..., "kind"?: ...}`` per line; an ``expert`` field must be absent or null) or
    plain text (one instruction per line). The split rule applies within each kind.
    """
    _check(part)
    from moira.tasks.blind import BLIND_DATA, BLIND_SET

    if str(source) == BLIND_SET:
        source = Path(str(BLIND_DATA / "out_of_scope.jsonl"))
    if str(source) == BUILTIN_OOD:
        data = read_data_yaml(DATA / "out_of_scope.yaml", "the out-of-scope set")
        rows = [(str(k), str(x)) for k, v in data.items() for x in v]
    else:
        path = Path(source)
        if not path.is_file():
            raise TaskSetError(f"{path}: no such out-of-scope file (YAML kind → list, .jsonl rows or .txt lines)")
        if path.suffix in (".yaml", ".yml"):
            data = read_data_yaml(path, "an out-of-scope set")
            if not isinstance(data, dict) or not all(isinstance(v, list) for v in data.values()):
                raise TaskSetError(f"{path}: an out-of-scope YAML file maps each kind to a list of instructions")
            rows = [(str(k), str(x)) for k, v in data.items() for x in v]
        elif path.suffix == ".jsonl":
            rows = []
            for n, obj in read_jsonl(path):
                if not isinstance(obj, dict) or not isinstance(obj.get("instruction"), str):
                    raise TaskSetError(f"{path}:{n}: each row needs an 'instruction' string")
                if obj.get("expert") is not None:
                    raise TaskSetError(f"{path}:{n}: an out-of-scope row names no expert (got {obj['expert']!r})")
                rows.append((str(obj.get("kind", "unknown")), obj["instruction"]))
        else:
            rows = [("unknown", x) for x in path.read_text(encoding="utf-8").splitlines()]
    out, pos = [], {}
    for kind, text in rows:
        text = " ".join(text.split())
        if not text:
            continue
        i = pos.get(kind, 0)
        pos[kind] = i + 1
        out.append(OutOfScopeItem(text, kind, "dev" if i % 2 == 0 else "test"))
    if not out:
        raise TaskSetError(f"{source}: the out-of-scope set is empty")
    return out if part == "all" else [x for x in out if x.part == part]
