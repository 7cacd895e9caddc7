"""Task sets from files: a user's JSON Lines file, and a LeRobot dataset's ``meta/tasks.*``.

``read_lerobot_tasks`` is the one reader of a LeRobot task table (v2.1 ``meta/tasks.jsonl``, v3.0
``meta/tasks.parquet``); ``moira.data.lerobot`` uses it too.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from moira.errors import InputError, TaskSetError
from moira.experts import ExpertPool
from moira.tasks.catalog import STYLES, TaskItem, find_task
from moira.types import NonBlankStr

__all__ = ["is_lerobot_dataset", "load_jsonl_tasks", "load_lerobot_tasks", "load_lerobot_task_set", "read_jsonl", "read_lerobot_tasks"]


class _TaskRow(BaseModel):
    """One row of a user's task file."""

    model_config = ConfigDict(extra="ignore")

    instruction: NonBlankStr
    expert: NonBlankStr
    task: str | None = None
    # How the instruction is said (one of ``STYLES``); every row or none.
    style: str | None = None


def _row_error(path: Path, line: int, err: ValidationError) -> TaskSetError:
    e = err.errors()[0]
    field = ".".join(str(p) for p in e["loc"]) or "(row)"
    if e["type"] == "missing":
        return TaskSetError(f"{path}:{line}: field {field!r} is missing (each row needs 'instruction' and 'expert')")
    return TaskSetError(f"{path}:{line}: field {field!r}: {e['msg']} (got {e.get('input')!r})")


def read_jsonl(path: Path) -> list[tuple[int, Any]]:
    """The ``(line number, value)`` of every non-blank line of a JSON Lines file.

    Raises:
        TaskSetError: a line is not JSON; the message names the file, the line and shows it.
    """
    return _jsonl_rows(Path(path).read_text(encoding="utf-8"), path)


def _jsonl_rows(text: str, path: Path) -> list[tuple[int, Any]]:
    rows = []
    for n, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append((n, json.loads(line)))
        except json.JSONDecodeError as err:
            shown = line.strip() if len(line.strip()) <= 60 else line.strip()[:57] + "..."
            raise TaskSetError(f"{path}:{n}: not valid JSON ({err.msg}): {shown}") from None
    return rows


def load_jsonl_tasks(path: str | Path, pool: ExpertPool) -> list[TaskItem]:
    """Read a user's task file: one JSON object per line, ``{"instruction", "expert", "task"?, "style"?}``.

    Blank lines are skipped. A ``.json`` file holding one JSON array of such objects is accepted too.
    ``style`` (one of ``moira.tasks.STYLES``) lets routing evaluation report per style; a file gives
    it on every row or on none (a row without it in a styled file would fall out of every style's
    figures unseen).

    Raises:
        TaskSetError: the file is missing or empty, a line is not JSON, a field is missing or
            empty, an expert is not in ``pool``, a style is unknown, or only some rows have one;
            the message names the file, the line, the field and the value.
    """
    path = Path(path)
    if not path.is_file():
        raise TaskSetError(f"{path}: no such task file")
    text = path.read_text(encoding="utf-8")
    rows: list[tuple[int, Any]] = []
    stripped = text.lstrip()
    if path.suffix == ".json" and stripped.startswith("["):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise TaskSetError(f"{path}:{err.lineno}: not valid JSON: {err.msg}") from None
        rows = [(k + 1, r) for k, r in enumerate(data)]  # "line" = row number in the array
    else:
        rows = _jsonl_rows(text, path)  # the file is read once
    if not rows:
        raise TaskSetError(f"{path}: the task file has no rows")
    items = []
    for n, raw in rows:
        if not isinstance(raw, dict):
            raise TaskSetError(f"{path}:{n}: a row must be a JSON object, got {type(raw).__name__}: {raw!r}")
        try:
            row = _TaskRow.model_validate(raw)
        except ValidationError as err:
            raise _row_error(path, n, err) from None
        if row.expert not in pool:
            raise TaskSetError(
                f"{path}:{n}: field 'expert': {row.expert!r} is not an expert of pool {pool.name!r} "
                f"(experts: {', '.join(pool.ids)})"
            )
        if row.style is not None and row.style not in STYLES:
            raise TaskSetError(f"{path}:{n}: field 'style': {row.style!r} is not a style (styles: {', '.join(STYLES)})")
        items.append(TaskItem(row.instruction, row.expert, row.task, "original", style=row.style))
    styled = [it.style is not None for it in items]
    if any(styled) and not all(styled):
        first = next(n for (n, _), s in zip(rows, styled, strict=True) if not s)
        raise TaskSetError(f"{path}:{first}: field 'style' is missing, but other rows have one: give every row a "
                           f"style ({', '.join(STYLES)}) or none")
    return items

def _lerobot_meta(dataset_dir: Path) -> Path | None:
    meta = dataset_dir / "meta"
    if (meta / "tasks.jsonl").is_file() or (meta / "tasks.parquet").is_file():
        return meta
    return None


def is_lerobot_dataset(path: Path) -> bool:
    return path.is_dir() and _lerobot_meta(path) is not None


def _resolve_dataset(dataset_dir: Path, task_id: str | None) -> Path:
    """The dataset folder itself, or, in a folder of GR00T-named datasets, the one for ``task_id``."""
    if is_lerobot_dataset(dataset_dir):
        return dataset_dir
    if task_id is not None and dataset_dir.is_dir():
        hits = sorted(p for p in dataset_dir.iterdir() if is_lerobot_dataset(p) and _task_from_folder(p) == task_id)
        if len(hits) == 1:
            return hits[0]
        if len(hits) > 1:
            raise TaskSetError(
                f"{dataset_dir}: several datasets hold task {task_id!r}: {[h.name for h in hits]}; pass one folder"
            )
    raise TaskSetError(
        f"{dataset_dir}: not a LeRobot dataset (no meta/tasks.jsonl or meta/tasks.parquet)"
        + (f" and no dataset for task {task_id!r} inside it" if task_id else "")
    )


def _task_from_folder(dataset_dir: Path) -> str:
    # GR00T names datasets <embodiment>.<Task> (gr1_arms_only.CanSort); the task is after the last '.'.
    return dataset_dir.resolve().name.rsplit(".", 1)[-1]


def _tasks_from_jsonl(path: Path) -> list[tuple[int, str]]:
    out = []
    for n, row in read_jsonl(path):
        if not isinstance(row, dict) or "task" not in row or "task_index" not in row:
            raise TaskSetError(f"{path}:{n}: a row needs 'task_index' and 'task', got {row!r}")
        if not isinstance(row["task"], str) or not row["task"].strip():
            raise TaskSetError(f"{path}:{n}: field 'task' must be a non-empty string, got {row['task']!r}")
        try:
            out.append((int(row["task_index"]), row["task"].strip()))
        except (TypeError, ValueError):
            raise TaskSetError(f"{path}:{n}: field 'task_index' must be an integer, got {row['task_index']!r}") from None
    return out


def _tasks_from_parquet(path: Path) -> list[tuple[int, str]]:
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as err:  # pyarrow raises several types for a broken file
        raise TaskSetError(f"{path}: cannot read this parquet file: {err}") from None
    names = table.column_names
    if "task_index" not in names:
        raise TaskSetError(f"{path}: no 'task_index' column (columns: {names})")
    # LeRobot v3.0 writes a pandas frame whose index is the task string: it lands in a column named
    # after the index ("task") or, unnamed, "__index_level_0__"; the pandas metadata says which.
    task_col = "task" if "task" in names else None
    meta = table.schema.metadata or {}
    if task_col is None and b"pandas" in meta:
        index_cols = [c for c in json.loads(meta[b"pandas"]).get("index_columns", []) if isinstance(c, str)]
        task_col = next((c for c in index_cols if c in names), None)
    if task_col is None:
        raise TaskSetError(f"{path}: cannot find the task strings (no 'task' column or pandas index; columns: {names})")
    tasks = table.column(task_col).to_pylist()
    idx = table.column("task_index").to_pylist()
    out = []
    for k, (i, t) in enumerate(zip(idx, tasks, strict=True)):
        if not isinstance(t, str) or not t.strip():
            raise TaskSetError(f"{path}: row {k}: the task string must be non-empty, got {t!r}")
        out.append((int(i), t.strip()))
    return out


def read_lerobot_tasks(dataset: Path) -> list[tuple[int, str]]:
    """The ``(task_index, task)`` pairs of one LeRobot dataset folder, sorted by ``task_index``.

    Reads ``meta/tasks.jsonl`` (format v2.1, GR00T's datasets) or ``meta/tasks.parquet`` (v3.0).

    Raises:
        TaskSetError: no tasks file, a malformed one, or no tasks in it.
    """
    meta = Path(dataset) / "meta"
    path = meta / "tasks.jsonl"
    if not path.is_file() and not (meta / "tasks.parquet").is_file():
        raise TaskSetError(f"{dataset}: not a LeRobot dataset (no meta/tasks.jsonl or meta/tasks.parquet)")
    pairs = _tasks_from_jsonl(path) if path.is_file() else _tasks_from_parquet(meta / "tasks.parquet")
    if not pairs:
        raise TaskSetError(f"{path if path.is_file() else meta / 'tasks.parquet'}: the dataset lists no tasks")
    return sorted(pairs)


def load_lerobot_tasks(dataset_dir: str | Path, task_id: str | None = None) -> list[tuple[int, str]]:
    """The ``(task_index, task)`` pairs of a LeRobot dataset, sorted by ``task_index``.

    Args:
        dataset_dir: the dataset folder, or a folder of GR00T-named datasets
            (``gr1_arms_only.CanSort``, ...) when ``task_id`` picks one of them.
        task_id: with a folder of datasets, the task whose dataset to read (``CanSort``).

    Raises:
        TaskSetError: no tasks file, a malformed one, or no tasks in it.
    """
    return read_lerobot_tasks(_resolve_dataset(Path(dataset_dir), task_id))


def load_lerobot_task_set(dataset_dir: Path, pool: ExpertPool, task_id: str | None, perturbed: bool) -> list[TaskItem]:
    """Rows of a LeRobot dataset's tasks (or their catalogued rephrasings), routed to the owning expert."""
    dataset = _resolve_dataset(dataset_dir, task_id)
    task = task_id or _task_from_folder(dataset)
    if task not in pool.task_owner:
        raise TaskSetError(
            f"{dataset}: task {task!r} (from the folder name) is not a task of pool {pool.name!r} "
            f"(tasks: {', '.join(sorted(pool.task_owner)) or '(none)'}); pass task_id to name it"
        )
    expert = pool.expert_for_task(task)
    if perturbed:
        info = find_task(task)
        if info is None or not info.perturbed:
            raise InputError(f"{dataset}: no rephrasings exist for task {task!r}; drop --perturbed for a dataset")
        return [TaskItem(t, expert, task, "perturbed", style="plain") for t in info.perturbed]
    return [TaskItem(text, expert, task, "original", style="original") for _, text in load_lerobot_tasks(dataset)]
