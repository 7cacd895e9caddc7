"""The `smoke` Meta-World benchmark end to end on the shipped pool: real MiniLM, real simulator.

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
    assert "Table 4" in text and "Table 7" in text


def test_results_shape_and_sanity(results):
    _, r = results
    assert r["benchmark"] == "metaworld" and r["git_revision"]
    methods = r["config"]["methods"]
    assert methods[:3] == ["backbone", "joint", "oracle"] and any(m.startswith("moira/") for m in methods)
    conds = {row["condition"] for row in r["rows"]}
    assert conds == {"original", "perturbed", "held_out"}
    prof = r["config"]["profile"]
    for row in r["rows"]:
        assert row["trials"] == prof["episodes"]
        assert 0 <= row["successes"] <= row["trials"]
        lo, hi = row["ci95"]
        assert 0 <= lo <= row["success_rate"] <= hi <= 1
        assert 1 <= row["mean_steps"] <= prof["max_steps"]
    # every (condition, method) pair covers the same tasks
    tasks = {}
    for row in r["rows"]:
        tasks.setdefault((row["condition"], row["method"]), set()).add(row["task"])
    for (c, _m), ts in tasks.items():
        assert ts == tasks[(c, "joint")]
    for row in r["families"] + r["overall"]:
        if row["method"] == "joint":
            assert row["p_vs_joint"] is None
        else:
            assert 0 <= row["p_vs_joint"] <= 1
    for label, scores in r["routing"].items():
        for c in ("original", "perturbed", "held_out"):
            assert 0 <= scores[c]["macro_f1"] <= 1, label
    off = r["offline"]
    assert off["baseline"] == "joint" and off["rows"]
    assert all(row["mse"] >= 0 for row in off["rows"])
    assert set(r["targets"]) == {m for m in methods if m.startswith("moira/")}


def test_oracle_rows_use_the_ground_truth_expert(results):
    from moira.experts import load_pool

    _, r = results
    pool = load_pool("metaworld")
    for row in r["rows"]:
        if row["method"] == "oracle":
            assert set(row["experts"]) == {pool.expert_for_task(row["task"])}
        if row["method"] == "joint":
            assert set(row["experts"]) == {"mw_generalist"}
