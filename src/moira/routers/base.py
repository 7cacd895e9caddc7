"""The ``Router`` protocol, the router registry and the shared scoring → decision logic."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from moira.errors import InputError
from moira.experts import ExpertPool
from moira.registry import Registry
from moira.schemas import ROUTER_MODULES, ROUTER_OPTIONS
from moira.types import RouteDecision


@runtime_checkable
class Router(Protocol):
    """Chooses one expert of ``pool`` for an instruction, knowing experts only by their texts."""

    #: e.g. "embedding/simple" or "prompt/score/simple"
    name: str
    pool: ExpertPool

    def route(self, instruction: str, exclude_task: str | None = None) -> RouteDecision:
        """Route one instruction. ``exclude_task`` hides that task's examples (leave-one-out)."""
        ...

    def route_batch(
        self, instructions: Sequence[str], exclude_tasks: Sequence[str | None] | None = None
    ) -> list[RouteDecision]:
        """Route many instructions; the same decisions as ``route`` one by one."""
        ...


#: Router name → router class. Built-in routers register themselves when their module is imported.
ROUTERS: Registry[Callable[..., Router]] = Registry("router", builtin=ROUTER_MODULES)


class RouterOptions(BaseModel):
    """Base of every router's options model: what a pool manifest's ``routing.options`` may set.

    Strict (a YAML ``"0.05"`` is not a number) and closed (an unknown key is refused, with the
    allowed ones), so a typo in a manifest fails when the pool loads, not when the router is built.
    Only options a YAML file can hold belong here (no encoder or backend objects).
    """

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class ThresholdOptions(RouterOptions):
    """The options every ``ScoringRouter`` takes."""

    # Abstention threshold on the top probability (default: the pool's confidence_threshold).
    threshold: float | None = Field(default=None, ge=0.0, le=1.0)
    # Keep only the ``top`` best experts in each decision record (large synthetic pools).
    top: int | None = Field(default=None, ge=1)
    # Abstain when the best expert's score is below this (default: the pool's calibration for
    # this router, see ``moira calibrate``).
    score_threshold: float | None = None
    # Use the pool's calibrated score threshold for this router (false: softmax threshold only).
    calibrated: bool = True


def register_router(name: str, options: type[RouterOptions] | None = None) -> Callable[[type], type]:
    """Class decorator: make a router constructible by ``make_router(name, pool, **config)``.

    Args:
        name: the registry name (``routing.router`` in a manifest).
        options: the router's options model (``RouterOptions``); a pool whose ``routing.options``
            do not fit it fails to load. Default: ``ThresholdOptions`` (only threshold and top).
    """
    schema = options or ThresholdOptions

    def deco(cls: type) -> type:
        ROUTERS.register(name, cls)
        ROUTER_OPTIONS.register(name, schema)
        cls.registry_name = name
        cls.Options = schema
        return cls

    return deco


def router_names() -> list[str]:
    return sorted(ROUTERS.names())


def make_router(name: str | None, pool: ExpertPool, **config: Any) -> Router:
    """Build a registered router; an unknown name gets "did you mean" and the known names.

    ``name=None`` builds the pool's recommended router (``routing`` in its manifest). When ``name``
    is that router and ``config`` names no other descriptions, the manifest's descriptions and
    options are its defaults; ``config`` overrides them (a cascade's ``embedding_options`` key by
    key). Where that router is a cascade, the
    embedding router's defaults are the cascade's stage (``embedding_descriptions``,
    ``embedding_options``).
    """
    defaults = pool.manifest.routing
    name = defaults.router if name is None else name
    cls = ROUTERS[name]
    # The manifest's options belong to its router *with its descriptions*: a caller asking for the
    # same router over other descriptions (e.g. plain "examples") gets that router's own defaults,
    # not fusion weights tuned for another configuration.
    if name == defaults.router and config.get("descriptions", defaults.descriptions) == defaults.descriptions:
        # One level deeper for a cascade's stage options: overriding one of them keeps the others.
        if isinstance(config.get("embedding_options"), dict) and isinstance(defaults.options.get("embedding_options"), dict):
            config = {**config, "embedding_options": {**defaults.options["embedding_options"], **config["embedding_options"]}}
        config = {"descriptions": defaults.descriptions, **defaults.options, **config}
    elif name == "embedding" and defaults.router == "cascade":
        # A pool whose default is a cascade: its embedding router is the cascade's MiniLM stage
        # (its texts and options, calibration record included), under the same rule.
        stage = defaults.options.get("embedding_descriptions") or defaults.descriptions
        if config.get("descriptions", stage) == stage:
            config = {"descriptions": stage, **defaults.options.get("embedding_options", {}), **config}
    return cls(pool, **config)


def check_instruction(instruction: object) -> str:
    """The instruction, stripped; an empty, whitespace-only or non-string one is refused."""
    if not isinstance(instruction, str):
        raise InputError(f"an instruction must be a string, got {type(instruction).__name__}")
    text = instruction.strip()
    if not text:
        raise InputError(
            "the instruction is empty: give the task in words, e.g. \"put the bowl on the plate\""
        )
    return text


def find_calibration(pool: ExpertPool, router: str, model: str) -> Any:
    """The pool's calibration record for a router name and model, or None."""
    for rec in pool.manifest.calibration:
        if rec.router == router and rec.model == model:
            return rec
    return None


def softmax(x: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """Row-wise softmax of ``x / temperature`` (stable; ``-inf`` entries get probability 0)."""
    z = np.asarray(x, dtype=np.float64) / temperature
    z = z - np.max(z, axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def make_decision(
    pool: ExpertPool,
    instruction: str,
    scores: np.ndarray,
    probabilities: np.ndarray,
    latency_ms: float,
    router: str,
    threshold: float,
    raw_output: str | None = None,
    flags: Sequence[str] = (),
    top: int | None = None,
    score_threshold: float | None = None,
) -> RouteDecision:
    """Turn one row of scores into a ``RouteDecision`` with ranking, confidence and abstention.

    Args:
        scores: (K,) router-native scores, in ``pool.ids`` order.
        probabilities: (K,) a distribution over the same experts.
        threshold: decisions with top probability below it abstain (to the pool's fallback, if any).
        score_threshold: decisions whose best native score (``max(scores)``) is below it abstain
            too, flagged ``"out-of-scope"``: no expert fits (calibrated abstention).
        top: keep only the ``top`` best experts in the record (large synthetic pools); None keeps all.
    """
    ids = pool.ids
    scores = np.asarray(scores, dtype=np.float64)
    probabilities = np.asarray(probabilities, dtype=np.float64)
    # Best first: by probability, ties broken by the native score.
    order = np.lexsort((-scores, -probabilities))
    if top is not None:
        order = order[:top]
    # Built with tolist/zip (C loops): a 10,000-expert decision costs ~1 ms, not ~25 ms.
    ranked = np.asarray(ids, dtype=object)[order].tolist()
    best = ranked[0]
    confidence = float(probabilities[order[0]])
    flags = list(flags)
    abstained = confidence < threshold
    if abstained:
        flags.append("low-confidence")
    if score_threshold is not None and not float(np.max(scores)) >= score_threshold:
        abstained = True
        flags.append("out-of-scope")
    chosen = best
    if abstained:
        flags.append("abstained")
        if pool.fallback is not None:
            chosen = pool.fallback
            flags.append("fallback")
    return RouteDecision(
        expert_id=chosen,
        scores=dict(zip(ranked, scores[order].tolist(), strict=True)),
        probabilities=dict(zip(ranked, probabilities[order].tolist(), strict=True)),
        confidence=confidence,
        abstained=abstained,
        latency_ms=latency_ms,
        router=router,
        instruction=instruction,
        predicted_id=best,
        raw_output=raw_output,
        flags=tuple(flags),
        score_threshold=score_threshold,
        confidence_threshold=float(threshold),
    )


class ScoringRouter:
    """Base for routers that score every expert: subclasses implement ``score_batch``.

    ``route``/``route_batch`` validate the input, time the call, rank, and apply abstention, so
    every router's decisions are built the same way.
    """

    name: str = "router"
    registry_name: str = "router"

    def __init__(
        self, pool: ExpertPool, threshold: float | None = None, top: int | None = None,
        score_threshold: float | None = None, calibrated: bool = True,
    ):
        if threshold is not None and not 0.0 <= threshold <= 1.0:
            raise InputError(f"threshold must be in [0, 1], got {threshold}")
        self.pool = pool
        self.threshold = pool.manifest.confidence_threshold if threshold is None else threshold
        self.top = top
        self._score_threshold = score_threshold
        self.calibrated = calibrated

    #: What the scores came from (an encoder or LM name): a calibration of another model is ignored.
    @property
    def model_name(self) -> str:
        return ""

    @property
    def score_threshold(self) -> float | None:
        """The abstention threshold on the best score: the explicit one, else the pool's calibration
        for this router's name and model, else None (no calibrated abstention)."""
        if self._score_threshold is not None or not self.calibrated:
            return self._score_threshold
        rec = find_calibration(self.pool, self.name, self.model_name)
        return None if rec is None else rec.score_threshold

    def score_batch(
        self, instructions: list[str], exclude_tasks: list[str | None]
    ) -> tuple[np.ndarray, np.ndarray, list[str | None], list[list[str]]]:
        """Return (scores (N, K), probabilities (N, K), raw outputs, flags) in ``pool.ids`` order."""
        raise NotImplementedError

    def route(self, instruction: str, exclude_task: str | None = None) -> RouteDecision:
        return self.route_batch([instruction], [exclude_task])[0]

    def route_batch(
        self, instructions: Sequence[str], exclude_tasks: Sequence[str | None] | None = None
    ) -> list[RouteDecision]:
        texts = [check_instruction(t) for t in instructions]
        if not texts:
            return []
        excl = list(exclude_tasks) if exclude_tasks is not None else [None] * len(texts)
        if len(excl) != len(texts):
            raise InputError(f"exclude_tasks has {len(excl)} entries for {len(texts)} instructions")
        t0 = time.perf_counter()
        scores, probs, raw, flags = self.score_batch(texts, excl)
        per_item_ms = (time.perf_counter() - t0) * 1000.0 / len(texts)
        thr = self.score_threshold
        return [
            make_decision(
                self.pool, texts[i], scores[i], probs[i], per_item_ms, self.name, self.threshold,
                raw_output=raw[i], flags=flags[i], top=self.top, score_threshold=thr,
            )
            for i in range(len(texts))
        ]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, pool={self.pool.name!r})"
