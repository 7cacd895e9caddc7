"""The Meta-World task catalogue: 50 v3 environments, four skill families, instructions we wrote.

Meta-World has no language of its own, so every task gets one instruction and at least two
meaning-preserving rephrasings (the perturbed set), kept in ``data/metaworld_tasks.yaml``. Each
family has at least one held-out task that no adapter is trained on.

Usage::

    from moira.tasks.metaworld import metaworld_tasks, families
    tasks = metaworld_tasks()          # list[TaskInfo], suite = family
    fam = families()                   # {"articulate": [...task ids...], ...}

Importing the module registers the catalogue ``metaworld`` (``moira.tasks.catalog``).
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from moira.tasks.catalog import DATA, TaskInfo, register_catalog
from moira.errors import TaskSetError
from moira.types import NonBlankStr

__all__ = ["CATALOG_NAME", "families", "family_descriptions", "held_out_tasks", "metaworld_tasks", "task_by_id"]

CATALOG_NAME = "metaworld"
_FILE = "metaworld_tasks.yaml"


class _Row(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    id: str = Field(pattern=r"^[a-z0-9\-]+-v3$")
    family: str
    instruction: NonBlankStr
    perturbed: list[str] = Field(min_length=2)
    held_out: bool = False


class _Catalogue(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    families: dict[str, str] = Field(min_length=1)
    tasks: list[_Row] = Field(min_length=1)


@lru_cache(maxsize=1)
def _load() -> _Catalogue:
    path = DATA / _FILE
    try:
        data = _Catalogue.model_validate(yaml.safe_load(path.read_text(encoding="utf-8")))
    except ValidationError as err:
        raise TaskSetError(f"{path}: invalid Meta-World catalogue: {err}") from None
    for row in data.tasks:
        if row.family not in data.families:
            raise TaskSetError(f"{path}: task {row.id!r} names unknown family {row.family!r} (known: {sorted(data.families)})")
    return data


def metaworld_tasks() -> list[TaskInfo]:
    """Every catalogued task as a ``TaskInfo`` (``suite`` is the skill family)."""
    return [
        TaskInfo(
            id=r.id, suite=r.family, instruction=r.instruction, perturbed=tuple(r.perturbed),
            instruction_source="written for MoIRA (Meta-World ships no language)",
        )
        for r in _load().tasks
    ]


def task_by_id() -> dict[str, TaskInfo]:
    """Task id (env name) → ``TaskInfo``."""
    return {t.id: t for t in metaworld_tasks()}


def families() -> dict[str, list[str]]:
    """Family → its task ids (trained and held out), in catalogue order."""
    out: dict[str, list[str]] = {f: [] for f in _load().families}
    for r in _load().tasks:
        out[r.family].append(r.id)
    return out


def family_descriptions() -> dict[str, str]:
    """Family → a one-line description of its skill."""
    return dict(_load().families)


def held_out_tasks() -> dict[str, list[str]]:
    """Family → its held-out task ids (trained by no adapter)."""
    out: dict[str, list[str]] = {f: [] for f in _load().families}
    for r in _load().tasks:
        if r.held_out:
            out[r.family].append(r.id)
    return out


register_catalog(CATALOG_NAME, metaworld_tasks)
