"""The `smoke` Meta-World benchmark end to end on the shipped pool: real MiniLM, real simulator, worker
processes, paired statistics — the code path of the published `standard` profile.

Asserts on the shape and sanity of results.json, never on speed or on how well policies do."""

import json

import pytest

pytest.importorskip("metaworld")
pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    from moira.benchmarks.metaworld_bench import run_bench

    out = tmp_path_factory.mktemp("mw-smoke")
    run_bench("smoke", out=out, progress=False)
    return out, json.loads((out / "results.json").read_text())


def test_files_written(results):
    out, _ = results
    for name in ("results.json", "report.md", "figure7_success.png", "offline_mse.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    text = (out / "report.md").read_text()
    assert "Table 4" in text and "Table 7" in text and "McNemar" in text


def _episodes(r):
    cols = r["episodes"]["columns"]
    return [dict(zip(cols, row, strict=True)) for row in r["episodes"]["rows"]]


def test_results_shape_and_sanity(results):
    _, r = results
    assert r["benchmark"] == "metaworld" and r["git_revision"]
    prof = r["config"]["profile"]
    assert prof["max_steps"] == 500 and r["config"]["workers"] == prof["workers"] >= 2
    methods = r["config"]["methods"]
    assert methods[:3] == ["backbone", "joint", "oracle"] and "moira/embedding/examples-loo" in methods
    eps = _episodes(r)
    assert {e["condition"] for e in eps} == {"original", "perturbed", "held_out", "held_out_perturbed"}
    # every (condition, method) covers the same (seed, task, episode) grid: a paired design
    grids = {}
    for e in eps:
        grids.setdefault((e["condition"], e["method"]), set()).add((e["seed"], e["task"], e["episode"]))
    for (c, _m), g in grids.items():
        assert g == grids[(c, "joint")] and len(g) == len({(s, t) for s, t, _ in g}) * prof["episodes"]
    for e in eps:
        assert 1 <= e["steps"] <= prof["max_steps"]
    for row in r["success"]:
        assert 0 <= row["ci95"][0] <= row["mean"] <= row["ci95"][1] <= 1
        assert row["within"]["mean"] <= row["mean"]
    for row in r["comparisons"]:
        assert 0 <= row["p_mcnemar"] <= 1 and 0 <= row["p_cmh"] <= 1
        if row["family"] != "all":
            assert row["p_holm"] >= row["p_mcnemar"]
    assert {d["condition"] for d in r["drops"]} == {"original", "held_out"}
    for label, per in r["routing"].items():
        for c in ("original", "perturbed", "held_out"):
            assert 0 <= per["s0"][c]["macro_f1"] <= 1, label
    assert r["routing"]["embedding/examples-loo"]["s0"]["original"]["macro_f1"] <= r["routing"]["embedding/examples"]["s0"]["original"]["macro_f1"]
    assert {s["split"] for s in r["mse"]["summary"]} == {"trained", "held_out"}
    assert all(row[-1] >= 0 for row in r["offline"]["rows"])
    assert set(r["findings"]) == {m for m in methods if m == "oracle" or m.startswith("moira/")}


def test_oracle_and_joint_rows_use_their_experts(results):
    from moira.experts import load_pool

    _, r = results
    pool = load_pool("metaworld")
    for e in _episodes(r):
        if e["method"] == "oracle":
            assert e["expert"] == pool.expert_for_task(e["task"])
        if e["method"] == "joint":
            assert e["expert"] == "mw_generalist"


def test_a_unit_run_here_equals_the_worker_processes(results):
    """Results do not depend on the number of processes: one (pool, task) unit rerun in this process."""
    from moira.benchmarks.metaworld_bench import PROFILES, build_items, eval_tasks, run_unit
    from moira.experts import load_pool

    _, r = results
    prof = PROFILES["smoke"]
    pool = load_pool("metaworld")
    items = [i for i in build_items(pool, prof, eval_tasks([pool], prof)) if i.task == "window-close-v3"]
    rows = run_unit("metaworld", "s0", "multi-lora", prof, items)
    mine = sorted(tuple(x) for x in rows)
    theirs = sorted(tuple(x) for x in r["episodes"]["rows"] if x[3] == "window-close-v3")
    assert mine == theirs
