"""The serving benchmark's shape (never its timings), its plot and its CLI, on the MLP backbone."""

from __future__ import annotations

import json

import pytest
import typer
from typer.testing import CliRunner

from moira.errors import InputError
from moira.benchmarks.serving_bench import (
    REGIMES,
    TARGETS,
    ServingBenchConfig,
    check_targets,
    markdown_table,
    plot_memory_vs_switch,
    run_serving_bench,
)

TINY = ServingBenchConfig(
    ks=(1, 2, 8), backbones=("metaworld-mlp",), switches=6, disk_switches=6, mlp_batch=16, mlp_throughput_reps=2,
)


@pytest.fixture(scope="module")
def result():
    return run_serving_bench(TINY)


def test_rows_cover_every_regime_and_k(result):
    regime_rows = [r for r in result["rows"] if r["kind"] == "regime"]
    assert {(r["regime"], r["k"]) for r in regime_rows} == {(g, k) for g in REGIMES for k in TINY.ks}
    for r in regime_rows:
        assert r["resident_bytes"] > 0 and r["backbone_bytes"] > 0
        if r["k"] == 1:
            assert r["switch_p50_ms"] is None
        elif r["measured"]:
            assert r["switches"] > 0 and r["switch_p99_ms"] >= r["switch_p50_ms"] >= 0
    by = {(r["regime"], r["k"]): r for r in regime_rows}
    # memory: resident grows with K, multi-LoRA holds one backbone plus the adapters
    assert by["resident", 8]["resident_bytes"] == 8 * by["resident", 8]["backbone_bytes"]
    ml = by["multi-lora", 8]
    assert ml["backbone_bytes"] + ml["adapter_bytes"] <= ml["resident_bytes"] < by["resident", 8]["resident_bytes"]
    disk = by["disk-swap", 8]
    assert disk["raw_read_p50_ms"] > 0 and disk["over_raw_read"] > 0 and disk["lru_hit_p50_ms"] is not None
    assert any(r["kind"] == "raw_read" and r["k"] == 8 for r in result["rows"])


def test_mixed_batch_row_and_summary(result):
    mixed = [r for r in result["rows"] if r["kind"] == "mixed_batch"]
    assert len(mixed) == 1 and mixed[0]["experts"] == 8 and mixed[0]["batch"] == 16
    assert mixed[0]["ratio"] == pytest.approx(mixed[0]["mixed_samples_per_s"] / mixed[0]["single_samples_per_s"])
    flat = [r for r in result["rows"] if r["kind"] == "flatness"]
    assert len(flat) == 1 and flat[0]["k_large"] == 8
    assert flat[0]["ratio"] == pytest.approx(flat[0]["switch_p50_ms_large"] / flat[0]["switch_p50_ms_small"])
    s = result["summary"]
    assert s["backbone"] == "metaworld-mlp" and s["k_max"] == 8
    assert s["hot_switch_flatness"] == flat[0]["ratio"]
    for key in TARGETS:
        assert isinstance(s[key], float), key
    assert set(result["targets"]) == set(TARGETS)
    json.dumps(result)  # JSON-ready


def test_resident_over_budget_is_reported_not_built():
    cfg = ServingBenchConfig(
        ks=(2, 8), backbones=("metaworld-mlp",), switches=3, disk_switches=4, mlp_batch=8, mlp_throughput_reps=1,
        resident_budget_bytes=1,
    )  # fmt: skip
    rows = [r for r in run_serving_bench(cfg)["rows"] if r["kind"] == "regime" and r["regime"] == "resident"]
    assert rows and all(not r["measured"] and "not built" in r["note"] for r in rows)
    assert all(r["resident_bytes"] == r["k"] * r["backbone_bytes"] for r in rows)


def test_plot_and_table(result, tmp_path):
    path = plot_memory_vs_switch(result, tmp_path / "fig.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = markdown_table(result)
    assert table.count("\n") >= 10 and "multi-lora mixed batch" in table and "switch flatness" in table


def test_check_targets():
    t = check_targets({"hot_switch_p50_ms": 0.5, "hot_switch_flatness": 1.1, "mixed_batch_throughput_ratio": None})
    assert t["hot_switch_p50_ms"]["met"] is False and t["hot_switch_flatness"]["met"] is True
    assert t["mixed_batch_throughput_ratio"]["met"] is None


def test_bad_config():
    with pytest.raises(InputError, match="unknown backbone"):
        ServingBenchConfig(backbones=("gpt",))
    with pytest.raises(InputError, match="ks must be"):
        ServingBenchConfig(ks=(0,))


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
    bad = CliRunner().invoke(app, ["--ks", "1,x"])
    assert bad.exit_code == 1 and "--ks must be comma-separated integers" in bad.stderr
