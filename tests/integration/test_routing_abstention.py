"""Calibrated abstention and unseen-task routing of the shipped pools with the real MiniLM, and the
converted-weights cache of the real SmolLM2 GGUF file. Figures are checked on the test halves."""

from __future__ import annotations

import pytest

from moira.benchmarks.routing_eval import evaluate_ood, evaluate_routing
from moira.experts import load_pool
from moira.routers import make_router
from moira.tasks import default_task_set, load_task_set
from moira.tasks.splits import load_out_of_scope, split_items

pytestmark = pytest.mark.integration

POOLS = ["libero-spatial-goal", "libero-suites", "gr1-embodiments", "metaworld"]


@pytest.fixture(scope="session")
def ood_test():
    return load_out_of_scope(part="test")


@pytest.mark.parametrize("name", POOLS)
def test_default_router_abstains_on_out_of_scope_and_keeps_in_scope(name, ood_test):
    pool = load_pool(name)
    items = split_items(load_task_set(default_task_set(pool), pool, perturbed=True), "test")
    res = evaluate_ood(make_router(None, pool), items, ood_test, progress=False)
    assert res.out_abstained >= 0.95, res.out_abstained
    assert res.in_abstained <= 0.05, res.in_abstained


def test_make_me_a_sandwich_is_not_sent_to_a_specialist():
    d = make_router(None, load_pool("metaworld")).route("make me a sandwich")
    assert d.abstained and d.expert_id == "mw_generalist" and "out-of-scope" in d.flags


@pytest.mark.parametrize("name", ["libero-spatial-goal", "libero-suites", "metaworld"])
def test_original_instructions_stay_routed(name):
    pool = load_pool(name)
    res = evaluate_routing(make_router(None, pool), load_task_set(default_task_set(pool), pool), progress=False)
    assert res.macro_f1 >= 0.98


def test_cached_smollm2_weights_give_the_gguf_numbers(tmp_path, monkeypatch):
    import torch

    from moira.assets import smollm2_gguf
    from moira.routers import lm_transformers as lmt

    monkeypatch.setenv("MOIRA_CACHE_DIR", str(tmp_path))
    folder, name = smollm2_gguf()
    ref_model, ref_tok = lmt.convert_gguf(folder / name)
    model, tok = lmt.load_gguf_cached(folder / name)  # converts and writes the cache
    model, tok = lmt.load_gguf_cached(folder / name)  # reads it
    text = "put the black bowl on the plate"
    assert tok(text)["input_ids"] == ref_tok(text)["input_ids"]
    ids = torch.tensor([ref_tok(text)["input_ids"]])
    with torch.inference_mode():
        torch.testing.assert_close(model(input_ids=ids).logits, ref_model(input_ids=ids).logits, rtol=0, atol=0)
    assert tok.chat_template == ref_tok.chat_template


def test_cli_eval_routing_ood_json_and_plot(tmp_path):
    import json

    from typer.testing import CliRunner

    from moira.cli.main import app

    png = tmp_path / "ood.png"
    res = CliRunner().invoke(app, ["eval", "routing", "--pool", "libero-spatial-goal", "--perturbed", "--split", "test",
                                   "--ood", "out-of-scope", "--plot", str(png), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["split"] == "test" and out["n_out"] == 60 and out["out_abstained"] >= 0.95
    assert out["in_abstained"] <= 0.05 and 0.0 <= out["auroc"] <= 1.0 and png.stat().st_size > 1000


def test_cli_calibrate_writes_the_pools_manifest(tmp_path):
    import json
    import shutil

    from typer.testing import CliRunner

    from moira.cli.main import app
    from moira.experts.pool import _BUILTIN

    path = tmp_path / "pool.yaml"
    with __import__("importlib.resources").resources.as_file(_BUILTIN / "libero-spatial-goal.yaml") as src:
        shutil.copy(src, path)
    res = CliRunner().invoke(app, ["calibrate", "--pool", str(path), "--alpha", "0.1", "--json"])
    assert res.exit_code == 0, res.output
    rec = json.loads(res.stdout)["calibration"][0]
    pool = load_pool(path)
    got = [c for c in pool.manifest.calibration if c.router == rec["router"]]
    assert got and got[0].alpha == 0.1 and got[0].score_threshold == rec["score_threshold"]
    assert make_router(None, pool).score_threshold == rec["score_threshold"]


@pytest.mark.parametrize("name", ["gr1-embodiments", "metaworld"])
def test_recalibrating_a_built_in_pool_gives_its_shipped_threshold(name):
    """`moira calibrate` (and `pools add-expert`, which recalibrates) on a shipped pool reproduces the
    threshold it ships with: GR1 by the pooled rule its routing asks for, Meta-World by style."""
    from moira.routers.calibration import calibrate_router

    pool = load_pool(name)
    router = make_router(None, pool, calibrated=False)
    shipped = {c.router: c.score_threshold for c in pool.manifest.calibration}[router.name]
    # Thresholds are written to 4 decimals; the ONNX and PyTorch MiniLM agree within 1e-5 in cosine
    # (EXPORT_TOLERANCE) and the fused score sums a few cosines, so another CPU's kernels can move the
    # last digit by one: 2e-4 allows that step, and nothing a changed rule would give.
    assert calibrate_router(router, alpha=0.05)["score_threshold"] == pytest.approx(shipped, abs=2e-4)
