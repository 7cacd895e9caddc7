"""The blind development set (issue 22): instructions for every LIBERO-suite, GR1 and Meta-World task
in five styles, written from the task list alone by someone who never ran a router.

Usage::

    from moira.tasks import load_task_set
    from moira.tasks.splits import load_out_of_scope, split_items

    items = split_items(load_task_set("routing-dev", pool), "dev")   # the half defaults are chosen on
    ood = load_out_of_scope("routing-dev", "dev")                    # its 100 out-of-scope requests, by kind

Each row is a ``TaskItem`` with ``variant="blind"``, its ``style`` (plain, spoken, noisy, terse,
verbose) and its fixed ``part`` (``moira.tasks.splits.blind_parts``: the halves are computed over
the whole file, so they do not depend on which pool reads it). The files are a byte-for-byte copy of
the workspace's ``shared/data/routing-dev/`` (``data/routing_dev/README.md``: provenance, sha256).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, ValidationError

from moira.errors import TaskSetError
from moira.experts import ExpertPool
from moira.tasks.catalog import DATA, TaskItem
from moira.tasks.files import read_jsonl
from moira.types import NonBlankStr

__all__ = ["BLIND_DATA", "BLIND_SET", "load_blind_set"]

#: The name ``load_task_set`` and ``load_out_of_scope`` know the set by.
BLIND_SET = "routing-dev"
#: Its package folder (``rephrasings.jsonl``, ``out_of_scope.jsonl``).
BLIND_DATA = DATA / "routing_dev"


class _BlindRow(BaseModel):
    """One row of ``rephrasings.jsonl``."""

    model_config = ConfigDict(extra="forbid")

    catalogue: Literal["libero", "gr1", "metaworld"]
    task: NonBlankStr
    suite: str | None = None
    style: Literal["plain", "spoken", "noisy", "terse", "verbose"]
    instruction: NonBlankStr


def _rows() -> list[_BlindRow]:
    path = BLIND_DATA / "rephrasings.jsonl"
    out = []
    for n, raw in read_jsonl(path):
        try:
            out.append(_BlindRow.model_validate(raw))
        except ValidationError as err:
            e = err.errors()[0]
            raise TaskSetError(f"{path}:{n}: {'.'.join(str(p) for p in e['loc'])}: {e['msg']} "
                               f"(got {e.get('input')!r})") from None
    return out


def load_blind_set(pool: ExpertPool) -> list[TaskItem]:
    """The blind set's rows for the tasks ``pool`` owns (trained or held out), file order kept.

    Raises:
        TaskSetError: the pool owns none of the set's tasks (a pool of other benchmarks).
    """
    from moira.tasks.splits import blind_parts

    rows = _rows()
    parts = blind_parts([(r.task, r.style) for r in rows])
    items = [TaskItem(" ".join(r.instruction.split()), pool.expert_for_task(r.task), r.task, "blind", style=r.style,
                      part=part)
             for r, part in zip(rows, parts, strict=True) if r.task in pool.task_owner]
    if not items:
        raise TaskSetError(f"the blind set {BLIND_SET!r} has no task of pool {pool.name!r} (it covers the LIBERO "
                           "suites, GR1 and Meta-World); pass --tasks with a task file")
    return items
