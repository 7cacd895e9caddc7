"""Routing evaluation: routing is multi-class classification, scored by macro-F1 (as in the paper).

``evaluate_routing`` drives the router exactly as deployment does (one instruction per call, so
the latencies are the per-query latencies a robot sees) and returns a ``RoutingResult``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from moira.tasks import TaskItem
from moira.errors import InputError
from moira.routers.base import Router
from moira.types import RouteDecision
from moira.benchmarks.plotting import pyplot, save_figure
from moira.benchmarks.stats import macro_f1_task_bootstrap


class ExpertScore(BaseModel):
    precision: float
    recall: float
    f1: float
    support: int


class Confusion(BaseModel):
    # Row = true expert, column = predicted expert, both in ``labels`` order.
    labels: list[str]
    matrix: list[list[int]]


class Latency(BaseModel):
    p50: float
    p95: float
    mean: float


class RoutingRow(BaseModel):
    instruction: str
    expert: str
    predicted: str
    task: str | None
    variant: str
    confidence: float
    abstained: bool
    flags: list[str]
    # How the instruction is said (``moira.tasks.STYLES``), None where the task set does not say.
    style: str | None = None


class StyleScore(BaseModel):
    """Routing figures of the rows of one style."""

    n: int
    # Macro-F1 over the experts that occur as ground truth among these rows (the router's own pick).
    macro_f1: float
    accuracy: float
    # Rows abstained on (in-scope rows: lower is better), and their share of n.
    abstained: int
    abstained_share: float


class RoutingResult(BaseModel):
    """One routing evaluation: the metrics, and every row they come from."""

    router: str
    pool: str
    tasks: str
    leave_one_out: bool
    n: int
    macro_f1: float
    # 95% percentile bootstrap interval of macro_f1, tasks resampled within each expert
    # (``moira.benchmarks.stats.macro_f1_task_bootstrap``); None when not computed.
    macro_f1_ci: tuple[float, float] | None = None
    accuracy: float
    abstained: int
    per_expert: dict[str, ExpertScore]
    confusion: Confusion
    latency_ms: Latency
    rows: list[RoutingRow]
    # Style → the figures of its rows, in ``STYLES`` order; empty when no row has a style.
    by_style: dict[str, StyleScore] = {}
    config: dict[str, Any] = {}


def style_scores(rows: Sequence[RoutingRow], labels: Sequence[str]) -> dict[str, StyleScore]:
    """Style → macro-F1, accuracy and abstention of the rows of that style (``STYLES`` order; rows
    without a style are in none). Each style's macro-F1 averages over the experts its rows hold."""
    from moira.tasks import STYLES

    out: dict[str, StyleScore] = {}
    for style in STYLES:
        sub = [r for r in rows if r.style == style]
        if not sub:
            continue
        macro, acc, _, _ = metrics([r.expert for r in sub], [r.predicted for r in sub], labels)
        k = sum(r.abstained for r in sub)
        out[style] = StyleScore(n=len(sub), macro_f1=macro, accuracy=acc, abstained=k, abstained_share=k / len(sub))
    return out


def metrics(
    y_true: Sequence[str], y_pred: Sequence[str], labels: Sequence[str]
) -> tuple[float, float, dict[str, ExpertScore], Confusion]:
    """(macro-F1, accuracy, per-expert scores, confusion) over the pool's ``labels``.

    Macro-F1 averages over the experts that occur as ground truth; a wrongly predicted expert
    still costs precision. Undefined precision/recall (no predictions / no support) count as 0.
    """
    from sklearn.metrics import confusion_matrix, precision_recall_fscore_support

    labels = list(labels)
    present = [lab for lab in labels if lab in set(y_true)]
    p, r, f, s = precision_recall_fscore_support(
        y_true, y_pred, labels=labels, zero_division=0.0
    )
    per = {
        lab: ExpertScore(precision=float(p[i]), recall=float(r[i]), f1=float(f[i]), support=int(s[i]))
        for i, lab in enumerate(labels)
    }
    macro = float(np.mean([per[lab].f1 for lab in present])) if present else 0.0
    acc = float(np.mean([a == b for a, b in zip(y_true, y_pred, strict=True)])) if y_true else 0.0
    cm = confusion_matrix(y_true, y_pred, labels=labels)
    return macro, acc, per, Confusion(labels=labels, matrix=cm.astype(int).tolist())


def evaluate_routing(
    router: Router,
    items: Sequence[TaskItem],
    leave_one_out: bool = False,
    tasks_name: str = "",
    progress: bool = True,
    bootstrap: int = 2000,
    batch: bool = False,
) -> RoutingResult:
    """Route every item and score the decisions.

    Args:
        router: any registered router.
        items: instructions with their ground-truth expert.
        leave_one_out: hide each item's own task from the router's examples (an unseen task).
        tasks_name: the task set's name, for the record.
        progress: draw a progress bar (on stderr).
        bootstrap: replicates of the macro-F1 interval, tasks resampled within each expert (0: none).
        batch: route all items in one ``route_batch`` call (the same decisions; each latency is then
            a share of the batch's, not what one robot waits): for grids over many configurations.
    """
    if bootstrap < 0:
        raise InputError(f"bootstrap must be >= 0 replicates, got {bootstrap}")
    if not items:
        raise InputError("the task set is empty: nothing to evaluate")
    if leave_one_out and all(it.task is None for it in items):
        raise InputError("--leave-one-out needs task ids: the task set's rows have no 'task' field")
    decisions: list[RouteDecision] = []
    columns = (TextColumn("[bold]routing[/] {task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    # Progress goes to stderr so that `--json` on stdout stays one clean object.
    with Progress(*columns, disable=not progress, transient=True, console=Console(stderr=True)) as bar:
        job = bar.add_task(router.name, total=len(items))
        if batch:
            decisions = router.route_batch([it.instruction for it in items],
                                           [it.task if leave_one_out else None for it in items])
            bar.advance(job, len(items))
        for it in items if not batch else ():
            decisions.append(router.route(it.instruction, exclude_task=it.task if leave_one_out else None))
            bar.advance(job)
    y_true = [it.expert for it in items]
    # Score the router's own pick: abstaining to a fallback is deployment policy, not a routing error
    # the router made; abstentions are counted separately.
    y_pred = [d.predicted_id for d in decisions]
    macro, acc, per, conf = metrics(y_true, y_pred, router.pool.ids)
    ci = (macro_f1_task_bootstrap(y_true, y_pred, [it.task for it in items], router.pool.ids, n_boot=bootstrap)
          if bootstrap else None)
    lat = np.asarray([d.latency_ms for d in decisions])
    rows = [
        RoutingRow(
            instruction=it.instruction, expert=it.expert, predicted=d.predicted_id, task=it.task,
            variant=it.variant, confidence=d.confidence, abstained=d.abstained, flags=list(d.flags), style=it.style,
        )
        for it, d in zip(items, decisions, strict=True)
    ]
    return RoutingResult(
        router=router.name, pool=router.pool.name, tasks=tasks_name, leave_one_out=leave_one_out,
        n=len(items), macro_f1=macro, macro_f1_ci=ci, accuracy=acc, abstained=sum(d.abstained for d in decisions),
        per_expert=per, confusion=conf,
        latency_ms=Latency(p50=float(np.percentile(lat, 50)), p95=float(np.percentile(lat, 95)), mean=float(lat.mean())),
        rows=rows, by_style=style_scores(rows, router.pool.ids),
    )


def plot_confusion(result: RoutingResult, path: str | Path) -> Path:
    """Draw the confusion matrix (counts, row = true expert) to a PNG."""
    plt = pyplot()

    labels = result.confusion.labels
    m = np.asarray(result.confusion.matrix)
    size = max(5.5, 0.7 * len(labels) + 3.0)
    fig, ax = plt.subplots(figsize=(size, size * 0.85))
    ax.imshow(m, cmap="Blues")
    ax.set_xticks(range(len(labels)), labels, rotation=45, ha="right")
    ax.set_yticks(range(len(labels)), labels)
    ax.set_xlabel("predicted expert")
    ax.set_ylabel("true expert")
    top = m.max() if m.size else 0
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            ax.text(j, i, str(m[i, j]), ha="center", va="center", color="white" if m[i, j] > top / 2 else "black")
    # Router and task set on lines of their own: a cascade's name alone is wider than a small matrix.
    ax.set_title(f"{result.router}\non {result.pool} ({result.tasks}{', LOO' if result.leave_one_out else ''})\n"
                 f"macro-F1 {result.macro_f1:.3f}, n={result.n}", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)


# -- out-of-scope evaluation --------------------------------------------------------------------
class OODRow(BaseModel):
    instruction: str
    # The true expert, or None for an out-of-scope row.
    expert: str | None
    kind: str
    # The best expert's native score (what calibrated abstention thresholds).
    support: float
    confidence: float
    abstained: bool
    predicted: str
    # How an in-scope row is said (``moira.tasks.STYLES``; None for out-of-scope rows or unstyled sets).
    style: str | None = None


class OODResult(BaseModel):
    """Abstention on out-of-scope rows against in-scope rows, for one router."""

    router: str
    pool: str
    tasks: str
    ood: str
    split: str
    score_threshold: float | None
    n_in: int
    n_out: int
    # Share of out-of-scope rows abstained on (higher is better).
    out_abstained: float
    # Share of in-scope rows abstained on (lower is better; calibration aims at <= alpha).
    in_abstained: float
    # AUROC of the best score, in-scope = positive class (1.0: a threshold separates them perfectly).
    auroc: float
    # Same, with the softmax confidence instead (what the router thresholded before calibration).
    auroc_confidence: float
    out_abstained_by_kind: dict[str, float]
    rows: list[OODRow]
    # Share of in-scope rows abstained on, per style (``STYLES`` order; empty when no row has one).
    in_abstained_by_style: dict[str, float] = {}
    config: dict[str, Any] = {}


def _support(d: RouteDecision) -> float:
    vals = [v for v in d.scores.values() if np.isfinite(v)]
    return float(max(vals)) if vals else float("-inf")


def evaluate_ood(
    router: Router,
    items: Sequence[TaskItem],
    ood: Sequence[Any],
    tasks_name: str = "",
    ood_name: str = "",
    split: str = "all",
    progress: bool = True,
    batch: bool = False,
) -> OODResult:
    """Route in-scope ``items`` and out-of-scope rows (``OutOfScopeItem``) and score abstention.

    Args:
        router: any registered router (its abstention as configured: calibrated by default).
        items: in-scope rows with their true expert.
        ood: out-of-scope rows (``moira.tasks.splits.load_out_of_scope``).
        batch: route every row in one ``route_batch`` call (the same decisions).
    """
    from sklearn.metrics import roc_auc_score

    if not items or not ood:
        raise InputError("--ood needs in-scope rows and out-of-scope rows, got "
                         f"{len(items)} and {len(ood)}")
    texts = [it.instruction for it in items] + [o.instruction for o in ood]
    decisions: list[RouteDecision] = []
    columns = (TextColumn("[bold]routing[/] {task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, disable=not progress, transient=True, console=Console(stderr=True)) as bar:
        job = bar.add_task(router.name, total=len(texts))
        if batch:
            decisions = router.route_batch(texts)
            bar.advance(job, len(texts))
        for t in texts if not batch else ():
            decisions.append(router.route(t))
            bar.advance(job)
    rows = [OODRow(instruction=it.instruction, expert=it.expert, kind="in-scope", support=_support(d),
                   confidence=d.confidence, abstained=d.abstained, predicted=d.predicted_id, style=it.style)
            for it, d in zip(items, decisions, strict=False)]
    rows += [OODRow(instruction=o.instruction, expert=None, kind=o.kind, support=_support(d),
                    confidence=d.confidence, abstained=d.abstained, predicted=d.predicted_id)
             for o, d in zip(ood, decisions[len(items):], strict=True)]
    y = [1] * len(items) + [0] * len(ood)
    sup = np.nan_to_num(np.asarray([r.support for r in rows]), neginf=-1e9)
    conf = np.asarray([r.confidence for r in rows])
    out_rows = rows[len(items):]
    kinds = sorted({r.kind for r in out_rows})
    from moira.tasks import STYLES

    in_rows = rows[: len(items)]
    by_style = {s: float(np.mean([r.abstained for r in in_rows if r.style == s])) for s in STYLES
                if any(r.style == s for r in in_rows)}
    return OODResult(
        router=router.name, pool=router.pool.name, tasks=tasks_name, ood=ood_name, split=split,
        score_threshold=getattr(router, "score_threshold", None), n_in=len(items), n_out=len(ood),
        out_abstained=float(np.mean([r.abstained for r in out_rows])),
        in_abstained=float(np.mean([r.abstained for r in rows[: len(items)]])),
        auroc=float(roc_auc_score(y, sup)), auroc_confidence=float(roc_auc_score(y, conf)),
        out_abstained_by_kind={k: float(np.mean([r.abstained for r in out_rows if r.kind == k])) for k in kinds},
        rows=rows, in_abstained_by_style=by_style,
    )


def plot_ood(result: OODResult, path: str | Path) -> Path:
    """Histogram of the best score, in-scope against out-of-scope rows, with the threshold."""
    plt = pyplot()

    fin = [r.support for r in result.rows if np.isfinite(r.support)]
    lo, hi = (min(fin), max(fin)) if fin else (0.0, 1.0)
    bins = np.linspace(lo, hi, 30)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist([r.support for r in result.rows if r.expert is not None], bins=bins, alpha=0.6, label=f"in-scope (n={result.n_in})")
    ax.hist([r.support for r in result.rows if r.expert is None], bins=bins, alpha=0.6, label=f"out-of-scope (n={result.n_out})")
    if result.score_threshold is not None:
        ax.axvline(result.score_threshold, color="black", linestyle="--", label=f"threshold {result.score_threshold:.3f}")
    ax.set_xlabel("best expert's score")
    ax.set_ylabel("instructions")
    ax.set_title(f"{result.router} on {result.pool} ({result.split} half)\n"
                 f"out-of-scope abstained {result.out_abstained:.0%}, in-scope abstained {result.in_abstained:.0%}, "
                 f"AUROC {result.auroc:.3f}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)
