"""Task catalogues and task sets: which instructions to route, and which expert should get each.

A **catalogue** lists one benchmark's tasks (:class:`TaskInfo`): its id, the instruction evaluations
send, other known strings of it, and hand-written meaning-preserving rephrasings. A **task set** is
what routing evaluation consumes: rows (:class:`TaskItem`) of instruction + ground-truth expert, built
from a catalogue and a pool, from a JSON Lines file, or from a LeRobot dataset's ``meta/tasks.*``.

Usage::

    from moira.experts import load_pool
    from moira.benchmarks.tasksets import load_task_set

    pool = load_pool("libero-spatial-goal")
    items = load_task_set("libero", pool)                    # Task.language strings
    items = load_task_set("libero", pool, perturbed=True)    # the hand-written rephrasings
    items = load_task_set("libero", pool, language="bddl")   # the .bddl ``(:language ...)`` strings
    items = load_task_set("my_tasks.jsonl", pool)            # {"instruction", "expert", "task"?} rows
    items = load_task_set("data/gr1_arms_only.CanSort", pool)  # a LeRobot dataset folder

Built-in catalogues: ``libero`` (the 130 ``.bddl`` files of the ``libero`` package) and ``gr1``
(package data). Other modules add theirs with :func:`register_catalog`.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from moira.errors import InputError, TaskSetError, UnknownNameError
from moira.experts import ExpertPool
from moira.types import NonBlankStr

__all__ = [
    "LIBERO_SUITES",
    "TaskInfo",
    "TaskItem",
    "catalog",
    "catalog_names",
    "gr1_catalog",
    "libero_catalog",
    "load_jsonl_tasks",
    "load_lerobot_tasks",
    "load_task_set",
    "register_catalog",
    "task_set_names",
]

#: The LIBERO suites, in the benchmark's own order. Other folders under ``bddl_files`` are ignored.
LIBERO_SUITES: tuple[str, ...] = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
#: Suites whose every task must ship hand-written rephrasings (libero_90 needs none).
LIBERO_PERTURBED_SUITES: tuple[str, ...] = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
#: The language variants ``load_task_set`` understands.
LANGUAGES: tuple[str, ...] = ("task", "bddl")

_DATA = resources.files("moira.benchmarks") / "data"


@dataclass(frozen=True)
class TaskInfo:
    """One benchmark task of a catalogue."""

    # The task id: a LIBERO .bddl file stem, a GR1 dataset task name (CanSort), a Meta-World env name.
    id: str
    # The family the task belongs to (libero_spatial, libero_object, libero_goal, libero_10,
    # libero_90, gr1, ...): a catalogue can span several suites.
    suite: str
    # The instruction evaluations send. For LIBERO this is ``Task.language``, which the benchmark
    # derives from the file name, not from the file's ``(:language ...)`` line.
    instruction: str
    # Other known strings of the same task (LIBERO: the ``(:language ...)`` line where it differs).
    alt_instructions: tuple[str, ...] = ()
    # Hand-written meaning-preserving rephrasings (the perturbed task set); may be empty for
    # tasks outside the evaluated suites (libero_90).
    perturbed: tuple[str, ...] = ()
    # The robot body the task is recorded with, where the benchmark has several (GR1).
    embodiment: str | None = None
    # Where ``instruction`` comes from, said honestly ("libero Task.language", "template ... (unconfirmed)").
    instruction_source: str = ""


@dataclass(frozen=True)
class TaskItem:
    """One row to route: an instruction and the expert that should receive it."""

    # The text the router sees.
    instruction: str
    # The ground-truth expert id.
    expert: str
    # The task id the instruction belongs to (``--leave-one-out`` hides this task's examples).
    task: str | None
    # Which string of the task this is: "original", "perturbed" or "bddl" (files: "original").
    variant: str = "original"


# -- the catalogue registry ----------------------------------------------------------------------
_LOADERS: dict[str, Callable[[], list[TaskInfo]]] = {}
_CACHE: dict[str, list[TaskInfo]] = {}
# Modules that register a catalogue when imported; imported on first lookup so that a caller can
# name "metaworld" without importing its module first. A missing module is skipped.
_CATALOG_MODULES: tuple[str, ...] = ("moira.benchmarks.metaworld_tasks",)
_modules_imported = False


def _import_catalog_modules() -> None:
    global _modules_imported
    if _modules_imported:
        return
    _modules_imported = True
    import importlib

    for module in _CATALOG_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as err:
            if err.name != module:  # the module exists but one of its imports is missing
                raise


def register_catalog(name: str, loader: Callable[[], list[TaskInfo]]) -> None:
    """Make a catalogue available by name; ``loader`` runs once, on first use.

    Registering a name again replaces the loader (and drops its cached tasks), so a module can be
    re-imported safely.
    """
    if not name or not name.strip():
        raise InputError("a catalogue name must not be empty")
    _LOADERS[name] = loader
    _CACHE.pop(name, None)


def catalog_names() -> list[str]:
    """The registered catalogue names, in registration order ("libero", "gr1", "metaworld", ...)."""
    _import_catalog_modules()
    return list(_LOADERS)


def catalog(name: str) -> list[TaskInfo]:
    """The tasks of a registered catalogue (loaded once, then cached).

    Raises:
        UnknownNameError: no catalogue of that name is registered.
    """
    _import_catalog_modules()
    if name not in _LOADERS:
        raise UnknownNameError("task catalogue", name, _LOADERS)
    if name not in _CACHE:
        tasks = _LOADERS[name]()
        ids = [t.id for t in tasks]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise TaskSetError(f"catalogue {name!r} lists task ids more than once: {dup}")
        _CACHE[name] = tasks
    return list(_CACHE[name])


def task_set_names() -> list[str]:
    """Names ``load_task_set`` accepts besides a file or dataset path (the catalogue names)."""
    return catalog_names()


# -- LIBERO --------------------------------------------------------------------------------------
# LIBERO-100 file names carry a scene prefix ("KITCHEN_SCENE3_", "LIVING_ROOM_SCENE10_"); the
# benchmark's Task.language drops it. File names of the three small suites start lower-case and
# have none, which is how the benchmark tells them apart.
_SCENE_PREFIX = re.compile(r"^.*?SCENE\d+_")
_LANGUAGE_LINE = re.compile(r"\(:language\s+(.*?)\)\s*$", re.MULTILINE)


def libero_language_from_stem(stem: str) -> str:
    """``Task.language`` as LIBERO derives it from a ``.bddl`` file stem.

    The rule of ``libero.libero.benchmark``: a stem starting with an upper-case letter (LIBERO-100)
    loses everything up to and including ``SCENE<n>_``; then underscores become spaces.

    >>> libero_language_from_stem("KITCHEN_SCENE3_turn_on_the_stove")
    'turn on the stove'
    """
    if stem[:1].isupper():
        stem = _SCENE_PREFIX.sub("", stem, count=1)
    return " ".join(stem.split("_"))


def _same_text(a: str, b: str) -> bool:
    """Whether two instruction strings differ only in case, spacing or a final full stop."""

    def norm(s: str) -> str:
        return " ".join(s.lower().strip().rstrip(".").split())

    return norm(a) == norm(b)


def _read_yaml(path: Path | Any, what: str) -> Any:
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as err:
        raise TaskSetError(f"{path}: {what} is not valid YAML: {err}") from None


def _libero_perturbed() -> dict[str, tuple[str, ...]]:
    data = _read_yaml(_DATA / "libero_perturbed.yaml", "the LIBERO rephrasings file") or {}
    if not isinstance(data, dict):
        raise TaskSetError("libero_perturbed.yaml must map task ids to lists of rephrasings")
    out = {}
    for task, texts in data.items():
        if not isinstance(texts, list) or not all(isinstance(t, str) and t.strip() for t in texts):
            raise TaskSetError(f"libero_perturbed.yaml: task {task!r} must list non-empty strings, got {texts!r}")
        out[str(task)] = tuple(t.strip() for t in texts)
    return out


def libero_catalog(root: str | Path | None = None, perturbed: dict[str, tuple[str, ...]] | None = None) -> list[TaskInfo]:
    """Parse LIBERO's ``.bddl`` task files into a catalogue.

    Args:
        root: the ``bddl_files`` folder (one sub-folder per suite); default the ``libero``
            package's, from :func:`moira.assets.libero_bddl_root`.
        perturbed: task id → rephrasings; default the bundled ``libero_perturbed.yaml``.

    Returns:
        The tasks of the five suites (suite order, file names sorted within a suite).

    Raises:
        TaskSetError: a ``.bddl`` file has no ``(:language ...)`` line, or a rephrasing names a
            task that does not exist.
        MissingDependencyError: ``root`` is not given and the ``libero`` package is not installed.
    """
    if root is None:
        from moira.assets import libero_bddl_root

        root = libero_bddl_root()
    root = Path(root)
    if not root.is_dir():
        raise TaskSetError(f"{root}: no such LIBERO bddl folder")
    rephrased = _libero_perturbed() if perturbed is None else perturbed
    tasks: list[TaskInfo] = []
    for suite in LIBERO_SUITES:
        folder = root / suite
        if not folder.is_dir():
            continue
        for path in sorted(folder.glob("*.bddl")):
            text = path.read_text(encoding="utf-8", errors="replace")
            m = _LANGUAGE_LINE.search(text)
            if m is None:
                raise TaskSetError(f"{path}: no (:language ...) line in this LIBERO task file")
            bddl = " ".join(m.group(1).split())
            language = libero_language_from_stem(path.stem)
            tasks.append(
                TaskInfo(
                    id=path.stem,
                    suite=suite,
                    instruction=language,
                    alt_instructions=() if _same_text(bddl, language) else (bddl,),
                    perturbed=rephrased.get(path.stem, ()),
                    instruction_source="libero Task.language (derived from the .bddl file name)",
                )
            )
    known = {t.id for t in tasks}
    stray = sorted(set(rephrased) - known)
    if tasks and stray:
        raise TaskSetError(f"libero_perturbed.yaml names tasks that are not LIBERO tasks: {stray}")
    return tasks


# -- GR1 -----------------------------------------------------------------------------------------
class _GR1Row(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    id: str
    embodiment: str
    # MoIRA's split (train / held_out) or "other"; read by the pool tests, not by routing.
    split: str = "other"
    instruction: NonBlankStr
    instruction_source: str
    alt_instructions: list[str] = []
    perturbed: list[str]


def gr1_rows() -> list[dict[str, Any]]:
    """The raw rows of ``gr1_tasks.yaml`` (with the ``split`` field the catalogue does not carry)."""
    data = _read_yaml(_DATA / "gr1_tasks.yaml", "the GR1 task catalogue") or {}
    rows = data.get("tasks") if isinstance(data, dict) else None
    if not isinstance(rows, list):
        raise TaskSetError("gr1_tasks.yaml must have a 'tasks' list")
    out = []
    for k, row in enumerate(rows):
        try:
            out.append(_GR1Row.model_validate(row).model_dump())
        except ValidationError as err:
            raise TaskSetError(f"gr1_tasks.yaml: task #{k}: {err}") from None
    return out


def gr1_catalog() -> list[TaskInfo]:
    """The GR1 (GR00T N1 simulation data) tasks with embodiments and best-known instructions."""
    return [
        TaskInfo(
            id=r["id"],
            suite="gr1",
            instruction=r["instruction"],
            alt_instructions=tuple(r["alt_instructions"]),
            perturbed=tuple(r["perturbed"]),
            embodiment=r["embodiment"],
            instruction_source=r["instruction_source"],
        )
        for r in gr1_rows()
    ]


register_catalog("libero", libero_catalog)
register_catalog("gr1", gr1_catalog)


# -- JSON Lines task files -----------------------------------------------------------------------
class _TaskRow(BaseModel):
    """One row of a user's task file."""

    model_config = ConfigDict(extra="ignore")

    instruction: NonBlankStr
    expert: NonBlankStr
    task: str | None = None


def _row_error(path: Path, line: int, err: ValidationError) -> TaskSetError:
    e = err.errors()[0]
    field = ".".join(str(p) for p in e["loc"]) or "(row)"
    if e["type"] == "missing":
        return TaskSetError(f"{path}:{line}: field {field!r} is missing (each row needs 'instruction' and 'expert')")
    return TaskSetError(f"{path}:{line}: field {field!r}: {e['msg']} (got {e.get('input')!r})")


def load_jsonl_tasks(path: str | Path, pool: ExpertPool) -> list[TaskItem]:
    """Read a user's task file: one JSON object per line, ``{"instruction", "expert", "task"?}``.

    Blank lines are skipped. A ``.json`` file holding one JSON array of such objects is accepted too.

    Raises:
        TaskSetError: the file is missing or empty, a line is not JSON, a field is missing or
            empty, or an expert is not in ``pool``; the message names the file, the line, the
            field and the value.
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
        for n, line in enumerate(text.splitlines(), start=1):
            if not line.strip():
                continue
            try:
                rows.append((n, json.loads(line)))
            except json.JSONDecodeError as err:
                shown = line.strip() if len(line.strip()) <= 60 else line.strip()[:57] + "..."
                raise TaskSetError(f"{path}:{n}: not valid JSON ({err.msg}): {shown}") from None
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
        items.append(TaskItem(row.instruction, row.expert, row.task, "original"))
    return items


# -- LeRobot datasets ----------------------------------------------------------------------------
def _lerobot_meta(dataset_dir: Path) -> Path | None:
    meta = dataset_dir / "meta"
    if (meta / "tasks.jsonl").is_file() or (meta / "tasks.parquet").is_file():
        return meta
    return None


def _is_lerobot_dataset(path: Path) -> bool:
    return path.is_dir() and _lerobot_meta(path) is not None


def _resolve_dataset(dataset_dir: Path, task_id: str | None) -> Path:
    """The dataset folder itself, or, in a folder of GR00T-named datasets, the one for ``task_id``."""
    if _is_lerobot_dataset(dataset_dir):
        return dataset_dir
    if task_id is not None and dataset_dir.is_dir():
        hits = sorted(p for p in dataset_dir.iterdir() if _is_lerobot_dataset(p) and _task_from_folder(p) == task_id)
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
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as err:
            raise TaskSetError(f"{path}:{n}: not valid JSON ({err.msg})") from None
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


def load_lerobot_tasks(dataset_dir: str | Path, task_id: str | None = None) -> list[tuple[int, str]]:
    """The ``(task_index, task)`` pairs of a LeRobot dataset, sorted by ``task_index``.

    Reads ``meta/tasks.jsonl`` (format v2.1, GR00T's datasets) or ``meta/tasks.parquet`` (v3.0).

    Args:
        dataset_dir: the dataset folder, or a folder of GR00T-named datasets
            (``gr1_arms_only.CanSort``, ...) when ``task_id`` picks one of them.
        task_id: with a folder of datasets, the task whose dataset to read (``CanSort``).

    Raises:
        TaskSetError: no tasks file, a malformed one, or no tasks in it.
    """
    dataset = _resolve_dataset(Path(dataset_dir), task_id)
    meta = dataset / "meta"
    path = meta / "tasks.jsonl"
    pairs = _tasks_from_jsonl(path) if path.is_file() else _tasks_from_parquet(meta / "tasks.parquet")
    if not pairs:
        raise TaskSetError(f"{path if path.is_file() else meta / 'tasks.parquet'}: the dataset lists no tasks")
    return sorted(pairs)


def _load_lerobot_task_set(dataset_dir: Path, pool: ExpertPool, task_id: str | None, perturbed: bool) -> list[TaskItem]:
    dataset = _resolve_dataset(dataset_dir, task_id)
    task = task_id or _task_from_folder(dataset)
    if task not in pool.task_owner:
        raise TaskSetError(
            f"{dataset}: task {task!r} (from the folder name) is not a task of pool {pool.name!r} "
            f"(tasks: {', '.join(sorted(pool.task_owner)) or '(none)'}); pass task_id to name it"
        )
    expert = pool.expert_for_task(task)
    if perturbed:
        info = _find_catalogued(task)
        if info is None or not info.perturbed:
            raise InputError(f"{dataset}: no rephrasings exist for task {task!r}; drop --perturbed for a dataset")
        return [TaskItem(t, expert, task, "perturbed") for t in info.perturbed]
    return [TaskItem(text, expert, task, "original") for _, text in load_lerobot_tasks(dataset)]


def _find_catalogued(task: str) -> TaskInfo | None:
    for name in catalog_names():
        try:
            tasks = catalog(name)
        except Exception:  # a catalogue whose package is missing cannot hold the task
            continue
        for t in tasks:
            if t.id == task:
                return t
    return None


# -- the one entry point -------------------------------------------------------------------------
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
    """The catalogue that holds the pool's tasks (the pool's own task set)."""
    fits = _fitting_catalogues(pool)
    if not fits:
        raise TaskSetError(
            f"no built-in catalogue has tasks of pool {pool.name!r}; pass --tasks with a .jsonl task file"
        )
    return fits[0]


def load_task_set(
    name_or_path: str | Path,
    pool: ExpertPool,
    perturbed: bool = False,
    language: str = "task",
    task_id: str | None = None,
) -> list[TaskItem]:
    """The rows to route, each with its ground-truth expert in ``pool``.

    Args:
        name_or_path: a catalogue name (``libero``, ``gr1``, ...); a ``.jsonl`` / ``.json`` task
            file; or a LeRobot dataset folder (with ``meta/tasks.jsonl`` or ``meta/tasks.parquet``).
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
    _import_catalog_modules()
    if key not in _LOADERS:
        if path.suffix in {".jsonl", ".json"}:
            if perturbed or language != "task":
                raise InputError(f"{path}: --perturbed and language='bddl' apply to catalogues, not to task files")
            return load_jsonl_tasks(path, pool)
        if path.is_dir():
            if language != "task":
                raise InputError(f"{path}: language='bddl' applies to the LIBERO catalogue only")
            return _load_lerobot_task_set(path, pool, task_id, perturbed)
        if path.exists():
            raise TaskSetError(f"{path}: a task set must be a .jsonl/.json file or a LeRobot dataset folder")
        raise UnknownNameError("task set", key, catalog_names())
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
