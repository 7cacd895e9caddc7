"""Statistics helpers for benchmark reports.

The paper's tests (Fisher for success, Welch for MSE) assume independent samples; when every method
runs the same (task, start state) episodes the outcomes are paired, so the Meta-World benchmark uses
the paired ones: exact McNemar on discordant pairs, Cochran-Mantel-Haenszel stratified by task,
Wilcoxon signed-rank for a continuous paired measure, Holm's correction across families, and a
bootstrap over tasks (and training seeds) for intervals.

Usage::

    lo, hi = wilson_interval(successes=42, trials=50)
    p = fisher_exact_p(42, 50, 30, 50)                 # two-sided
    p = welch_t_p([0.1, 0.2, 0.15], [0.4, 0.5, 0.3])  # two-sided
    p = mcnemar_exact_p(b=9, c=2)                      # pairs won by A only / by B only
    p = cmh_p([[[5, 3], [2, 6]], [[4, 4], [1, 7]]])    # 2x2 tables, one per task
    adjusted = holm([0.01, 0.04, 0.03])
    lo, hi = cluster_bootstrap_ci({(seed, task): per_episode_values, ...})
    lo, hi = macro_f1_task_bootstrap(y_true, y_pred, tasks, labels)  # routing: tasks resampled per expert
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from moira.errors import InputError

__all__ = ["cluster_bootstrap_ci", "cmh_p", "fisher_exact_p", "holm", "macro_f1_difference_bootstrap",
           "macro_f1_from_confusion", "macro_f1_task_bootstrap", "mcnemar_exact_p", "paired_signed_rank_p",
           "wilson_interval", "welch_t_p"]


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion; (0, 1) when there are no trials."""
    if trials < 0 or successes < 0 or successes > trials:
        raise InputError(f"need 0 <= successes <= trials, got {successes}/{trials}")
    if not 0 < confidence < 1:
        raise InputError(f"confidence must be in (0, 1), got {confidence}")
    if trials == 0:
        return 0.0, 1.0
    from scipy.stats import norm

    z = float(norm.ppf(0.5 + confidence / 2))
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def fisher_exact_p(s1: int, n1: int, s2: int, n2: int, alternative: str = "two-sided") -> float:
    """Fisher's exact test on two success counts (``s1`` of ``n1`` vs ``s2`` of ``n2``)."""
    for s, n in ((s1, n1), (s2, n2)):
        if n < 0 or s < 0 or s > n:
            raise InputError(f"need 0 <= successes <= trials, got {s}/{n}")
    if n1 == 0 or n2 == 0:
        return 1.0
    from scipy.stats import fisher_exact

    return float(fisher_exact([[s1, n1 - s1], [s2, n2 - s2]], alternative=alternative).pvalue)


def welch_t_p(a: Sequence[float], b: Sequence[float]) -> float:
    """Two-sided Welch's t-test p-value; 1.0 when either side has fewer than two values or no variance."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if len(x) < 2 or len(y) < 2:
        return 1.0
    if np.var(x) == 0 and np.var(y) == 0:
        return 1.0 if np.mean(x) == np.mean(y) else 0.0
    from scipy.stats import ttest_ind

    return float(ttest_ind(x, y, equal_var=False).pvalue)


def mcnemar_exact_p(b: int, c: int) -> float:
    """Exact (binomial) McNemar test: ``b`` pairs where only A succeeded, ``c`` where only B did.

    Two-sided ``binomtest(b, b + c, 0.5)``; 1.0 when there are no discordant pairs.
    """
    if b < 0 or c < 0:
        raise InputError(f"discordant counts must be >= 0, got b={b}, c={c}")
    if b + c == 0:
        return 1.0
    from scipy.stats import binomtest

    return float(binomtest(int(b), int(b + c), 0.5).pvalue)


def cmh_p(tables: Sequence[Sequence[Sequence[int]]], correction: bool = False) -> float:
    """Cochran-Mantel-Haenszel test of a common odds ratio of 1 over 2x2 tables (one per stratum).

    Each table is ``[[a_success, a_failure], [b_success, b_failure]]``. Strata with a constant
    outcome or one empty row carry no information and are dropped; 1.0 when none is left.
    """
    arr = np.asarray(tables, dtype=np.float64).reshape(-1, 2, 2)
    if (arr < 0).any():
        raise InputError("CMH tables must hold counts >= 0")
    keep = (arr.sum(axis=1) > 0).all(axis=1) & (arr.sum(axis=2) > 0).all(axis=1)
    arr = arr[keep]
    if len(arr) == 0:
        return 1.0
    from statsmodels.stats.contingency_tables import StratifiedTable

    res = StratifiedTable(np.moveaxis(arr, 0, -1)).test_null_odds(correction=correction)
    p = float(res.pvalue)
    return 1.0 if not np.isfinite(p) else p


def holm(pvalues: Sequence[float | None]) -> list[float | None]:
    """Holm's step-down adjusted p-values (family-wise error), ``None`` entries kept as ``None``."""
    idx = [i for i, p in enumerate(pvalues) if p is not None]
    out: list[float | None] = list(pvalues)
    if not idx:
        return out
    from statsmodels.stats.multitest import multipletests

    adj = multipletests([float(pvalues[i]) for i in idx], method="holm")[1]  # type: ignore[arg-type]
    for i, p in zip(idx, adj, strict=True):
        out[i] = float(p)
    return out


def paired_signed_rank_p(a: Sequence[float], b: Sequence[float]) -> float:
    """Two-sided Wilcoxon signed-rank test on pairs ``(a[i], b[i])``; 1.0 when every difference is 0."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.shape != y.shape:
        raise InputError(f"paired samples need equal lengths, got {len(x)} and {len(y)}")
    d = x - y
    if len(d) == 0 or not np.any(d != 0):
        return 1.0
    from scipy.stats import wilcoxon

    return float(wilcoxon(x, y).pvalue)


def cluster_bootstrap_ci(
    cells: dict[tuple[object, object], Sequence[float]], n_boot: int = 2000, confidence: float = 0.95, seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean over clusters, resampling seeds and tasks, not episodes.

    ``cells`` maps ``(seed, task)`` to that cell's per-episode values (a success indicator, a
    paired difference). The statistic is the mean of the cell means (each task weighs the same).
    Each replicate draws training seeds with replacement, then, within each drawn seed, its tasks
    with replacement: the interval covers task-to-task and seed-to-seed variation, which pooled
    episodes would hide.
    """
    if not cells:
        return float("nan"), float("nan")
    if not 0 < confidence < 1 or n_boot < 1:
        raise InputError(f"need 0 < confidence < 1 and n_boot >= 1, got {confidence}, {n_boot}")
    by_seed: dict[object, list[float]] = {}
    for (s, _t), v in cells.items():
        by_seed.setdefault(s, []).append(float(np.mean(v)))
    seeds = sorted(by_seed, key=str)
    means = [np.asarray(by_seed[s]) for s in seeds]
    rng = np.random.default_rng(seed)
    S = len(seeds)
    picked = rng.integers(0, S, (n_boot, S))  # (B, S) seeds drawn per replicate
    total = np.zeros(n_boot)
    count = np.zeros(n_boot)
    for i, m in enumerate(means):
        # This seed's tasks resampled for every (replicate, slot); used where the slot drew seed i.
        sums = m[rng.integers(0, len(m), (n_boot, S, len(m)))].sum(axis=-1)  # (B, S)
        hit = picked == i
        total += np.where(hit, sums, 0.0).sum(axis=1)
        count += hit.sum(axis=1) * len(m)
    stats = total / count
    alpha = (1 - confidence) / 2
    return float(np.quantile(stats, alpha)), float(np.quantile(stats, 1 - alpha))


def macro_f1_from_confusion(cm: np.ndarray) -> np.ndarray:
    """Macro-F1 of (..., K, K) confusion counts (row = true, column = predicted), averaged over the
    classes that occur as ground truth; an undefined F1 (no prediction and no support) counts as 0,
    as in ``moira.benchmarks.routing_eval.metrics``."""
    cm = np.asarray(cm, dtype=np.float64)
    tp = np.diagonal(cm, axis1=-2, axis2=-1)
    support = cm.sum(axis=-1)
    predicted = cm.sum(axis=-2)
    denom = support + predicted
    f1 = np.divide(2 * tp, denom, out=np.zeros_like(tp), where=denom > 0)
    present = support > 0
    n = present.sum(axis=-1)
    return np.divide((f1 * present).sum(axis=-1), n, out=np.zeros(n.shape), where=n > 0)


def macro_f1_task_bootstrap(
    y_true: Sequence[str], y_pred: Sequence[str], tasks: Sequence[object | None], labels: Sequence[str],
    n_boot: int = 2000, confidence: float = 0.95, seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap interval of routing macro-F1, resampling *tasks*, not rows.

    The rephrasings of one task are routed alike (under leave-one-out they share the hidden task),
    so rows are not independent: each replicate draws, for every true expert, as many of its tasks
    as it has, with replacement, and scores all their rows (a row without a task is its own
    cluster). Each replicate keeps the set's design (every expert, its number of tasks), so the
    interval covers which tasks a set happened to contain. With few tasks per expert (10-15 in the
    routing test halves) the percentile interval is somewhat narrow, and an expert whose tasks were
    all routed right contributes no spread at all (a set with no error gets (1, 1)).

    Raises:
        InputError: inputs of different lengths, a label outside ``labels``, or bad settings.
    """
    _check_settings(n_boot, confidence)
    if not y_true and len(y_pred) == len(tasks) == 0:
        return float("nan"), float("nan")
    stats = macro_f1_from_confusion(_replicate_confusions(_cluster_counts(y_true, [y_pred], tasks, labels), n_boot, seed)[0])
    return _percentiles(stats, confidence)


def macro_f1_difference_bootstrap(
    y_true: Sequence[str], pred_a: Sequence[str], pred_b: Sequence[str], tasks: Sequence[object | None],
    labels: Sequence[str], n_boot: int = 2000, confidence: float = 0.95, seed: int = 0,
) -> tuple[float, float, float]:
    """(Δ, lo, hi): macro-F1 of router A minus router B on the same rows, with a paired percentile
    interval: every replicate draws the same tasks (within each expert, as ``macro_f1_task_bootstrap``)
    for both routers, so what the two share (which tasks the set holds) cancels out of Δ.

    Raises:
        InputError: inputs of different lengths, no rows, a label outside ``labels``, or bad settings.
    """
    _check_settings(n_boot, confidence)
    if not y_true:
        raise InputError("a macro-F1 difference needs at least one row")
    clusters = _cluster_counts(y_true, [pred_a, pred_b], tasks, labels)
    observed = macro_f1_from_confusion(_observed_confusions(clusters))
    conf = _replicate_confusions(clusters, n_boot, seed)
    stats = macro_f1_from_confusion(conf[0]) - macro_f1_from_confusion(conf[1])
    return (float(observed[0] - observed[1]), *_percentiles(stats, confidence))


def _check_settings(n_boot: int, confidence: float) -> None:
    if not 0 < confidence < 1 or n_boot < 1:
        raise InputError(f"need 0 < confidence < 1 and n_boot >= 1, got {confidence}, {n_boot}")


def _percentiles(stats: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = (1 - confidence) / 2
    return float(np.quantile(stats, alpha)), float(np.quantile(stats, 1 - alpha))


#: Each true expert's (row index in the confusion matrix, (C, P, K) prediction counts of its C
#: clusters under each of P prediction lists), experts in sorted order (the order draws are made in).
_Clusters = list[tuple[int, np.ndarray]]


def _cluster_counts(
    y_true: Sequence[str], preds: Sequence[Sequence[str]], tasks: Sequence[object | None], labels: Sequence[str],
) -> _Clusters:
    """The rows grouped into clusters (a task, or a row without one), per true expert."""
    if any(len(p) != len(y_true) for p in preds) or len(tasks) != len(y_true):
        got = " and ".join(str(len(p)) for p in preds)
        raise InputError(f"got {len(y_true)} true labels, {got} predictions and {len(tasks)} task ids")
    index = {lab: i for i, lab in enumerate(labels)}
    unknown = sorted({y for y in [*y_true, *(q for p in preds for q in p)] if y not in index})
    if unknown:
        raise InputError(f"labels {unknown} are not among {list(labels)}")
    K, P = len(labels), len(preds)
    # A cluster fills one row of the confusion matrix, its true expert's: its counts are (P, K).
    by_expert: dict[str, dict[object, np.ndarray]] = {}
    for r, (t, task) in enumerate(zip(y_true, tasks, strict=True)):
        key = ("row", r) if task is None else ("task", task)
        counts = by_expert.setdefault(t, {}).setdefault(key, np.zeros((P, K)))
        for j, p in enumerate(preds):
            counts[j, index[p[r]]] += 1
    return [(index[t], np.stack(list(by_expert[t].values()))) for t in sorted(by_expert)]


def _observed_confusions(clusters: _Clusters) -> np.ndarray:
    """(P, K, K) confusion counts of the rows as they are."""
    _, P, K = clusters[0][1].shape
    total = np.zeros((P, K, K))
    for row, stack in clusters:
        total[:, row, :] += stack.sum(axis=0)
    return total


def _replicate_confusions(clusters: _Clusters, n_boot: int, seed: int) -> np.ndarray:
    """(P, n_boot, K, K) confusion counts of each prediction list over the same task-resampled
    replicates (clusters drawn with replacement within each true expert)."""
    _, P, K = clusters[0][1].shape
    rng = np.random.default_rng(seed)
    total = np.zeros((P, n_boot, K, K))
    for row, stack in clusters:
        C = len(stack)
        draws = rng.integers(0, C, (n_boot, C))
        # How often each replicate drew each cluster, times the cluster's counts: O(n_boot * (C + K))
        # memory, where indexing stack[draws] would hold (n_boot, C, K, K) for a large taskless set.
        times = np.bincount((draws + C * np.arange(n_boot)[:, None]).ravel(), minlength=n_boot * C).reshape(n_boot, C)
        total[:, :, row, :] += np.einsum("bc,cpk->pbk", times, stack)
    return total
