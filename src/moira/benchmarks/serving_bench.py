"""``moira bench serving``: memory, switch cost and forward cost of every regime, against their floors.

For each backbone (the shipped Meta-World MLP pool with its trained rank-16 adapters, and
SmolLM2-135M as a transformer trunk with random rank-16 PEFT adapters; see
:mod:`moira.benchmarks.serving_backbones`) and each number of adapters K, every regime is built and
measured (:mod:`moira.benchmarks.serving_measure`); the plot and the Markdown table are made from the
result (:mod:`moira.benchmarks.serving_report`).

The summary holds, per backbone, figures that *can* fail:

* ``switch_to_first_action_ms`` per regime: activate a different expert, then its first inference;
  ``switch_to_first_action_over_step``: that over a warm step of the same expert and batch, timed in
  the same rounds (disk-swap also beside the raw read of an adapter file in those rounds);
* ``multi_lora_step_over_merged`` per batch size: one expert's step under multi-LoRA (unmerged) over
  the same step on its merged resident copy, timed alternately;
* ``disk_swap_over_raw_read``: a swap (LRU off) over the raw read of the file, interleaved;
* ``mixed_batch_throughput_ratio``: one batch over several experts over the same batch on one.

Every compared pair is timed interleaved in one process (the machine drifts) and compared by medians.
Resident copies that do not fit the memory budget are not built: their bytes are given analytically
(K x backbone) and the row says so (``measured: false``).
"""

from __future__ import annotations

import gc
import json
import os
import platform
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch

from moira.benchmarks.serving_backbones import BACKBONES, make_backbone
from moira.benchmarks.serving_measure import DISK_FLOOR_STEPS, REGIMES, Progress, bench_backbone
from moira.benchmarks.serving_report import markdown_table, plot_memory_vs_switch
from moira.errors import InputError
from moira.provenance import git_revision, load_average

__all__ = [
    "BACKBONES", "FULL", "QUICK", "REGIMES", "TARGETS", "ServingBenchConfig", "Target", "check_targets", "config_for",
    "dumps", "markdown_table", "plot_memory_vs_switch", "run_serving_bench", "summarise",
]  # fmt: skip


@dataclass(frozen=True)
class Target:
    """One acceptance target on one backbone's summary.

    ``key`` and a string ``goal`` are summary paths (``"a.b"`` reads ``summary["a"]["b"]``): a goal
    may be another measured figure (the disk-swap floor is measured in the same run).
    """

    backbone: str
    key: str
    op: str
    goal: float | str
    # What the target means, for the result file and the CLI.
    why: str = ""


TARGETS: tuple[Target, ...] = (
    Target("smollm2-135m", "switch_to_first_action_over_step.multi-lora", "<=", 1.05,
           "a multi-LoRA switch adds at most 5% to the first action"),
    Target("smollm2-135m", "switch_to_first_action_ms.disk-swap", "<=", "disk_swap_first_action_floor_ms",
           f"a disk swap's first action costs at most the raw read + {DISK_FLOOR_STEPS} x a warm step"),
    Target("smollm2-135m", "multi_lora_step_over_merged.batch_1", "<=", 1.05,
           "unmerged multi-LoRA step within 5% of the merged copy, batch 1"),
    Target("smollm2-135m", "multi_lora_step_over_merged.batch_8", "<=", 1.05,
           "unmerged multi-LoRA step within 5% of the merged copy, batch 8"),
    Target("smollm2-135m", "disk_swap_over_raw_read", "<=", 2.0, "a swap costs at most twice the raw read"),
    Target("smollm2-135m", "mixed_batch_throughput_ratio", ">=", 0.9, "8 experts in one batch keep 90% of one expert's throughput"),
    Target("metaworld-mlp", "mixed_batch_throughput_ratio", ">=", 0.8, "8 experts in one batch keep 80% of one expert's throughput"),
)  # fmt: skip


@dataclass(frozen=True)
class ServingBenchConfig:
    """What ``moira bench serving`` measures."""

    # Numbers of adapters; every regime is built at each (resident only while it fits the budget).
    ks: tuple[int, ...] = (1, 2, 4, 16, 64)
    # Which backbones to run (both by default).
    backbones: tuple[str, ...] = BACKBONES
    # Timed activate() calls per regime and K (after a short warm-up); in-memory switches take
    # microseconds, so thousands of them make a stable median.
    switches: int = 5000
    # Disk-swap and raw-read timings are slower; fewer of them suffice.
    disk_switches: int = 400
    # Switch-to-first-action rounds per regime and K (each: a switch + first inference, a warm step).
    first_action_rounds: int = 40
    # The MLP's step takes well under a millisecond: many more rounds cost nothing.
    mlp_first_action_rounds: int = 400
    # Batch of the switch-to-first-action rounds: one robot's observation.
    switch_batch: int = 1
    # Batch sizes of the multi-LoRA-vs-merged step comparison.
    merged_batches: tuple[int, ...] = (1, 8)
    # LoRA rank of the transformer's random adapters (the paper's setting; the MLP's come from the pool).
    lm_rank: int = 16
    # Mixed-batch shape: MLP samples; transformer sequences (x lm_tokens tokens, every LM input).
    mlp_batch: int = 256
    lm_batch: int = 8
    lm_tokens: int = 16
    # Experts in the mixed batch.
    mixed_experts: int = 8
    # Timed forward passes per compared call (mixed batch, step over merged), alternating (median taken).
    throughput_reps: int = 30
    # The MLP's forward takes about a millisecond: many more repetitions cost nothing.
    mlp_throughput_reps: int = 300
    # Resident copies are built only while K x backbone fits this many bytes (None: a quarter of
    # the available memory of the device: other processes share the machine).
    resident_budget_bytes: int | None = None
    device: str = "cpu"
    # torch intra-op threads on CPU (None: torch's default). One by default: on a shared,
    # oversubscribed CPU, intra-op threads wait in spin barriers and a 1 ms MLP forward takes 200 ms.
    threads: int | None = 1
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.ks or any(k < 1 for k in self.ks):
            raise InputError(f"ks must be positive adapter counts, got {self.ks}")
        bad = [b for b in self.backbones if b not in BACKBONES]
        if bad:
            raise InputError(f"unknown backbone(s) {bad}; choose from {list(BACKBONES)}")
        if self.mixed_experts < 2:
            raise InputError(f"mixed_experts must be >= 2, got {self.mixed_experts}")
        if self.switch_batch < 1 or any(b < 1 for b in self.merged_batches):
            raise InputError(f"batch sizes must be >= 1, got switch_batch={self.switch_batch}, "
                             f"merged_batches={self.merged_batches}")  # fmt: skip


FULL = ServingBenchConfig()
QUICK = ServingBenchConfig(
    ks=(1, 2, 16, 64), switches=2000, disk_switches=200, first_action_rounds=12, mlp_first_action_rounds=150,
    mlp_batch=128, throughput_reps=8, mlp_throughput_reps=100,
)  # fmt: skip


# -- summary and targets ---------------------------------------------------------------------------
def summarise(rows: list[dict[str, Any]], backbone: str) -> dict[str, Any]:
    """The headline numbers of one backbone (see the module docstring); None where not measured."""
    mine = [r for r in rows if r["backbone"] == backbone]
    regime_rows = [r for r in mine if r.get("kind") == "regime"]
    if not regime_rows:
        return {}
    kmax = max(r["k"] for r in regime_rows)

    def at(regime: str, k: int) -> dict[str, Any]:
        return next((r for r in regime_rows if r["regime"] == regime and r["k"] == k), {})

    def largest_measured(regime: str) -> dict[str, Any]:
        done = [r for r in regime_rows if r["regime"] == regime and r.get("first_action_p50_ms") is not None]
        return max(done, key=lambda r: r["k"]) if done else {}

    first = {reg: largest_measured(reg) for reg in REGIMES}
    disk = at("disk-swap", kmax)
    mixed = [r for r in mine if r.get("kind") == "mixed_batch"]
    disk_all = [r["over_raw_read"] for r in regime_rows if r["regime"] == "disk-swap" and r.get("over_raw_read") is not None]
    return {
        "backbone": backbone,
        "k_max": kmax,
        "adapters": regime_rows[0].get("adapters"),
        "switch_to_first_action_ms": {reg: r.get("first_action_p50_ms") for reg, r in first.items()},
        "warm_step_ms": {reg: r.get("warm_step_p50_ms") for reg, r in first.items()},
        "switch_to_first_action_over_step": {reg: r.get("first_action_over_step") for reg, r in first.items()},
        # K each regime's switch-to-first-action figure comes from (the largest it was built at).
        "switch_to_first_action_k": {reg: r.get("k") for reg, r in first.items()},
        "disk_swap_first_action_raw_read_ms": first["disk-swap"].get("first_action_raw_read_p50_ms"),
        "disk_swap_first_action_floor_ms": first["disk-swap"].get("first_action_floor_ms"),
        "multi_lora_step_over_merged": {
            f"batch_{r['batch']}": r["ratio"] for r in mine if r.get("kind") == "step_over_merged"
        },
        # The same three ratios in process CPU time: contention on a shared CPU left out (diagnostics;
        # the targets use wall time).
        "cpu_time": {
            "switch_to_first_action_over_step": {reg: r.get("first_action_cpu_over_step") for reg, r in first.items()},
            "multi_lora_step_over_merged": {
                f"batch_{r['batch']}": r.get("cpu_ratio") for r in mine if r.get("kind") == "step_over_merged"
            },
            "mixed_batch_throughput_ratio": mixed[0].get("cpu_ratio") if mixed else None,
        },
        "disk_swap_over_raw_read": disk.get("over_raw_read"),
        "disk_swap_over_raw_read_worst": max(disk_all) if disk_all else None,
        "disk_swap_p50_ms": disk.get("switch_p50_ms"),
        "raw_read_p50_ms": disk.get("raw_read_p50_ms"),
        "lru_hit_p50_ms": disk.get("lru_hit_p50_ms"),
        "mixed_batch_throughput_ratio": mixed[0]["ratio"] if mixed else None,
        "resident_bytes_at_k_max": {reg: at(reg, kmax).get("resident_bytes") for reg in REGIMES},
    }


def _lookup(summary: dict[str, Any], path: str) -> Any:
    v: Any = summary
    for part in path.split("."):
        if not isinstance(v, dict):
            return None
        v = v.get(part)
    return v


def check_targets(summaries: dict[str, dict[str, Any]], targets: tuple[Target, ...] = TARGETS) -> dict[str, Any]:
    """Each target (``"<backbone>/<key>"``) with its value, its goal and whether it is met.

    Args:
        summaries: backbone → :func:`summarise` output (a backbone not run leaves its targets unmeasured).

    Returns:
        name → ``{"backbone", "value", "goal", "target", "met", "why"}``; ``met`` is None when not measured.
    """
    out = {}
    for t in targets:
        s = summaries.get(t.backbone) or {}
        v = _lookup(s, t.key)
        goal = _lookup(s, t.goal) if isinstance(t.goal, str) else t.goal
        met = None if v is None or goal is None else (v <= goal if t.op == "<=" else v >= goal)
        shown = f"{t.op} {goal:.4g}" if goal is not None else f"{t.op} (not measured)"
        if isinstance(t.goal, str):
            shown += f" ({t.goal})"
        out[f"{t.backbone}/{t.key}"] = {"backbone": t.backbone, "value": v, "goal": goal, "target": shown, "met": met, "why": t.why}
    return out


# -- running ---------------------------------------------------------------------------------------
def _run_all(cfg: ServingBenchConfig, progress: Progress) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="moira-serving-") as tmp:
        for name in cfg.backbones:
            progress(f"{name}: loading backbone and {max(cfg.ks)} adapters", 0.0)
            bb = make_backbone(name, max(cfg.ks), Path(tmp), cfg)
            rows += bench_backbone(bb, cfg, progress)
            del bb
            gc.collect()
    return rows


def run_serving_bench(cfg: ServingBenchConfig, progress: Progress | None = None) -> dict[str, Any]:
    """Run the benchmark; returns one JSON-ready object (``config``, ``summary``, ``targets``, ``rows``, ...).

    ``summary`` maps each backbone to its :func:`summarise` figures; ``targets`` is :func:`check_targets`.
    """
    progress = progress or (lambda msg, frac: None)
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"device {cfg.device!r} requested but CUDA is not available; use --device cpu")
    t_start = time.perf_counter()
    # The revision the run starts at: others may commit while it runs.
    revision = git_revision(short=True)
    threads_before = torch.get_num_threads()
    if cfg.threads and not cfg.device.startswith("cuda"):
        torch.set_num_threads(cfg.threads)
    try:
        rows = _run_all(cfg, progress)
        torch_threads = torch.get_num_threads()
    finally:
        torch.set_num_threads(threads_before)
    summary = {b: summarise(rows, b) for b in cfg.backbones}
    return {
        "benchmark": "serving",
        "config": asdict(cfg),
        "environment": {
            "device": cfg.device if not cfg.device.startswith("cuda") else torch.cuda.get_device_name(cfg.device),
            "torch": torch.__version__,
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "torch_threads": torch_threads,
            "load_average": load_average(),
            "git_revision": revision,
        },
        "summary": summary,
        "targets": check_targets(summary),
        "rows": rows,
        "wall_s": time.perf_counter() - t_start,
    }


def config_for(quick: bool, **overrides: Any) -> ServingBenchConfig:
    """The quick or full preset with overrides (None values ignored)."""
    base = QUICK if quick else FULL
    return replace(base, **{k: v for k, v in overrides.items() if v is not None})


def dumps(result: dict[str, Any]) -> str:
    """The result as indented JSON."""
    return json.dumps(result, indent=2)
