"""The expert-pool manifest (``pool.yaml``), validated with pydantic.

A manifest is data at the edge of the system: everything is checked at load, and a mistake is
reported with the file, the field path and the offending value.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from moira.errors import UnknownNameError
from moira.schemas import Problem, check_schema, schema_fields, unknown_key_message
from moira.types import NonBlankStr

_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$"
# The router-facing text kinds (``ExpertPool.texts``); the prompt router takes all but "examples".
DESCRIPTION_KINDS: tuple[str, ...] = ("simple", "abstract", "examples", "all")


class _Strict(BaseModel):
    # Attribute docstrings are the fields' descriptions: in the JSON Schema (``moira pools schema``,
    # what editors show) and in the API reference alike.
    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)


class Descriptions(_Strict):
    """The two meta-description kinds the paper uses: the only text a router has of an expert besides
    its examples."""

    simple: NonBlankStr
    """Literal actions and objects ("picks up the black bowl and places it on the plate")."""
    abstract: NonBlankStr
    """Intent without object names ("transports items between spatial zones")."""


class Example(_Strict):
    """An instruction the expert was trained on, tied to its task (a bare string is shorthand for an
    example without a task)."""

    instruction: NonBlankStr
    """The instruction, as a robot would be given it."""
    task: str | None = None
    """The task id the instruction belongs to. Leave-one-out evaluation hides a task's examples, and
    calibration routes each example with its own task hidden: examples without a task are not
    calibration texts."""
    rephrasings: list[NonBlankStr] = Field(default_factory=list)
    """Meaning-preserving rephrasings of the instruction (other words, same task), for a pool whose
    tasks no built-in catalogue holds: ``moira eval routing --perturbed`` routes them, and calibration
    reads their dev half (``moira.tasks.splits``). Never shown to the router. Needs ``task``."""

    @model_validator(mode="after")
    def _rephrasings_need_a_task(self) -> Example:
        if self.rephrasings and self.task is None:
            raise ValueError("rephrasings need the example's task (they are scored and split by task)")
        return self


class AdapterRef(_Strict):
    """Where an expert's weights live (a bare string is shorthand for ``path``)."""

    path: str
    """A PEFT adapter folder (``adapter_config.json`` + ``adapter_model.safetensors``); a relative path
    is relative to the manifest's folder."""
    format: Literal["peft"] = "peft"
    """The adapter format; PEFT's is the only one."""
    sha256: str | None = None
    """sha256 of ``adapter_model.safetensors``, checked before loading when given."""


class BackboneRef(_Strict):
    """The shared base model the adapters are trained on (a bare string is shorthand for ``kind``)."""

    kind: str
    """A registered backbone kind (e.g. "metaworld-mlp"), or a free-form name for display ("pi0-base")."""
    path: str | None = None
    """The backbone's weights (safetensors); relative to the manifest's folder."""
    sha256: str | None = None
    """sha256 of the weights file, checked before loading when given."""
    config: dict[str, Any] = Field(default_factory=dict)
    """Constructor settings of the backbone (sizes, horizon, ...): the fields of the kind's registered
    config class (``moira.schemas.BACKBONE_CONFIGS``), checked when the pool loads; a display-only kind
    has none."""


class PolicyRef(_Strict):
    """An expert that is a whole policy of its own instead of an adapter on the pool's backbone.

    ``kind: lerobot`` — a LeRobot pretrained policy folder (``config.json`` + ``model.safetensors``
    and its processor files, as ``save_pretrained`` writes them), optionally with a PEFT adapter on
    it; experts naming the same ``path`` share one loaded backbone and are served by one regime.
    ``kind: remote`` — an openpi-protocol websocket policy server (``moira serve``, openpi's
    ``serve_policy.py``); MoIRA is its client. Relative paths are relative to the manifest's folder.
    """

    kind: Literal["lerobot", "remote"]
    """lerobot: a LeRobot policy folder; remote: an openpi-protocol websocket server."""
    path: str | None = None
    """lerobot: the pretrained policy folder (the backbone)."""
    adapter: AdapterRef | None = None
    """lerobot: a PEFT LoRA adapter folder trained on that policy (none: the policy as it is)."""
    inputs: dict[str, str] = Field(default_factory=dict)
    """lerobot: LeRobot input feature → the observation key that feeds it. Unnamed features
    ``observation.X`` read ``observation/X`` (openpi's spelling) or ``observation.X``."""
    url: str | None = Field(default=None, pattern=r"^wss?://[^/\s]+(/.*)?$")
    """remote: ``ws://host:port`` of the server."""
    token: str | None = None
    """remote: sent as ``Authorization: Api-Key <token>``; ``$NAME`` reads the environment variable NAME."""
    timeout_s: float = Field(default=10.0, gt=0)
    """remote: seconds to wait for the connection and for each reply before the expert's episodes fail."""

    @field_validator("adapter", mode="before", json_schema_input_type=AdapterRef | str | None)
    @classmethod
    def _adapter_from_string(cls, v: Any) -> Any:
        return {"path": v} if isinstance(v, str) else v

    @model_validator(mode="after")
    def _fields_of_kind(self) -> PolicyRef:
        own = {"lerobot": {"path", "adapter", "inputs"}, "remote": {"url", "token", "timeout_s"}}[self.kind]
        # A field of the other kind is refused when given a value (a dumped manifest holds them all at default).
        other = sorted(f for f, info in type(self).model_fields.items()
                       if f != "kind" and f not in own and getattr(self, f) != info.get_default(call_default_factory=True))
        if other:
            raise ValueError(f"{', '.join(other)} not used by a {self.kind} policy (its fields: {', '.join(sorted(own))})")
        need = {"lerobot": "path", "remote": "url"}[self.kind]
        if getattr(self, need) is None:
            raise ValueError(f"a {self.kind} policy needs {need!r}")
        return self


class ExpertSpec(_Strict):
    """One expert the router can choose."""

    id: str = Field(pattern=_ID_PATTERN)
    """The expert's id: letters, digits, ``_``, ``.``, ``-`` (what decisions, task files and the server name)."""
    name: NonBlankStr
    """A display name."""
    descriptions: Descriptions
    """The expert's meta-descriptions (simple and abstract)."""
    examples: list[Example] = Field(default_factory=list)
    """Instructions the expert was trained on, each with its task: the embedding router's strongest
    texts (``descriptions: examples`` or ``all``) and the calibration's in-scope texts."""
    tasks: list[str] = Field(default_factory=list)
    """Task ids this expert is responsible for (LIBERO .bddl stems, GR1 dataset task names, Meta-World
    env names, or your own): the ground truth of routing evaluation and task files."""
    held_out_tasks: list[str] = Field(default_factory=list)
    """Tasks of this expert's family that it was not trained on (routing and control on them measure
    generalisation)."""
    adapter: AdapterRef | None = None
    """Its LoRA adapter on the pool's backbone (PEFT folder), or a bare path."""
    policy: PolicyRef | None = None
    """A policy of its own (a LeRobot policy, a remote server) instead of ``adapter``."""
    embodiment: str | None = None
    """The robot body it drives (free text, for display and result files)."""
    tags: list[str] = Field(default_factory=list)
    """Free labels (for display and filtering)."""
    meta: dict[str, Any] = Field(default_factory=dict)
    """Free metadata (training seed, step budget, ...); never read by routers."""

    @field_validator("examples", mode="before", json_schema_input_type=list[Example | NonBlankStr])
    @classmethod
    def _examples_from_strings(cls, v: Any) -> Any:
        # A bare string is shorthand for {"instruction": string}.
        if isinstance(v, list):
            return [{"instruction": e} if isinstance(e, str) else e for e in v]
        return v

    @field_validator("adapter", mode="before", json_schema_input_type=AdapterRef | str | None)
    @classmethod
    def _adapter_from_string(cls, v: Any) -> Any:
        return {"path": v} if isinstance(v, str) else v

    @model_validator(mode="after")
    def _tasks_disjoint(self) -> ExpertSpec:
        if self.adapter is not None and self.policy is not None:
            raise ValueError("an expert has either 'adapter' (on the pool's backbone) or 'policy', not both")
        both = sorted(set(self.tasks) & set(self.held_out_tasks))
        if both:
            raise ValueError(f"tasks {both} are listed in both 'tasks' and 'held_out_tasks'")
        dup = sorted({t for t in self.tasks if self.tasks.count(t) > 1})
        if dup:
            raise ValueError(f"tasks {dup} are listed more than once")
        return self


class RoutingDefaults(_Strict):
    """The routing configuration a pool recommends (what ``make_router(None, pool)`` builds)."""

    router: str = "embedding"
    """Registered router name used when none is asked for: embedding | prompt | cascade."""
    descriptions: Literal["simple", "abstract", "examples", "all"] = "simple"
    """Which texts that router compares with: simple | abstract (the descriptions), examples (the
    example instructions), all (both)."""
    options: dict[str, Any] = Field(default_factory=dict)
    """Further settings of that router (e.g. temperature, mode, fusion weights): the fields of its
    options model (``moira.schemas.ROUTER_OPTIONS``), checked when the pool loads."""
    calibration_groups: Literal["by_style", "pooled"] = "by_style"
    """How ``moira calibrate`` (and ``pools add-expert``) sets the abstention threshold: by_style, the
    lowest of the pooled rule's and each request style's thresholds (the blind development set's
    spoken, noisy, terse and verbose rows included); pooled, the pooled rule alone (the rule before
    issue 22; a pool whose lowest style group would let out-of-scope requests through)."""


class Calibration(_Strict):
    """Calibrated abstention for one router configuration (written by ``moira calibrate``).

    A decision abstains when the router's best score (``max`` over experts of the decision's
    ``scores``: a cosine for the embedding router, a per-token log-likelihood ratio for the channel
    LM) is below ``score_threshold``. The threshold is the split-conformal quantile of the scores of
    ``n`` in-scope texts of the pool (its examples with their own task hidden, the dev half of its
    rephrasings, and those again with their own task hidden), aiming at no more than a fraction
    ``alpha`` of in-scope instructions abstaining: a target, not a guarantee, since those texts are
    not exchangeable with a new request (``moira.routers.calibration``).
    """

    router: str
    """The router's name (``RouteDecision.router``: "embedding/all", "prompt/channel/simple", ...)."""
    model: str
    """The encoder or LM the scores came from; another model's scores are not comparable."""
    score_threshold: float
    """Abstain when the best expert's score is below this."""
    alpha: float = Field(gt=0.0, lt=1.0)
    """The target share of in-scope instructions that abstain."""
    n: int = Field(ge=1)
    """How many in-scope texts the quantile was taken over (at least 1/alpha - 1 for a finite threshold)."""
    sources: list[str] = Field(default_factory=list)
    """What the in-scope texts were ("examples leave-one-task-out", "libero perturbed dev half", ...)."""


class PoolManifest(_Strict):
    """A pool: its experts, the shared backbone, the fallback and the abstention thresholds."""

    name: str = Field(pattern=_ID_PATTERN)
    """The pool's name: letters, digits, ``_``, ``.``, ``-``."""
    description: str = ""
    """One line about the pool, for listings."""
    backbone: BackboneRef | None = None
    """The shared base model the adapters sit on (none: every expert is a ``policy`` of its own)."""
    fallback: str | None = None
    """The expert (usually a generalist) that takes instructions the router abstains on; without one,
    an abstained instruction is refused (the engine and the server answer it with an error)."""
    confidence_threshold: float = Field(default=0.0, ge=0.0, le=1.0)
    """An extra abstention gate: decisions whose confidence (top probability) is below this abstain,
    even when their best score passes the calibrated threshold (0: off)."""
    routing: RoutingDefaults = Field(default_factory=RoutingDefaults)
    """The router configuration recommended for this pool."""
    calibration: list[Calibration] = Field(default_factory=list)
    """Calibrated abstention thresholds, one per router configuration (written by ``moira calibrate``)."""
    experts: list[ExpertSpec] = Field(min_length=1)
    """The experts, at least one."""
    meta: dict[str, Any] = Field(default_factory=dict)
    """Free metadata (how the pool was trained, ...); never read by routers."""

    @field_validator("backbone", mode="before", json_schema_input_type=BackboneRef | str | None)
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


def manifest_schema() -> dict[str, Any]:
    """The manifest's JSON Schema (draft 2020-12), from the pydantic models: what ``moira pools schema``
    prints, for editors to complete and check pool files. Bare-string shorthands (an example, an
    adapter path, a backbone kind) are part of it."""
    schema = PoolManifest.model_json_schema(mode="validation")
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "MoIRA expert pool (pool.yaml)",
            **{k: v for k, v in schema.items() if k != "title"}}


# -- checks that need the router and backbone registries ------------------------------------------
def _model_of(annotation: Any) -> type[BaseModel] | None:
    """The pydantic model inside ``annotation`` (``X``, ``X | None``, ``list[X]``), if any."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in get_args(annotation):
        found = _model_of(arg)
        if found is not None:
            return found
    return None


def allowed_fields(loc: Sequence[str | int]) -> list[str]:
    """The field names the manifest accepts at ``loc`` (e.g. ``["experts", 0]`` → ExpertSpec's)."""
    model: type[BaseModel] | None = PoolManifest
    for part in loc:
        if isinstance(part, int):
            continue
        field = model.model_fields.get(part) if model is not None else None
        model = _model_of(field.annotation) if field is not None else None
    return list(model.model_fields) if model is not None else []


def plugin_problems(data: Mapping[str, Any]) -> list[Problem]:
    """Problems of ``routing`` and ``backbone`` that only the registered routers and backbone kinds
    can see: an unknown router, options it does not take, a backbone config that does not fit its
    kind. Parts that are malformed as such are left to the manifest's own schema.

    The schemas are looked up in ``moira.schemas``: registries below ``experts`` that the routers and
    backbones fill where they are defined. This module never imports ``moira.routers`` or
    ``moira.policies``; the registries import the built-in modules by name on first lookup.
    """
    from moira.schemas import BACKBONE_CONFIGS, ROUTER_OPTIONS

    problems: list[Problem] = []
    routing = data.get("routing")
    if isinstance(routing, Mapping):
        router = routing.get("router", RoutingDefaults.model_fields["router"].default)
        options = routing.get("options") or {}
        if isinstance(router, str) and isinstance(options, Mapping):
            try:
                schema = ROUTER_OPTIONS[router]
            except UnknownNameError as err:
                problems.append(Problem("routing.router", str(err)))
            else:
                problems += _router_problems(router, schema, routing, options)
    backbone = data.get("backbone")
    if isinstance(backbone, Mapping) and isinstance(backbone.get("kind"), str):
        kind, config = backbone["kind"], backbone.get("config") or {}
        if isinstance(config, Mapping):
            if kind in BACKBONE_CONFIGS:
                for p in check_schema(BACKBONE_CONFIGS[kind], config, "setting", f"of backbone kind {kind!r}"):
                    problems.append(replace(p, loc=".".join(x for x in ("backbone.config", p.loc) if x)))
            elif config:
                known = BACKBONE_CONFIGS.names()
                close = difflib.get_close_matches(kind, known, n=3)
                hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
                problems.append(Problem(
                    "backbone.config",
                    f"backbone kind {kind!r} is a display-only name, so nothing reads its config.{hint} "
                    f"Kinds with a config: {', '.join(sorted(known))}; or drop backbone.config",
                ))
    return problems


def _router_problems(router: str, schema: type, routing: Mapping[str, Any], options: Mapping[str, Any]) -> list[Problem]:
    # "descriptions" has its own field (routing.descriptions), so it is not an option here.
    fields = [f for f in schema_fields(schema) if f != "descriptions"]
    owner = f"of router {router!r}"
    problems = []
    for key in options:
        if key == "descriptions":
            problems.append(Problem("routing.options.descriptions", "set it as routing.descriptions, not as an option"))
        elif key not in fields:
            problems.append(Problem(f"routing.options.{key}", unknown_key_message(str(key), fields, "option", owner)))
    known = {k: v for k, v in options.items() if k in fields}
    desc = routing.get("descriptions", RoutingDefaults.model_fields["descriptions"].default)
    if "descriptions" in schema_fields(schema) and desc in DESCRIPTION_KINDS:  # other values: the schema's error
        known["descriptions"] = desc
    for p in check_schema(schema, known, "option", owner):
        loc = "routing.descriptions" if p.loc == "descriptions" else ".".join(x for x in ("routing.options", p.loc) if x)
        problems.append(replace(p, loc=loc))
    return problems
