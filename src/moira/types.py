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
        flags: notes about the decision (e.g. ``"unparseable"``, ``"out-of-scope"``, ``"fallback"``).
        score_threshold: the calibrated threshold on the best score the decision was held to (None:
            the router had none, so it could not abstain for lack of a fitting expert).
        confidence_threshold: the threshold on ``confidence`` it was held to (0: none).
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
    score_threshold: float | None = None
    confidence_threshold: float = 0.0

    @property
    def ranking(self) -> list[ExpertId]:
        """Expert ids, best first."""
        return list(self.scores)

    @property
    def top_score(self) -> float:
        """The best native score over the experts in the record: what ``score_threshold`` is compared with."""
        return max(self.scores.values())

    @property
    def outcome(self) -> str:
        """``"routed"`` (the best expert runs), ``"fallback"`` (abstained, the pool's fallback runs) or
        ``"refused"`` (abstained with no fallback: the engine and the server refuse the episode)."""
        if not self.abstained:
            return "routed"
        return "fallback" if "fallback" in self.flags else "refused"

    @property
    def served_id(self) -> ExpertId | None:
        """The expert that runs: ``expert_id``, or None when the decision is refused."""
        return None if self.outcome == "refused" else self.expert_id

    @property
    def reason(self) -> str | None:
        """Why the decision abstained, with the number that decided and its threshold (None: it did not)."""
        if not self.abstained:
            return None
        why = []
        if "out-of-scope" in self.flags and self.score_threshold is not None:
            why.append(f"out of scope: best score {self.top_score:.4f} is below the calibrated threshold "
                       f"{self.score_threshold:.4f}")
        if "low-confidence" in self.flags:
            why.append(f"low confidence: {self.confidence:.3f} is below the confidence threshold "
                       f"{self.confidence_threshold:.3f}")
        return "; ".join(why) or "abstained"

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (the CLI's ``--json`` output); ``expert`` is the chosen expert id."""
        d = asdict(self)
        d["expert"] = d.pop("expert_id")
        d["flags"] = list(self.flags)
        return d
