"""How ``moira route`` shows a decision: what runs (or why nothing does) first, then the ranking."""

from __future__ import annotations

from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from moira.types import RouteDecision


def decision_json(d: RouteDecision) -> dict[str, Any]:
    """The ``--json`` record: ``expert`` is the expert that runs (the fallback after an abstention, or
    null when the decision is refused), ``predicted_id`` the best-scoring one, ``outcome`` one of
    routed | fallback | refused, ``reason`` why it abstained (null when it did not)."""
    return {**d.to_dict(), "expert": d.served_id, "outcome": d.outcome, "reason": d.reason,
            "top_score": d.top_score}


def headline(d: RouteDecision) -> str:
    """One line (rich markup) that says what happens to the instruction."""
    best = escape(d.predicted_id)
    if d.outcome == "routed":
        thr = "no calibrated threshold" if d.score_threshold is None else f"calibrated threshold {d.score_threshold:.4f}"
        return (f"[bold green]→ {escape(d.expert_id)}[/]  confidence {d.confidence:.3f}, best score "
                f"{d.top_score:.4f} ({thr})")
    kind = "OUT OF SCOPE" if "out-of-scope" in d.flags else "ABSTAINED"
    if d.outcome == "fallback":
        return (f"[bold yellow]{kind} → fallback {escape(d.expert_id)}[/]  (best-scoring expert {best} is not served)")
    return (f"[bold red]{kind} → refused[/]: the pool has no fallback expert, so the engine and the server refuse "
            f"this episode (best-scoring expert {best} is not served)")


def print_decision(d: RouteDecision, con: Console | None = None, rows: int = 10) -> None:
    """The headline, the reason of an abstention, the ranking (``rows`` best) and the router line."""
    con = con or Console()
    con.print(headline(d), soft_wrap=True, highlight=False)
    if d.reason:
        con.print(f"  {escape(d.reason)}", soft_wrap=True, highlight=False)
    t = Table(title=None)
    for col, just in (("expert", "left"), ("score", "right"), ("probability", "right"), ("", "left")):
        t.add_column(col, justify=just)  # type: ignore[arg-type]
    for eid, s in list(d.scores.items())[:rows]:
        t.add_row(escape(eid), f"{s:.4f}", f"{d.probabilities[eid]:.3f}", _note(d, eid))
    con.print(t)
    extra = f"  flags {', '.join(d.flags)}" if d.flags else ""
    con.print(f"router {escape(d.router)}  latency {d.latency_ms:.1f} ms{escape(extra)}", soft_wrap=True,
              highlight=False)


def _note(d: RouteDecision, eid: str) -> str:
    best, served = eid == d.predicted_id, eid == d.served_id
    if d.outcome == "routed":
        return "served" if served else ""
    if best and served:
        return "best, served as the fallback"
    return "best, not served" if best else "fallback, served" if served else ""
