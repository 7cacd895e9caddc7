"""The expert-pool manifest (``pool.yaml``), validated with pydantic.

A manifest is data at the edge of the system: everything is checked at load, and a mistake is
reported with the file, the field path and the offending value.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from moira.types import NonBlankStr

_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Descriptions(_Strict):
    """The two meta-description kinds the paper uses."""

    # Literal actions and objects ("picks up the black bowl and places it on the plate").
    simple: NonBlankStr
    # Intent without object names ("transports items between spatial zones").
    abstract: NonBlankStr


class Example(_Strict):
    """An instruction the expert was trained on, optionally tied to its benchmark task id."""

    instruction: NonBlankStr
    # The task id the instruction belongs to; `--leave-one-out` drops an item's own task's examples.
    task: str | None = None


class AdapterRef(_Strict):
    """Where an expert's weights live. A relative ``path`` is relative to the manifest's folder."""

    path: str
    # "peft": a folder with adapter_config.json + adapter_model.safetensors.
    format: Literal["peft"] = "peft"
    # sha256 of adapter_model.safetensors, checked before loading when given.
    sha256: str | None = None


class BackboneRef(_Strict):
    """The shared base model the adapters are trained on."""

    # A registered policy/backbone kind (e.g. "metaworld-mlp"), or a free-form name for display.
    kind: str
    path: str | None = None
    sha256: str | None = None
    # Constructor settings of the backbone (sizes, horizon, ...).
    config: dict[str, Any] = Field(default_factory=dict)


class ExpertSpec(_Strict):
    """One expert the router can choose."""

    id: str = Field(pattern=_ID_PATTERN)
    name: NonBlankStr
    descriptions: Descriptions
    examples: list[Example] = Field(default_factory=list)
    # Benchmark task ids this expert is responsible for (LIBERO .bddl stems, GR1 dataset task
    # names, Meta-World env names). They are the ground truth of routing evaluation.
    tasks: list[str] = Field(default_factory=list)
    # Tasks of this expert's family that no adapter was trained on (routing and control on them
    # measure generalisation).
    held_out_tasks: list[str] = Field(default_factory=list)
    adapter: AdapterRef | None = None
    embodiment: str | None = None
    tags: list[str] = Field(default_factory=list)
    # Free metadata (training seed, step budget, ...); never read by routers.
    meta: dict[str, Any] = Field(default_factory=dict)

    @field_validator("examples", mode="before")
    @classmethod
    def _examples_from_strings(cls, v: Any) -> Any:
        # A bare string is shorthand for {"instruction": string}.
        if isinstance(v, list):
            return [{"instruction": e} if isinstance(e, str) else e for e in v]
        return v

    @field_validator("adapter", mode="before")
    @classmethod
    def _adapter_from_string(cls, v: Any) -> Any:
        return {"path": v} if isinstance(v, str) else v

    @model_validator(mode="after")
    def _tasks_disjoint(self) -> ExpertSpec:
        both = sorted(set(self.tasks) & set(self.held_out_tasks))
        if both:
            raise ValueError(f"tasks {both} are listed in both 'tasks' and 'held_out_tasks'")
        dup = sorted({t for t in self.tasks if self.tasks.count(t) > 1})
        if dup:
            raise ValueError(f"tasks {dup} are listed more than once")
        return self


class RoutingDefaults(_Strict):
    """The routing configuration a pool recommends (what ``make_router(None, pool)`` builds)."""

    # Registered router name used when none is asked for.
    router: str = "embedding"
    # Which texts that router compares with: simple | abstract | examples | all.
    descriptions: Literal["simple", "abstract", "examples", "all"] = "simple"
    # Further make_router keyword arguments for that router (e.g. temperature, mode).
    options: dict[str, Any] = Field(default_factory=dict)


class PoolManifest(_Strict):
    """A pool: its experts, the shared backbone, the fallback and the abstention threshold."""

    name: str = Field(pattern=_ID_PATTERN)
    description: str = ""
    backbone: BackboneRef | None = None
    # The expert (usually a generalist) that takes instructions the router abstains on.
    fallback: str | None = None
    # Decisions whose confidence (top probability) is below this are flagged as abstained.
    confidence_threshold: float = Field(default=0.0, ge=0.0, le=1.0)
    # The router configuration measured best for this pool (see README's routing table).
    routing: RoutingDefaults = Field(default_factory=RoutingDefaults)
    experts: list[ExpertSpec] = Field(min_length=1)
    meta: dict[str, Any] = Field(default_factory=dict)

    @field_validator("backbone", mode="before")
    @classmethod
    def _backbone_from_string(cls, v: Any) -> Any:
        return {"kind": v} if isinstance(v, str) else v

    @model_validator(mode="after")
    def _check_pool(self) -> PoolManifest:
        ids = [e.id for e in self.experts]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"duplicate expert ids {dup}")
        if self.fallback is not None and self.fallback not in ids:
            raise ValueError(f"fallback {self.fallback!r} is not an expert id of this pool (ids: {ids})")
        owner: dict[str, str] = {}
        for e in self.experts:
            for t in [*e.tasks, *e.held_out_tasks]:
                if t in owner and owner[t] != e.id:
                    raise ValueError(f"task {t!r} belongs to both {owner[t]!r} and {e.id!r}")
                owner[t] = e.id
        return self
