"""``load_task_set``: the one entry point from a name or a path to the rows routing evaluation scores.

Usage::

    from moira.experts import load_pool
    from moira.tasks import load_task_set

    pool = load_pool("libero-spatial-goal")
    items = load_task_set("libero", pool)                    # Task.language strings
    items = load_task_set("libero", pool, perturbed=True)    # the hand-written rephrasings
    items = load_task_set("libero", pool, language="bddl")   # the .bddl ``(:language ...)`` strings
    items = load_task_set("my_tasks.jsonl", pool)            # {"instruction", "expert", "task"?} rows
    items = load_task_set("data/gr1_arms_only.CanSort", pool)  # a LeRobot dataset folder
"""

from __future__ import annotations

from pathlib import Path

from moira.errors import InputError, TaskSetError, UnknownNameError
from moira.experts import ExpertPool
from moira.tasks.catalog import CATALOGS, TaskItem, catalog, catalog_names
from moira.tasks.files import load_jsonl_tasks, load_lerobot_task_set

__all__ = ["LANGUAGES", "POOL_TASK_SET", "default_task_set", "load_task_set", "pool_task_set", "task_set_names"]

#: The language variants ``load_task_set`` understands.
LANGUAGES: tuple[str, ...] = ("task", "bddl")
#: The task set a pool carries itself: its examples with a task, and their ``rephrasings``.
POOL_TASK_SET = "pool"


def task_set_names() -> list[str]:
    """Names ``load_task_set`` accepts besides a file or dataset path (the catalogue names, and "pool")."""
    return [*catalog_names(), POOL_TASK_SET]


def pool_task_set(pool: ExpertPool, perturbed: bool = False) -> list[TaskItem]:
    """The pool's own task set: one row per example with a task (its owner the ground truth), or with
    ``perturbed`` one per rephrasing of such an example, in manifest order.

    Raises:
        TaskSetError: no example has a task, or (``perturbed``) none has rephrasings.
    """
    items = [TaskItem(text, e.id, x.task, "perturbed" if perturbed else "original")
             for e in pool for x in e.examples if x.task is not None
             for text in (x.rephrasings if perturbed else [x.instruction])]
    if not items:
        what = "rephrasings under its examples" if perturbed else "examples with a task"
        raise TaskSetError(f"pool {pool.name!r} has no {what} to make its own task set from: add them to its manifest "
                           "(docs/pools.md), or pass --tasks with a .jsonl task file")
    return items


def _fitting_catalogues(pool: ExpertPool) -> list[str]:
    """Catalogues holding any of the pool's tasks, the one holding most first."""
    owned = set(pool.task_owner)
    counts = {}
    for name in catalog_names():
        try:
            n = sum(t.id in owned for t in catalog(name))
        except Exception:  # e.g. the package behind a catalogue is not installed
            continue
        if n:
            counts[name] = n
    return sorted(counts, key=lambda name: -counts[name])


def default_task_set(pool: ExpertPool) -> str:
    """The catalogue that holds most of the pool's tasks; for a pool no catalogue knows, ``"pool"``
    (its own examples and rephrasings) when it has examples with a task."""
    fits = _fitting_catalogues(pool)
    if fits:
        return fits[0]
    if any(x.task is not None for e in pool for x in e.examples):
        return POOL_TASK_SET
    raise TaskSetError(
        f"no built-in catalogue has tasks of pool {pool.name!r}, and none of its examples has a task; "
        "pass --tasks with a .jsonl task file, or give its examples their tasks (docs/pools.md)"
    )


def load_task_set(
    name_or_path: str | Path,
    pool: ExpertPool,
    perturbed: bool = False,
    language: str = "task",
    task_id: str | None = None,
) -> list[TaskItem]:
    """The rows to route, each with its ground-truth expert in ``pool``.

    Args:
        name_or_path: a catalogue name (``libero``, ``gr1``, ...); ``"pool"``, the pool's own
            examples and rephrasings (``pool_task_set``); a ``.jsonl`` / ``.json`` task file; or a
            LeRobot dataset folder (with ``meta/tasks.jsonl`` or ``meta/tasks.parquet``).
        pool: the experts; a catalogue contributes every task the pool owns (trained and held out).
        perturbed: one row per hand-written rephrasing instead of the original instruction.
        language: ``task`` (the benchmark's instruction, default) or ``bddl`` (LIBERO's
            ``(:language ...)`` strings; where that line differs from ``Task.language`` only in
            case or a final full stop, the task's instruction is sent).
        task_id: for a LeRobot dataset, the task id when the folder name does not carry it.

    Raises:
        UnknownNameError: neither a catalogue nor an existing path.
        TaskSetError: the catalogue has no task of the pool (the message names the fitting one),
            or the file / dataset is malformed.
        InputError: a bad option combination.
    """
    if language not in LANGUAGES:
        raise InputError(f"language must be one of {list(LANGUAGES)}, got {language!r}")
    if perturbed and language != "task":
        raise InputError("perturbed rephrasings exist for the task instructions only; drop language='bddl'")
    path = Path(name_or_path)
    key = str(name_or_path)
    if key == POOL_TASK_SET:
        if language != "task":
            raise InputError("language='bddl' applies to the LIBERO catalogue only, not to a pool's own task set")
        return pool_task_set(pool, perturbed)
    if key not in CATALOGS:
        if path.suffix in {".jsonl", ".json"}:
            if perturbed or language != "task":
                raise InputError(f"{path}: --perturbed and language='bddl' apply to catalogues, not to task files")
            return load_jsonl_tasks(path, pool)
        if path.is_dir():
            if language != "task":
                raise InputError(f"{path}: language='bddl' applies to the LIBERO catalogue only")
            return load_lerobot_task_set(path, pool, task_id, perturbed)
        if path.exists():
            raise TaskSetError(f"{path}: a task set must be a .jsonl/.json file or a LeRobot dataset folder")
        raise UnknownNameError("task set", key, task_set_names())
    tasks = catalog(key)
    owned = [t for t in tasks if t.id in pool.task_owner]
    if not owned:
        fits = [n for n in _fitting_catalogues(pool) if n != key]
        hint = f" Use --tasks {fits[0]}." if fits else " No registered catalogue holds the pool's tasks."
        raise TaskSetError(f"catalogue {key!r} has no task of pool {pool.name!r}.{hint}")
    if language == "bddl" and key != "libero":
        raise InputError(f"language='bddl' applies to the LIBERO catalogue only, not {key!r}")
    items: list[TaskItem] = []
    for t in owned:
        expert = pool.expert_for_task(t.id)
        if perturbed:
            if not t.perturbed:
                raise TaskSetError(
                    f"catalogue {key!r}: task {t.id!r} of pool {pool.name!r} has no rephrasings; "
                    "the perturbed set needs them for every task of the pool"
                )
            items.extend(TaskItem(text, expert, t.id, "perturbed") for text in t.perturbed)
        elif language == "bddl":
            items.append(TaskItem(t.alt_instructions[0] if t.alt_instructions else t.instruction, expert, t.id, "bddl"))
        else:
            items.append(TaskItem(t.instruction, expert, t.id, "original"))
    return items
