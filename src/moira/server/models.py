"""The HTTP API's request and response bodies (pydantic: the OpenAPI schema is generated from them)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

__all__ = ["ERRORS", "ActRequest", "ActResponse", "Decision", "EpisodeCreate", "EpisodeCreated", "EpisodeEnded",
           "ErrorBody", "ExpertInfo", "ExpertsResponse", "RouteRequest", "Timing"]


class RouteRequest(BaseModel):
    instruction: str = Field(description="The task in words (at most the server's max_prompt_chars, 4096 by default).")


class Decision(BaseModel):
    expert: str
    scores: dict[str, float]
    probabilities: dict[str, float]
    confidence: float
    abstained: bool
    latency_ms: float
    router: str
    instruction: str
    predicted_id: str
    raw_output: str | None = None
    flags: list[str] = []
    score_threshold: float | None = Field(None, description="The calibrated score threshold the best score was compared with.")
    confidence_threshold: float = 0.0
    outcome: str = Field("routed", description="routed | fallback (out of scope, the fallback serves it) | refused.")
    reason: str | None = Field(None, description="Why it abstained: the number that decided and its threshold.")


class EpisodeCreate(BaseModel):
    instruction: str = Field(description="The task in words; routed unless expert_id is given (at most the server's "
                                         "max_prompt_chars, 4096 by default).")
    expert_id: str | None = Field(None, description="Serve this expert without routing.", max_length=256)
    episode_id: str | None = Field(None, description="The caller's id (default: a new one).",
                                   min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.:-]+$")


class EpisodeCreated(BaseModel):
    episode_id: str
    decision: Decision


class ActRequest(BaseModel):
    observation: dict[str, Any] = Field(description="Observation keys → nested lists of numbers, or the prompt string.")


class Timing(BaseModel):
    infer_ms: float
    batch_size: int
    server_ms: float


class ActResponse(BaseModel):
    episode_id: str
    expert: str = Field(description="The expert serving the episode (the fallback when out of scope).")
    predicted: str = Field(description="The router's own best pick.")
    out_of_scope: bool = Field(description="The router abstained: no expert fits, the fallback serves it.")
    routed: bool
    actions: list[list[float]] = Field(description="(H, A) action chunk.")
    route_ms: float
    switch_ms: float
    server_timing: Timing


class EpisodeEnded(BaseModel):
    episode_id: str
    decisions: list[dict[str, Any]]
    steps: int
    queries: int
    started_s: float
    ended_s: float | None
    expert: str | None
    meta: dict[str, Any]
    decisions_dropped: int = Field(0, description="Decisions left out between the first and the latest ones.")


class ExpertInfo(BaseModel):
    id: str
    name: str | None = None
    descriptions: dict[str, str] = {}
    tasks: list[str] = []


class ExpertsResponse(BaseModel):
    pool: str
    fallback: str | None
    router: str
    action_horizon: int
    action_dim: int
    observation: dict[str, Any]
    experts: list[ExpertInfo]


class ErrorBody(BaseModel):
    error: str
    detail: str = Field(description="One line saying what is wrong.")
    # For a request that does not validate: pydantic's error list.
    errors: list[dict[str, Any]] | None = None


ERRORS = {400: {"model": ErrorBody}, 401: {"model": ErrorBody}, 404: {"model": ErrorBody},
           413: {"model": ErrorBody}, 422: {"model": ErrorBody}, 503: {"model": ErrorBody}}

