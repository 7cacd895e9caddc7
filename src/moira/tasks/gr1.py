"""The GR1 catalogue (GR00T N1 simulation data): 27 tasks with embodiments and best-known instructions.

The instruction strings are templates, unconfirmed against the datasets (none were readable
offline); every row says where its string comes from.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from moira.errors import TaskSetError
from moira.tasks.catalog import DATA, TaskInfo, read_data_yaml, register_catalog
from moira.types import NonBlankStr

__all__ = ["gr1_catalog", "gr1_rows"]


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
    data = read_data_yaml(DATA / "gr1_tasks.yaml", "the GR1 task catalogue") or {}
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


register_catalog("gr1", gr1_catalog)
