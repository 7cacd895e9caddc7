"""Records and aliases shared by every part of MoIRA."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Annotated, Any

import numpy as np
import numpy.typing as npt
from pydantic import AfterValidator, ValidationInfo

ExpertId = str
TaskId = str

# An action chunk: H future actions of dimension A.
ActionChunk = npt.NDArray[np.float32]  # (H, A)
# A batch of action chunks.
ActionChunkBatch = npt.NDArray[np.float32]  # (B, H, A)
# A flat proprioceptive state vector.
State = npt.NDArray[np.float32]  # (S,)
# Sentence embeddings, one row per text, L2-normalised.
Embeddings = npt.NDArray[np.float32]  # (N, D)



def _non_blank(value: str, info: ValidationInfo) -> str:
    if not value.strip():
        raise ValueError(f"{info.field_name} must not be empty or whitespace")
    return value.strip()


# A text field of a manifest, catalogue or task file: stripped, and refused when blank.
NonBlankStr = Annotated[str, AfterValidator(_non_blank)]

# Observation dict keys, defined once (openpi-style names).
OBS_STATE = "observation/state"
OBS_PROMPT = "prompt"


@dataclass(frozen=True)
class RouteDecision:
    """A router's answer for one instruction: never a bare expert id.

    Attributes:
        expert_id: the expert to run (the fallback if the router abstained and the pool has one).
        scores: every expert's score, best first. Router-native units (cosine similarity,
            log-probability); ``probabilities`` holds the normalised view.
        probabilities: a distribution over experts, best first; sums to 1.
        confidence: the probability of ``expert_id``'s pick before abstention (0 … 1).
        abstained: True when confidence fell below the pool's threshold.
        latency_ms: wall time of the routing call, per instruction.
        router: the router's name, with its mode and description kind (e.g. ``embedding/simple``).
        instruction: the instruction that was routed.
        predicted_id: the router's own top pick (equals ``expert_id`` unless it abstained to a fallback).
        raw_output: for an LM router, its generated text; else None.
        flags: notes about the decision (e.g. ``"unparseable"``).
    """

    expert_id: ExpertId
    scores: dict[ExpertId, float]
    probabilities: dict[ExpertId, float]
    confidence: float
    abstained: bool
    latency_ms: float
    router: str
    instruction: str
    predicted_id: ExpertId
    raw_output: str | None = None
    flags: tuple[str, ...] = field(default_factory=tuple)

    @property
    def ranking(self) -> list[ExpertId]:
        """Expert ids, best first."""
        return list(self.scores)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (the CLI's ``--json`` output); ``expert`` is the chosen expert id."""
        d = asdict(self)
        d["expert"] = d.pop("expert_id")
        d["flags"] = list(self.flags)
        return d
