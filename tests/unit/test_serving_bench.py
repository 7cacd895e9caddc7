"""The serving benchmark's shape (never its timings), its plot and its CLI, on the shipped Meta-World pool."""

from __future__ import annotations

import json

import pytest
import typer
from typer.testing import CliRunner

from moira.benchmarks.serving_bench import (
    REGIMES,
    TARGETS,
    ServingBenchConfig,
    Target,
    check_targets,
    markdown_table,
    plot_memory_vs_switch,
    run_serving_bench,
)
from moira.errors import InputError

TINY = ServingBenchConfig(
    ks=(1, 2, 8), backbones=("metaworld-mlp",), switches=6, disk_switches=6, first_action_rounds=3,
    mlp_first_action_rounds=3, merged_batches=(1, 4), mlp_batch=16, mlp_throughput_reps=2,
)  # fmt: skip


@pytest.fixture(scope="module")
def result():
    return run_serving_bench(TINY)


def test_rows_cover_every_regime_and_k(result):
    regime_rows = [r for r in result["rows"] if r["kind"] == "regime"]
    assert {(r["regime"], r["k"]) for r in regime_rows} == {(g, k) for g in REGIMES for k in TINY.ks}
    for r in regime_rows:
        assert r["resident_bytes"] > 0 and r["backbone_bytes"] > 0
        assert "shipped metaworld pool" in r["adapters"] and r["rank"] == 16
        if r["k"] == 1:
            assert r["switch_p50_ms"] is None and r.get("first_action_p50_ms") is None
        elif r["measured"]:
            assert r["switches"] > 0 and r["switch_p99_ms"] >= r["switch_p50_ms"] >= 0
            assert r["first_action_rounds"] > 0 and r["first_action_p50_ms"] > 0 and r["warm_step_p50_ms"] > 0
            assert r["first_action_over_step"] == pytest.approx(r["first_action_p50_ms"] / r["warm_step_p50_ms"])
    by = {(r["regime"], r["k"]): r for r in regime_rows}
    # memory: resident grows with K, multi-LoRA holds one backbone plus the adapters
    assert by["resident", 8]["resident_bytes"] == 8 * by["resident", 8]["backbone_bytes"]
    ml = by["multi-lora", 8]
    assert ml["backbone_bytes"] + ml["adapter_bytes"] <= ml["resident_bytes"] < by["resident", 8]["resident_bytes"]
    disk = by["disk-swap", 8]
    assert disk["raw_read_p50_ms"] > 0 and disk["over_raw_read"] > 0 and disk["lru_hit_p50_ms"] is not None
    assert disk["first_action_floor_ms"] == pytest.approx(disk["first_action_raw_read_p50_ms"] + 1.2 * disk["warm_step_p50_ms"])
    assert any(r["kind"] == "raw_read" and r["k"] == 8 for r in result["rows"])


def test_multi_lora_rows_and_summary(result):
    mixed = [r for r in result["rows"] if r["kind"] == "mixed_batch"]
    assert len(mixed) == 1 and mixed[0]["experts"] == 8 and mixed[0]["batch"] == 16
    assert mixed[0]["ratio"] == pytest.approx(mixed[0]["mixed_samples_per_s"] / mixed[0]["single_samples_per_s"])
    merged = {r["batch"]: r for r in result["rows"] if r["kind"] == "step_over_merged"}
    assert set(merged) == {1, 4}
    for r in merged.values():
        assert r["ratio"] == pytest.approx(r["multi_lora_step_ms"] / r["merged_step_ms"])
    flat = [r for r in result["rows"] if r["kind"] == "flatness"]
    assert len(flat) == 1 and flat[0]["k_large"] == 8
    s = result["summary"]["metaworld-mlp"]
    assert s["backbone"] == "metaworld-mlp" and s["k_max"] == 8
    for reg in REGIMES:
        assert s["switch_to_first_action_ms"][reg] > 0 and s["switch_to_first_action_over_step"][reg] > 0
        assert s["switch_to_first_action_k"][reg] == 8
    assert set(s["multi_lora_step_over_merged"]) == {"batch_1", "batch_4"}
    assert s["mixed_batch_throughput_ratio"] == mixed[0]["ratio"]
    assert "hot_switch_p50_ms" not in s and "multi_lora_memory_ratio" not in s  # they held by construction
    # every target is reported; the SmolLM2 ones are unmeasured in an MLP-only run
    assert set(result["targets"]) == {f"{t.backbone}/{t.key}" for t in TARGETS}
    for name, t in result["targets"].items():
        if name.startswith("smollm2-135m/"):
            assert t["met"] is None and t["value"] is None
    mw = result["targets"]["metaworld-mlp/mixed_batch_throughput_ratio"]
    assert mw["value"] == s["mixed_batch_throughput_ratio"] and mw["met"] in (True, False)
    json.dumps(result)  # JSON-ready


def test_resident_over_budget_is_reported_not_built():
    cfg = ServingBenchConfig(
        ks=(2, 8), backbones=("metaworld-mlp",), switches=3, disk_switches=4, first_action_rounds=2,
        mlp_first_action_rounds=2, merged_batches=(1,), mlp_batch=8, mlp_throughput_reps=1, resident_budget_bytes=1,
    )  # fmt: skip
    result = run_serving_bench(cfg)
    rows = [r for r in result["rows"] if r["kind"] == "regime" and r["regime"] == "resident"]
    assert rows and all(not r["measured"] and "not built" in r["note"] for r in rows)
    assert all(r["resident_bytes"] == r["k"] * r["backbone_bytes"] for r in rows)
    s = result["summary"]["metaworld-mlp"]
    assert s["switch_to_first_action_ms"]["resident"] is None and s["switch_to_first_action_ms"]["multi-lora"] > 0


def test_plot_and_table(result, tmp_path):
    path = plot_memory_vs_switch(result, tmp_path / "fig.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = markdown_table(result)
    assert table.count("\n") >= 10
    for part in ("multi-lora mixed batch", "switch flatness", "step vs merged copy", "| target |", "not measured"):
        assert part in table, part


def test_check_targets_reports_met_missed_and_unmeasured():
    summary = {
        "smollm2-135m": {
            "switch_to_first_action_over_step": {"multi-lora": 1.2},  # a miss
            "switch_to_first_action_ms": {"disk-swap": 30.0},
            "disk_swap_first_action_floor_ms": 31.0,  # the goal is itself measured
            "multi_lora_step_over_merged": {"batch_1": 1.01},
            "mixed_batch_throughput_ratio": 0.95,
        },
        "metaworld-mlp": {"mixed_batch_throughput_ratio": 0.5},
    }
    t = check_targets(summary)
    assert t["smollm2-135m/switch_to_first_action_over_step.multi-lora"]["met"] is False
    disk = t["smollm2-135m/switch_to_first_action_ms.disk-swap"]
    assert disk["met"] is True and disk["goal"] == 31.0 and "disk_swap_first_action_floor_ms" in disk["target"]
    assert t["smollm2-135m/multi_lora_step_over_merged.batch_1"]["met"] is True
    assert t["smollm2-135m/multi_lora_step_over_merged.batch_8"]["met"] is None  # not measured
    assert t["smollm2-135m/mixed_batch_throughput_ratio"]["met"] is True
    assert t["metaworld-mlp/mixed_batch_throughput_ratio"]["met"] is False
    assert t["smollm2-135m/disk_swap_over_raw_read"]["met"] is None
    # a measured goal that is missing leaves the target unmeasured, never met
    one = check_targets({"x": {"v": 1.0}}, (Target("x", "v", "<=", "floor"),))
    assert one["x/v"]["met"] is None and one["x/v"]["goal"] is None


def test_bad_config():
    with pytest.raises(InputError, match="unknown backbone"):
        ServingBenchConfig(backbones=("gpt",))
    with pytest.raises(InputError, match="ks must be"):
        ServingBenchConfig(ks=(0,))
    with pytest.raises(InputError, match="batch sizes"):
        ServingBenchConfig(merged_batches=(0,))


def test_cli_json_is_the_only_stdout(tmp_path):
    from moira.cli.serving import serving

    app = typer.Typer()
    app.command()(serving)
    plot = tmp_path / "s.png"
    res = CliRunner().invoke(
        app, ["--backbone", "metaworld-mlp", "--ks", "1,2", "--quick", "--json", "--plot", str(plot)]
    )
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["benchmark"] == "serving" and data["config"]["ks"] == [1, 2] and plot.is_file()
    assert "metaworld-mlp" in data["summary"] and data["targets"]
    bad = CliRunner().invoke(app, ["--ks", "1,x"])
    assert bad.exit_code == 1 and "--ks must be comma-separated integers" in bad.stderr
