"""Task catalogues: what a benchmark's tasks are, and the registry they are found by.

A **catalogue** lists one benchmark's tasks (:class:`TaskInfo`): its id, the instruction evaluations
send, other known strings of it, and hand-written meaning-preserving rephrasings. A **task set** is
what routing evaluation consumes: rows (:class:`TaskItem`) of instruction + ground-truth expert (see
``moira.tasks.registry.load_task_set``).

Built-in catalogues register themselves where they are defined: ``libero`` (``moira.tasks.libero``),
``gr1`` (``moira.tasks.gr1``) and ``metaworld`` (``moira.tasks.metaworld``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from moira.errors import TaskSetError
from moira.registry import Registry

__all__ = ["CATALOGS", "STYLES", "TaskInfo", "TaskItem", "catalog", "catalog_names", "find_task", "register_catalog", "unregister_catalog"]

#: The package data folder (catalogue YAML files).
DATA = resources.files("moira.tasks") / "data"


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


#: How an instruction is said (``TaskItem.style``, ``style`` in a task file): the benchmark's own string
#: ("original"), or a rephrasing that is "plain" (different wording, same meaning), "spoken" (fillers,
#: politeness, indirect or goal-stating forms), "noisy" (as a speech recogniser or a hurried typist
#: delivers it: misspellings, homophones, dropped or doubled words), "terse" (2-5 words) or
#: "verbose" (a longer request with context). The catalogues' hand-written rephrasings are "plain".
STYLES: tuple[str, ...] = ("original", "plain", "spoken", "noisy", "terse", "verbose")


@dataclass(frozen=True)
class TaskItem:
    """One row to route: an instruction and the expert that should receive it."""

    # The text the router sees.
    instruction: str
    # The ground-truth expert id.
    expert: str
    # The task id the instruction belongs to (``--leave-one-out`` hides this task's examples).
    task: str | None
    # Which string of the task this is: "original", "perturbed" or "bddl" (files: "original"; the
    # blind development set: "blind").
    variant: str = "original"
    # How it is said (one of ``STYLES``), or None where the task set does not say (a file without
    # ``style``): routing evaluation reports macro-F1 and abstention per style.
    style: str | None = None
    # The half ("dev" or "test") where the task set fixes it (the blind set, ``moira.tasks.splits``);
    # None: ``split_items``'s positional rule decides.
    part: str | None = None


# -- the catalogue registry ----------------------------------------------------------------------
#: Catalogue name → loader (runs once, on first use). Built-in modules are imported on first lookup.
CATALOGS: Registry[Callable[[], list[TaskInfo]]] = Registry(
    "task catalogue", builtin=("moira.tasks.libero", "moira.tasks.gr1", "moira.tasks.metaworld")
)
_CACHE: dict[str, list[TaskInfo]] = {}


def register_catalog(name: str, loader: Callable[[], list[TaskInfo]]) -> None:
    """Make a catalogue available by name; ``loader`` runs once, on first use.

    Raises:
        InputError: the name is taken by another loader (see ``moira.registry``).
    """
    CATALOGS.register(name, loader)
    _CACHE.pop(name, None)


def unregister_catalog(name: str) -> None:
    """Forget a registered catalogue and its cached tasks."""
    CATALOGS.unregister(name)
    _CACHE.pop(name, None)


def catalog_names() -> list[str]:
    """The registered catalogue names, in registration order ("libero", "gr1", "metaworld", ...)."""
    return CATALOGS.names()


def catalog(name: str) -> list[TaskInfo]:
    """The tasks of a registered catalogue (loaded once, then cached).

    Raises:
        UnknownNameError: no catalogue of that name is registered.
    """
    loader = CATALOGS[name]
    if name not in _CACHE:
        tasks = loader()
        ids = [t.id for t in tasks]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise TaskSetError(f"catalogue {name!r} lists task ids more than once: {dup}")
        _CACHE[name] = tasks
    return list(_CACHE[name])


def find_task(task: str) -> TaskInfo | None:
    """The catalogued task with id ``task`` in any registered catalogue, or None."""
    for name in catalog_names():
        try:
            tasks = catalog(name)
        except Exception:  # a catalogue whose package is missing cannot hold the task
            continue
        for t in tasks:
            if t.id == task:
                return t
    return None


def read_data_yaml(path: Path | Any, what: str) -> Any:
    """Parse a catalogue's YAML file; a syntax error names the file."""
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as err:
        raise TaskSetError(f"{path}: {what} is not valid YAML: {err}") from None
