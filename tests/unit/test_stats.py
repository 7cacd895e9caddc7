"""Wilson intervals, Fisher's exact test and Welch's t-test helpers."""

import pytest

from moira.benchmarks.stats import fisher_exact_p, welch_t_p, wilson_interval
from moira.errors import InputError


def test_wilson_known_value_and_edges():
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert wilson_interval(0, 10)[0] == 0.0
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(InputError):
        wilson_interval(3, 2)


def test_fisher_detects_a_large_difference_and_not_a_null_one():
    assert fisher_exact_p(45, 50, 20, 50) < 0.001
    assert fisher_exact_p(25, 50, 25, 50) == pytest.approx(1.0)
    assert fisher_exact_p(0, 0, 3, 5) == 1.0


def test_welch():
    assert welch_t_p([0.1, 0.11, 0.09, 0.1], [0.5, 0.52, 0.49, 0.51]) < 1e-4
    assert welch_t_p([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) == pytest.approx(1.0)
    assert welch_t_p([1.0], [2.0, 3.0]) == 1.0


# -- paired statistics (the Meta-World benchmark's) --------------------------------------------------
import numpy as np

from moira.benchmarks.stats import cluster_bootstrap_ci, cmh_p, holm, mcnemar_exact_p, paired_signed_rank_p


def test_exact_mcnemar_known_values():
    # b=9, c=2: two-sided binomial p = 2 * P(X <= 2 | n=11, 1/2) = 2 * (1 + 11 + 55) / 2048.
    assert mcnemar_exact_p(9, 2) == pytest.approx(134 / 2048)
    assert mcnemar_exact_p(2, 9) == pytest.approx(134 / 2048)
    assert mcnemar_exact_p(0, 0) == 1.0
    assert mcnemar_exact_p(5, 5) == pytest.approx(1.0)
    # Agresti's presidential-approval table (794, 150 / 86, 570): statsmodels' exact McNemar agrees.
    from statsmodels.stats.contingency_tables import mcnemar

    assert mcnemar_exact_p(150, 86) == pytest.approx(mcnemar([[794, 150], [86, 570]], exact=True).pvalue)
    with pytest.raises(InputError):
        mcnemar_exact_p(-1, 2)


def test_cmh_matches_the_textbook_formula():
    from scipy.stats import chi2

    tables = np.array([[[5, 3], [2, 6]], [[4, 4], [1, 7]], [[6, 1], [3, 4]]], dtype=float)
    # Mantel-Haenszel (1959), no continuity correction: sum(a - E a)^2 / sum Var a, chi-square 1 df.
    a = tables[:, 0, 0]
    n1, n2 = tables[:, 0].sum(1), tables[:, 1].sum(1)
    m1, m2 = tables[:, :, 0].sum(1), tables[:, :, 1].sum(1)
    n = n1 + n2
    stat = (a - n1 * m1 / n).sum() ** 2 / (n1 * n2 * m1 * m2 / (n**2 * (n - 1))).sum()
    assert cmh_p(tables.tolist()) == pytest.approx(float(chi2.sf(stat, 1)))
    # Strata with one outcome only carry nothing: adding them changes nothing.
    assert cmh_p(tables.tolist() + [[[4, 0], [4, 0]], [[0, 3], [0, 3]]]) == pytest.approx(cmh_p(tables.tolist()))
    assert cmh_p([[[4, 0], [4, 0]]]) == 1.0


def test_holm_known_values():
    # Sorted 0.01, 0.03, 0.04 -> 3 * 0.01, max(2 * 0.03, .), max(1 * 0.04, 0.06): original order back.
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5, None, 0.01]) == [pytest.approx(0.5), None, pytest.approx(0.02)]
    assert holm([0.9, 0.8]) == pytest.approx([1.0, 1.0])  # 2 * 0.8 capped at 1


def test_signed_rank():
    from scipy.stats import wilcoxon

    a, b = [0.1, 0.3, 0.25, 0.4, 0.2, 0.6], [0.2, 0.35, 0.3, 0.5, 0.1, 0.9]
    assert paired_signed_rank_p(a, b) == pytest.approx(wilcoxon(a, b).pvalue)
    assert paired_signed_rank_p([1.0, 2.0], [1.0, 2.0]) == 1.0
    with pytest.raises(InputError):
        paired_signed_rank_p([1.0], [1.0, 2.0])


def test_cluster_bootstrap_matches_scipy_over_one_seed_and_ignores_episodes_within_a_task():
    from scipy.stats import bootstrap

    rng = np.random.default_rng(3)
    task_means = rng.uniform(0, 1, 12)
    # 20 episodes per task whose mean is the task's: the interval depends on the 12 task means only.
    cells = {(0, f"t{k}"): np.full(20, m) for k, m in enumerate(task_means)}
    lo, hi = cluster_bootstrap_ci(cells, n_boot=20000, seed=1)
    ref = bootstrap((task_means,), np.mean, n_resamples=20000, method="percentile", random_state=2).confidence_interval
    assert lo == pytest.approx(ref.low, abs=0.01) and hi == pytest.approx(ref.high, abs=0.01)
    assert lo < task_means.mean() < hi
    # Identical tasks and seeds: no variation to cover.
    same = {(s, t): [0.25, 0.75] for s in range(3) for t in "abc"}
    assert cluster_bootstrap_ci(same, n_boot=200) == pytest.approx((0.5, 0.5))
    # Seeds that differ widen the interval beyond what their tasks alone give.
    spread = {(s, t): [0.2 * s + 0.01 * i] for s in range(3) for i, t in enumerate("abcd")}
    one = {k: v for k, v in spread.items() if k[0] == 1}
    w_all = np.diff(cluster_bootstrap_ci(spread, n_boot=2000))[0]
    w_one = np.diff(cluster_bootstrap_ci(one, n_boot=2000))[0]
    assert w_all > 5 * w_one


# -- macro-F1 intervals over tasks (routing) --------------------------------------------------------
from moira.benchmarks.routing_eval import metrics  # noqa: E402
from moira.benchmarks.stats import macro_f1_from_confusion, macro_f1_task_bootstrap  # noqa: E402

LABELS = ["a", "b", "c"]


def _routing_set(repeat: int = 1):
    """Four tasks per expert, each routed all right or all wrong, ``repeat`` rows per task."""
    y_true, y_pred, tasks = [], [], []
    wrong = {"a1": "b", "b2": "c", "c0": "a", "c3": "b"}
    for e in LABELS:
        for j in range(4):
            task = f"{e}{j}"
            for _ in range(repeat):
                y_true.append(e), tasks.append(task), y_pred.append(wrong.get(task, e))
    return y_true, y_pred, tasks


def test_macro_f1_from_confusion_matches_the_routing_metrics():
    rng = np.random.default_rng(3)
    for _ in range(20):
        y_true = rng.choice(LABELS[:2], 30).tolist()  # "c" never true: it only costs precision
        y_pred = rng.choice(LABELS, 30).tolist()
        macro, _, _, conf = metrics(y_true, y_pred, LABELS)
        assert macro_f1_from_confusion(np.asarray(conf.matrix)) == pytest.approx(macro)


def test_task_bootstrap_brackets_the_estimate_and_is_reproducible():
    y_true, y_pred, tasks = _routing_set()
    macro = metrics(y_true, y_pred, LABELS)[0]
    lo, hi = macro_f1_task_bootstrap(y_true, y_pred, tasks, LABELS, n_boot=4000, seed=1)
    assert lo < macro < hi and 0 <= lo and hi <= 1
    assert (lo, hi) == macro_f1_task_bootstrap(y_true, y_pred, tasks, LABELS, n_boot=4000, seed=1)
    # All right: every replicate is 1.
    assert macro_f1_task_bootstrap(y_true, y_true, tasks, LABELS, n_boot=200) == (1.0, 1.0)


def test_task_bootstrap_resamples_tasks_not_rows():
    # More rephrasings of the same tasks are not more evidence: the interval does not narrow
    # (a row-level bootstrap would shrink it by about sqrt(10)).
    one = macro_f1_task_bootstrap(*_routing_set(1), LABELS, n_boot=2000, seed=0)
    ten = macro_f1_task_bootstrap(*_routing_set(10), LABELS, n_boot=2000, seed=0)
    assert ten == pytest.approx(one)
    assert one[1] - one[0] > 0.2
    # Rows without a task are their own clusters: ten of them per wrong task do narrow it.
    y_true, y_pred, _ = _routing_set(10)
    rows = macro_f1_task_bootstrap(y_true, y_pred, [None] * len(y_true), LABELS, n_boot=2000, seed=0)
    assert rows[1] - rows[0] < (one[1] - one[0]) / 2


def test_task_bootstrap_refuses_bad_input():
    y_true, y_pred, tasks = _routing_set()
    with pytest.raises(InputError, match="task ids"):
        macro_f1_task_bootstrap(y_true, y_pred, tasks[:-1], LABELS)
    with pytest.raises(InputError, match=r"\['z'\]"):
        macro_f1_task_bootstrap(y_true, [*y_pred[:-1], "z"], tasks, LABELS)
    with pytest.raises(InputError, match="n_boot"):
        macro_f1_task_bootstrap(y_true, y_pred, tasks, LABELS, n_boot=0)
    assert np.isnan(macro_f1_task_bootstrap([], [], [], LABELS)).all()
    # Bad settings are refused even with no rows (they are the caller's error, not the data's).
    with pytest.raises(InputError, match="n_boot"):
        macro_f1_task_bootstrap([], [], [], LABELS, n_boot=0)
    with pytest.raises(InputError, match="confidence"):
        macro_f1_task_bootstrap([], [], [], LABELS, confidence=1.5)
    with pytest.raises(InputError, match="got 12 true labels, 11 predictions and 12 task ids"):
        macro_f1_task_bootstrap(y_true, y_pred[:-1], tasks, LABELS)


def _reference_task_bootstrap(y_true, y_pred, tasks, labels, n_boot, confidence, seed):
    """A plain loop: per replicate, gather the rows of the tasks drawn for each true expert and score
    them with ``metrics``. It draws as the implementation does (experts in sorted order, an expert's
    tasks in first-seen order, one ``integers(0, C, (n_boot, C))`` per expert), so the two must agree
    to rounding; everything after the draws is independent of it."""
    stats = [metrics([y_true[i] for i in p], [y_pred[i] for i in p], labels)[0]
             for p in _reference_picks(y_true, tasks, n_boot, seed)]
    alpha = (1 - confidence) / 2
    return float(np.quantile(stats, alpha)), float(np.quantile(stats, 1 - alpha))


def _reference_picks(y_true, tasks, n_boot, seed):
    """The rows of each replicate: every true expert's tasks drawn with replacement, as many as it has."""
    rng = np.random.default_rng(seed)
    groups: dict[str, dict[object, list[int]]] = {}
    for r, (t, task) in enumerate(zip(y_true, tasks, strict=True)):
        groups.setdefault(t, {}).setdefault(("row", r) if task is None else ("task", task), []).append(r)
    picks: list[list[int]] = [[] for _ in range(n_boot)]
    for t in sorted(groups):
        members = list(groups[t].values())
        draws = rng.integers(0, len(members), (n_boot, len(members)))
        for b in range(n_boot):
            for g in draws[b]:
                picks[b].extend(members[g])
    return picks


def _uneven_set(seed=7):
    """Uneven tasks, rows without a task, and "d" predicted but never true (it is not averaged)."""
    rng = np.random.default_rng(seed)
    labels = ["a", "b", "c", "d"]
    y_true, y_pred, tasks = [], [], []
    for e in labels[:3]:
        for j in range(5):
            for _ in range(int(rng.integers(1, 4))):
                y_true.append(e), tasks.append(None if j == 4 else f"{e}{j}")
                y_pred.append(e if rng.random() < 0.7 else str(rng.choice(labels)))
    return y_true, y_pred, tasks, labels


def test_task_bootstrap_matches_a_plain_loop_scored_with_the_routing_metrics():
    y_true, y_pred, tasks, labels = _uneven_set()
    for confidence in (0.95, 0.8):
        got = macro_f1_task_bootstrap(y_true, y_pred, tasks, labels, n_boot=300, confidence=confidence, seed=4)
        want = _reference_task_bootstrap(y_true, y_pred, tasks, labels, 300, confidence, 4)
        assert got == pytest.approx(want, abs=1e-12)
        assert got[0] < got[1]


def test_task_bootstrap_keeps_every_expert_and_its_number_of_tasks():
    # One task per true expert: a stratified replicate redraws that task, so every replicate is the
    # set itself and the interval collapses onto the estimate (pooling the tasks across experts would
    # drop and double experts). "d" is predicted but never true: it costs recall, it is not averaged.
    y_true = ["a", "a", "a", "b", "b", "c", "c"]
    y_pred = ["a", "a", "a", "b", "d", "a", "c"]
    tasks = ["a0", "a0", "a0", "b0", "b0", "c0", "c0"]
    macro = metrics(y_true, y_pred, ["a", "b", "c", "d"])[0]
    assert macro_f1_task_bootstrap(y_true, y_pred, tasks, ["a", "b", "c", "d"], n_boot=500) == pytest.approx((macro, macro))


def test_task_bootstrap_treats_a_row_without_a_task_as_its_own_task():
    y_true, y_pred, _ = _routing_set(3)
    none = macro_f1_task_bootstrap(y_true, y_pred, [None] * len(y_true), LABELS, n_boot=500, seed=2)
    own = macro_f1_task_bootstrap(y_true, y_pred, [f"row{i}" for i in range(len(y_true))], LABELS, n_boot=500, seed=2)
    assert none == own and none[0] < none[1]


def test_difference_bootstrap_is_paired_over_the_same_tasks():
    from moira.benchmarks.stats import macro_f1_difference_bootstrap

    y_true, pred_b, tasks = _routing_set(2)
    # A fixes one of B's wrong tasks and is otherwise B: a better router on every replicate.
    pred_a = [t if task == "a1" else p for t, p, task in zip(y_true, pred_b, tasks)]
    delta, lo, hi = macro_f1_difference_bootstrap(y_true, pred_a, pred_b, tasks, LABELS, n_boot=2000)
    assert delta == pytest.approx(metrics(y_true, pred_a, LABELS)[0] - metrics(y_true, pred_b, LABELS)[0])
    assert delta > 0 and 0 <= lo <= delta <= hi
    # Drawn independently, the two intervals overlap widely: pairing is what makes the gain visible.
    ia = macro_f1_task_bootstrap(y_true, pred_a, tasks, LABELS, n_boot=2000)
    ib = macro_f1_task_bootstrap(y_true, pred_b, tasks, LABELS, n_boot=2000)
    assert ia[0] < ib[1]
    # B better: the sign flips; the same router twice: exactly zero.
    assert macro_f1_difference_bootstrap(y_true, pred_b, pred_a, tasks, LABELS)[0] == pytest.approx(-delta)
    assert macro_f1_difference_bootstrap(y_true, pred_b, pred_b, tasks, LABELS) == (0.0, 0.0, 0.0)


def test_difference_bootstrap_refuses_bad_input():
    from moira.benchmarks.stats import macro_f1_difference_bootstrap

    y_true, y_pred, tasks = _routing_set()
    with pytest.raises(InputError, match="at least one row"):
        macro_f1_difference_bootstrap([], [], [], [], LABELS)
    with pytest.raises(InputError, match="predictions"):
        macro_f1_difference_bootstrap(y_true, y_pred, y_pred[:-1], tasks, LABELS)
    with pytest.raises(InputError, match=r"\['z'\]"):
        macro_f1_difference_bootstrap(y_true, y_pred, [*y_pred[:-1], "z"], tasks, LABELS)


def test_difference_bootstrap_matches_a_plain_loop_over_the_same_task_draws():
    # Both routers scored with ``metrics`` on the rows of the same replicate (tasks drawn within each
    # true expert); an implementation that drew A and B apart, resampled rows or pooled the experts,
    # or ignored seed or confidence, would not agree with it.
    from moira.benchmarks.stats import macro_f1_difference_bootstrap

    y_true, pred_a, tasks, labels = _uneven_set()
    rng = np.random.default_rng(8)
    pred_b = [t if rng.random() < 0.6 else str(rng.choice(labels)) for t in y_true]
    for confidence, seed in ((0.95, 4), (0.8, 5)):
        picks = _reference_picks(y_true, tasks, 300, seed)
        stats = [metrics([y_true[i] for i in p], [pred_a[i] for i in p], labels)[0]
                 - metrics([y_true[i] for i in p], [pred_b[i] for i in p], labels)[0] for p in picks]
        alpha = (1 - confidence) / 2
        want = (metrics(y_true, pred_a, labels)[0] - metrics(y_true, pred_b, labels)[0],
                float(np.quantile(stats, alpha)), float(np.quantile(stats, 1 - alpha)))
        got = macro_f1_difference_bootstrap(y_true, pred_a, pred_b, tasks, labels, n_boot=300, confidence=confidence, seed=seed)
        assert got == pytest.approx(want, abs=1e-12)
        assert got[1] < got[2]
