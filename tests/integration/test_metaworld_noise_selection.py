"""The text-noise selection end to end on the shipped pool (one value, one task per family, one start
state): real MiniLM and simulator, the bench's worker units. Asserts on shape, never on success."""

import dataclasses

import pytest

pytest.importorskip("metaworld")
pytestmark = pytest.mark.integration


def test_selection_runs_through_the_bench_units():
    from moira.benchmarks.metaworld_noise import SELECTION_PROFILE, run_selection

    prof = dataclasses.replace(SELECTION_PROFILE, tasks_per_family=1, episodes=1)
    res = run_selection({0.04: "metaworld"}, prof, workers=1, progress=False)
    assert res["chosen"] == 0.04 and not res["changed"] and res["incumbent_pool_is_shipped"]
    cols = res["episodes"]["columns"]
    rows = [dict(zip(cols, r, strict=True)) for r in res["episodes"]["rows"]]
    assert {r["method"] for r in rows} == {"joint", "oracle"}
    assert {r["condition"] for r in rows} == {"original", "perturbed"}
    assert len(rows) == 4 * 2 * 2 and res["summary"]["noise=0.04"]["episodes"] == 16
    assert res["config"]["profile"]["seed"] == 1000 and res["config"]["profile"]["rephrasings"] == "dev"
