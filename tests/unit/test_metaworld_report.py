"""Bench bookkeeping without the simulator: the episode grid, summaries, targets and the report."""

import dataclasses

from moira.benchmarks.metaworld_bench import PROFILES, _summaries, build_items, check_targets, specialists_pool
from moira.benchmarks.metaworld_report import render_markdown
from moira.experts import load_pool


def test_grid_covers_conditions_and_pairs_rephrasings():
    pool = load_pool("metaworld")
    prof = dataclasses.replace(PROFILES["smoke"], episodes=3)
    items = build_items(pool, prof)
    conds = {i.condition for i in items}
    assert conds == {"original", "perturbed", "held_out"}
    held = {i.task for i in items if i.condition == "held_out"}
    assert held == {t for e in pool for t in e.held_out_tasks}
    per = [i for i in items if i.condition == "perturbed" and i.task == "door-open-v3"]
    assert len(per) == 3 and len({i.instruction for i in per}) == 2  # both rephrasings, cycled
    assert "mw_generalist" not in specialists_pool(pool).ids


def _row(cond, method, fam, s, n):
    return {"condition": cond, "method": method, "family": fam, "task": f"{fam}-v3", "successes": s, "trials": n}


def test_summaries_and_targets():
    rows = [_row("original", "joint", "a", 5, 20), _row("original", "moira/x", "a", 18, 20),
            _row("original", "oracle", "a", 18, 20), _row("perturbed", "moira/x", "a", 17, 20),
            _row("perturbed", "joint", "a", 5, 20), _row("original", "joint", "b", 10, 20),
            _row("original", "moira/x", "b", 9, 20), _row("original", "oracle", "b", 10, 20)]
    fam = _summaries(rows, ("condition", "method", "family"))
    by = {(r["condition"], r["method"], r["family"]): r for r in fam}
    assert by[("original", "joint", "a")]["p_vs_joint"] is None
    assert by[("original", "moira/x", "a")]["p_vs_joint"] < 0.05
    results = {"families": fam, "overall": _summaries(rows, ("condition", "method")),
               "config": {"methods": ["joint", "oracle", "moira/x"]}}
    t = check_targets(results)["moira/x"]
    assert t["significantly_better_somewhere"] and t["significant_families"] == ["a"]
    assert not t[">=joint_every_family"]  # family b: 9 < 10
    assert abs(t["gap_to_oracle_points"] - 2.5) < 1e-9


def test_report_renders_every_table():
    rows = [dict(_row(c, m, "push", 1, 2), success_rate=0.5, ci95=[0.1, 0.9], mean_steps=10.0, experts={})
            for c in ("original", "perturbed", "held_out") for m in ("backbone", "joint", "oracle", "moira/e")]
    results = {
        "config": {"profile": dataclasses.asdict(PROFILES["smoke"]), "methods": ["backbone", "joint", "oracle", "moira/e"],
                   "pool": "metaworld", "pool_fingerprint": "x", "regime": "multi-lora"},
        "git_revision": "abc", "episodes_simulated": 3, "timing": {"rollouts_s": 1.0, "total_s": 2.0},
        "routing": {"embedding/examples": {c: {"macro_f1": 1.0} for c in ("original", "perturbed", "held_out")}},
        "rows": rows, "families": _summaries(rows, ("condition", "method", "family")),
        "overall": _summaries(rows, ("condition", "method")), "offline": {},
    }
    results["targets"] = check_targets(results)
    md = render_markdown(results)
    for title in ("Table 2", "Table 4", "Table 5", "Table 7", "Targets"):
        assert title in md
