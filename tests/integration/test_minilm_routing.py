"""The real bundled MiniLM routes the built-in pools' own task sets at the accepted quality."""

import json

import pytest
from typer.testing import CliRunner

from moira.benchmarks.routing_eval import evaluate_routing
from moira.tasks import default_task_set, load_task_set
from moira.cli.main import app
from moira.experts import load_pool
from moira.routers import make_router

pytestmark = pytest.mark.integration

POOLS = ["libero-spatial-goal", "libero-suites", "gr1-embodiments"]


@pytest.mark.parametrize("pool_name", POOLS)
@pytest.mark.parametrize("perturbed", [False, True], ids=["original", "perturbed"])
def test_default_router_reaches_target(pool_name, perturbed):
    # The pool's recommended router: the novelty-gated cascade on the LIBERO pools (MiniLM decides
    # these trained tasks' instructions), MiniLM over simple descriptions on GR1.
    pool = load_pool(pool_name)
    router = make_router(None, pool)
    items = load_task_set(default_task_set(pool), pool, perturbed=perturbed)
    res = evaluate_routing(router, items, progress=False)
    assert res.macro_f1 >= 0.95, [r for r in res.rows if r.predicted != r.expert]


def test_examples_route_libero_spatial_goal_perfectly():
    pool = load_pool("libero-spatial-goal")
    router = make_router("embedding", pool, descriptions="examples")
    for pert in (False, True):
        res = evaluate_routing(router, load_task_set("libero", pool, perturbed=pert), progress=False)
        assert res.macro_f1 == 1.0


def test_cli_route_json_has_the_decision_fields():
    res = CliRunner().invoke(app, ["route", "--pool", "libero-suites", "--json", "turn on the stove"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["expert"] == "libero_goal"
    assert {"expert", "scores", "confidence", "abstained", "latency_ms", "router"} <= set(d)
    assert list(d["scores"]) [0] == "libero_goal" and len(d["scores"]) == 4


def test_cli_eval_routing_json_and_plot(tmp_path):
    png = tmp_path / "cm.png"
    res = CliRunner().invoke(app, ["eval", "routing", "--pool", "libero-spatial-goal", "--tasks", "libero",
                                   "--perturbed", "--json", "--plot", str(png)])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert {"macro_f1", "accuracy", "n", "per_expert", "confusion", "latency_ms"} <= set(d)
    assert d["n"] >= 40 and set(d["latency_ms"]) >= {"p50", "p95"}
    assert png.read_bytes()[:4] == b"\x89PNG"
