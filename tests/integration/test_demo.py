"""`moira demo`'s main job runs end to end: route, activate the LoRA expert, simulate an episode."""

import io

import pytest
from rich.console import Console

from moira.benchmarks.metaworld_demo import DEMO_ITEMS, run_demo

pytestmark = pytest.mark.integration


def test_demo_routes_each_instruction_to_its_family_and_runs_an_episode():
    rows = run_demo(Console(file=io.StringIO()))
    assert [r["task"] for r in rows] == [t for t, _ in DEMO_ITEMS]
    assert {r["kind"] for r in rows} == {"original", "perturbed", "held_out"}
    for r in rows:
        assert r["correct_route"], r
        assert 0 < r["steps"] <= 200 and isinstance(r["success"], bool)
    # The shipped experts solve the demo's original-instruction task (a fixed seed, a fixed pool).
    assert rows[0]["success"]
