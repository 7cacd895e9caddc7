"""Bench bookkeeping without the simulator: the episode grid, leave-one-out routing, paired analysis and the report."""

import dataclasses

import numpy as np
import pytest

from moira.benchmarks.metaworld_analysis import analyse
from moira.benchmarks.metaworld_bench import (EPISODE_COLUMNS, PROFILES, build_items, eval_tasks, fixed_methods,
                                              instruction_tasks, make_routers, specialists_pool)
from moira.benchmarks.metaworld_report import render_markdown
from moira.experts import load_pool
from moira.testing import hashing_encoder


def test_grid_covers_conditions_and_pairs_rephrasings():
    pool = load_pool("metaworld")
    prof = dataclasses.replace(PROFILES["smoke"], episodes=3)
    items = build_items(pool, prof)
    assert {i.condition for i in items} == {"original", "perturbed", "held_out", "held_out_perturbed"}
    held = {i.task for i in items if i.condition == "held_out"}
    assert held == {t for e in pool for t in e.held_out_tasks}
    per = [i for i in items if i.condition == "perturbed" and i.task == "door-open-v3"]
    # the test half only: one of door-open's two rephrasings, on every episode
    assert len(per) == 3 and len({i.instruction for i in per}) == 1
    # a rephrased episode k has the start state of original episode k (the drop is paired)
    assert sorted(i.episode for i in per) == [0, 1, 2]
    every = [i for i in build_items(pool, dataclasses.replace(prof, rephrasings="all"))
             if i.condition == "perturbed" and i.task == "door-open-v3"]
    assert len({i.instruction for i in every}) == 2  # without the split: both rephrasings, cycled
    assert "mw_generalist" not in specialists_pool(pool).ids
    assert list(fixed_methods(pool)) == ["backbone", "joint", "oracle"]


def test_eval_tasks_are_spread_and_trained_everywhere():
    pool = load_pool("metaworld")
    tasks = eval_tasks([pool], dataclasses.replace(PROFILES["smoke"], tasks_per_family=2))
    assert all(len(ts) == 2 for ts in tasks.values())
    held = {t for e in pool for t in e.held_out_tasks}
    assert not held & {t for ts in tasks.values() for t in ts}
    assert tasks["articulate"][0] == "door-open-v3"


def test_leave_one_out_router_hides_the_tasks_own_examples():
    pool = load_pool("metaworld")
    enc = hashing_encoder(384)
    routers = make_routers(pool, [("embedding", {"descriptions": "examples"}),
                                  ("embedding", {"descriptions": "examples", "leave_one_out": True})], encoder=enc)
    plain, loo = routers["embedding/examples"], routers["embedding/examples-loo"]
    s = "open the door by pulling its handle"
    assert instruction_tasks()[s] == "door-open-v3"
    # the wrapper routes as route(exclude_task=<the instruction's task>) does, and that hides the
    # example equal to the instruction (the plain router's best match)
    want = plain.route(s, exclude_task="door-open-v3")
    got = loo.route_batch([s])[0]
    assert got.predicted_id == want.predicted_id and got.scores == pytest.approx(want.scores)
    assert got.scores != pytest.approx(plain.route(s).scores)


def _results(outcomes: dict[tuple[str, str], list[int]]) -> dict:
    """Synthetic episodes: (condition, method) → successes over 2 seeds x 2 tasks x 5 episodes."""
    rows = []
    for (cond, m), succ in outcomes.items():
        k = 0
        for seed in ("s1", "s2"):
            for task, fam in (("door-open-v3", "articulate"), ("reach-v3", "push")):
                for ep in range(5):
                    rows.append([seed, cond, m, task, fam, ep, "x", False, bool(succ[k]), 100 if succ[k] else 500, False])
                    k += 1
    methods = list(dict.fromkeys(m for _, m in outcomes))
    return {"episodes": {"columns": list(EPISODE_COLUMNS), "rows": rows},
            "config": {"methods": methods, "profile": {"bootstrap": 300, "success_within": 150}}, "offline": {}}


def test_paired_analysis_counts_discordant_pairs_and_tests_the_drop():
    a = [1] * 20
    b = [1] * 10 + [0] * 10
    res = analyse(_results({("original", "joint-compute"): b, ("original", "oracle"): a, ("perturbed", "oracle"): b}))
    comp = {(r["comparator"], r["method"], r["family"]): r for r in res["comparisons"]}
    r = comp[("joint-compute", "oracle", "all")]
    assert (r["a_only"], r["b_only"], r["pairs"]) == (10, 0, 20)
    assert r["p_mcnemar"] == pytest.approx(2 * 0.5**10)
    assert r["diff"] == pytest.approx(0.5)
    # Holm over the two families present
    fam = [comp[("joint-compute", "oracle", f)] for f in ("articulate", "push")]
    ps = sorted(x["p_mcnemar"] for x in fam)
    assert sorted(x["p_holm"] for x in fam) == pytest.approx([min(1, 2 * ps[0]), max(min(1, 2 * ps[0]), ps[1])])
    drop = next(d for d in res["drops"] if d["method"] == "oracle")
    assert (drop["a_only"], drop["b_only"]) == (10, 0) and drop["diff"] == pytest.approx(0.5)
    succ = {(x["condition"], x["method"], x["family"]): x for x in res["success"]}
    assert succ[("original", "joint-compute", "all")]["mean"] == pytest.approx(0.5)
    assert succ[("original", "oracle", "all")]["within"]["mean"] == pytest.approx(1.0)
    assert "oracle" in res["findings"] and res["findings"]["oracle"]["comparator"] == "joint-compute"


def test_report_renders_every_table():
    rng = np.random.default_rng(0)
    out = {(c, m): list(rng.integers(0, 2, 20)) for c in ("original", "perturbed", "held_out", "held_out_perturbed")
           for m in ("backbone", "joint", "joint-compute", "oracle", "moira/embedding/simple")}
    results = _results(out)
    results["offline"] = {"horizon": 4, "rows": [[s, sp, m, t, k, float(rng.uniform())] for s in ("s1", "s2")
                                                 for sp in ("trained", "held_out") for m in ("joint", "joint-compute", "oracle")
                                                 for t in ("a", "b") for k in range(3)]}
    results.update(analyse(results))
    results.update({"git_revision": "abc", "episodes_simulated": 3, "timing": {"rollouts_s": 1.0, "total_s": 2.0},
                    "machine": {"cpus": 2}, "budget": {}, "routing": {"embedding/simple": {"s1": {"original": {"macro_f1": 1.0}}}}})
    results["config"].update({"profile": dataclasses.asdict(PROFILES["standard"]), "seeds": ["s1", "s2"], "pools": ["a", "b"],
                              "regime": "multi-lora", "workers": 2, "trained_tasks": {"push": ["reach-v3"]},
                              "held_out": {"s1": ["x"], "s2": ["y"]}})
    md = render_markdown(results)
    for title in ("Table 2", "Table 4", "Table 5", "Table 7", "McNemar", "Holm", "Open-loop", "Findings", "joint-compute"):
        assert title in md, title
    assert "**test half** of the hand-written rephrasings" in md and "noise-selection.json" in md
    old = dict(results, config={**results["config"], "profile": {k: v for k, v in results["config"]["profile"].items()
                                                                 if k != "rephrasings"}})
    assert "no dev / test split" in render_markdown(old)  # results made before the split say so


def _cell_results(cells: dict[tuple[str, str], tuple[list[int], list[int]]]) -> dict:
    """(seed, task) → (oracle successes, joint-compute successes) per episode, original condition."""
    fam = {"door-open-v3": "articulate", "reach-v3": "push"}
    rows = []
    for (seed, task), (a, b) in cells.items():
        for m, succ in (("oracle", a), ("joint-compute", b)):
            for ep, s in enumerate(succ):
                rows.append([seed, "original", m, task, fam[task], ep, "x", False, bool(s), 100 if s else 500, False])
    return {"episodes": {"columns": list(EPISODE_COLUMNS), "rows": rows},
            "config": {"methods": ["joint-compute", "oracle"], "profile": {"bootstrap": 500, "success_within": 150}},
            "offline": {}}


def test_finding_needs_the_seed_and_task_interval_not_only_pooled_mcnemar():
    # Every discordant pair sits in one (seed, task) cell: pooled McNemar p = 2 * 0.5**10 < 0.05, but
    # a bootstrap that draws the other seed twice (1 in 4 replicates) sees no difference, so the
    # interval over seeds and tasks reaches 0 and the verdict must not say "better".
    same = ([1] * 5 + [0] * 5, [1] * 5 + [0] * 5)
    one = analyse(_cell_results({("s1", "door-open-v3"): ([1] * 10, [0] * 10), ("s1", "reach-v3"): same,
                                 ("s2", "door-open-v3"): same, ("s2", "reach-v3"): same}))
    f = one["findings"]["oracle"]
    assert f["p_mcnemar"] == pytest.approx(2 * 0.5**10) and f["ci95_points"][0] <= 0
    assert not f["significant"] and "better than" not in f["text"] and "interval covers 0" in f["text"]
    # The same pooled counts spread over every cell: the interval excludes 0, the verdict says better.
    up = ([1] * 10, [1] * 5 + [0] * 5)
    every = analyse(_cell_results({k: up for k in (("s1", "door-open-v3"), ("s1", "reach-v3"),
                                                    ("s2", "door-open-v3"), ("s2", "reach-v3"))}))
    g = every["findings"]["oracle"]
    assert g["significant"] and g["ci95_points"][0] > 0 and "better than joint-compute" in g["text"]


def test_p_values_that_underflow_are_not_printed_as_zero():
    from moira.benchmarks.metaworld_report import _p

    # statsmodels' CMH gives p = 0.0 when the chi-square tail underflows (the committed report printed 0.0e+00).
    assert _p(0.0) == "<1e-300*"
    assert _p(2.4e-05) == "2.4e-05*" and _p(0.55) == "0.550" and _p(None) == "–"


def test_the_cli_records_its_command_line(monkeypatch):
    from moira.cli.bench_metaworld import _command_line

    monkeypatch.setattr("sys.argv", ["/x/moira", "bench", "metaworld", "--profile", "standard", "--out", "a b"])
    monkeypatch.setenv("MOIRA_NUM_THREADS", "1")
    assert _command_line() == "MOIRA_NUM_THREADS=1 moira bench metaworld --profile standard --out 'a b'"
