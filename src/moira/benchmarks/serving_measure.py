"""The serving benchmark's measurements on one backbone: one list of JSON-ready rows.

Row kinds:

* ``regime`` (per regime and K): resident bytes; ``activate()`` p50 / p99; *switch to first action*
  (activate a different expert, then its first inference, timed together) beside a warm step of the
  same expert and batch, in the same rounds; disk-swap also beside the raw read of an adapter file
  timed in those rounds, and beside raw reads interleaved with bare swaps (LRU off), plus LRU hits;
* ``raw_read``: the raw reads on their own;
* ``step_over_merged`` (per batch size): one expert's step under multi-LoRA (unmerged factors over the
  shared backbone) beside the same step on its merged resident copy, timed alternately;
* ``mixed_batch``: multi-LoRA throughput of one batch over several experts beside the same batch on
  one expert, timed alternately;
* ``flatness``: multi-LoRA ``activate()`` with 2 and with K_max adapters, two live regimes timed in
  alternating rounds.
"""

from __future__ import annotations

import copy
import gc
import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from moira.benchmarks.serving_backbones import Backbone
from moira.benchmarks.serving_timing import (
    alternate,
    available_bytes,
    open_regime,
    pct,
    switch_sequence,
    time_first_actions,
    time_swaps_and_reads,
    time_switches,
)
from moira.serving.tensor_batches import batch_size
from moira.serving.packed import empty_buffer
from moira.serving.registry import make_regime
from moira.serving.stats import module_bytes

REGIMES = ("resident", "disk-swap", "multi-lora")
# The disk-swap target: a switch to the first action may cost the raw read plus this many warm steps.
DISK_FLOOR_STEPS = 1.2

Progress = Callable[[str, float], None]


def _reps(bb: Backbone, cfg: Any, lm: int, mlp: int) -> int:
    return mlp if bb.name == "metaworld-mlp" else lm


def _buffer_for(files: list[Path], device: torch.device) -> torch.Tensor:
    buf = empty_buffer(max(f.stat().st_size for f in files), pin=device.type == "cuda")
    buf.fill_(0)  # touch the pages once, as the swap's reused buffer is
    return buf


def _first_action_fields(regime: Any, bb: Backbone, ids: list[str], cfg: Any, rng: random.Random,
                         device: torch.device, files: dict[str, Path] | None) -> dict[str, Any]:  # fmt: skip
    inputs = bb.inputs_for(cfg.switch_batch)
    rounds = _reps(bb, cfg, cfg.first_action_rounds, cfg.mlp_first_action_rounds)
    buf = _buffer_for(list(files.values()), device) if files else None
    t = time_first_actions(regime, ids, inputs, rounds, rng, device, files=files, buffer=buf)
    first, warm = pct(t["first"], 50), pct(t["warm"], 50)
    first_cpu, warm_cpu = pct(t["first_cpu"], 50), pct(t["warm_cpu"], 50)
    out = {
        "first_action_batch": cfg.switch_batch, "first_action_rounds": len(t["first"]),
        "first_action_p50_ms": first, "first_action_p99_ms": pct(t["first"], 99), "warm_step_p50_ms": warm,
        "first_action_over_step": first / warm if first and warm else None,
        # the same in process CPU time (contention left out): a diagnostic beside the wall-time figure
        "first_action_cpu_over_step": first_cpu / warm_cpu if first_cpu and warm_cpu else None,
    }  # fmt: skip
    if t["raw"]:
        raw = pct(t["raw"], 50)
        out.update(first_action_raw_read_p50_ms=raw, first_action_floor_ms=raw + DISK_FLOOR_STEPS * warm)
    return out


def _regime_row(name: str, k: int, bb: Backbone, cfg: Any, rng: random.Random, device: torch.device,
                base: dict, budget: int, rows: list[dict]) -> None:  # fmt: skip
    adapters = dict(list(bb.adapters.items())[:k])
    ids = list(adapters)
    files = {e: p / "adapter_model.safetensors" for e, p in adapters.items()}
    for f in files.values():  # warm the page cache: the floor and the swap both read from memory
        f.read_bytes()
    backbone_bytes = base["backbone_bytes"]
    row: dict[str, Any] = {**base, "kind": "regime", "regime": name, "k": k, "measured": True, "note": None}
    if name == "resident" and k * backbone_bytes > budget:
        row.update(
            resident_bytes=k * backbone_bytes, adapter_bytes=None, switch_p50_ms=None, switch_p99_ms=None,
            switches=0, build_s=None, measured=False,
            note=f"not built: {k} copies need {k * backbone_bytes / 1e9:.1f} GB, budget {budget / 1e9:.1f} GB; "
            f"bytes are K x backbone (analytical)",
        )  # fmt: skip
        rows.append(row)
        return
    opts = {"lru_size": 0} if name == "disk-swap" else {}
    t0 = time.perf_counter()
    with open_regime(name, bb.module, adapters, cfg.device, **opts) as regime:
        build_s = time.perf_counter() - t0
        n = cfg.disk_switches if name == "disk-swap" else cfg.switches
        switch_ms: list[float] = []
        raw_ms: list[float] = []
        if k >= 2:
            seq = switch_sequence(ids, n + 5, rng)
            if name == "disk-swap":
                raw_ms, switch_ms = time_swaps_and_reads(regime, seq, files, _buffer_for(list(files.values()), device))
            else:
                switch_ms = time_switches(regime, seq)
            row.update(_first_action_fields(regime, bb, ids, cfg, rng, device, files if name == "disk-swap" else None))
        else:
            regime.activate(ids[0])
            row["note"] = "one adapter: nothing to switch to"
        st = regime.stats()
        row.update(
            resident_bytes=st.resident_bytes, adapter_bytes=st.adapter_bytes,
            memory_ratio=st.resident_bytes / (st.backbone_bytes + st.adapter_bytes),
            switch_p50_ms=pct(switch_ms, 50), switch_p99_ms=pct(switch_ms, 99), switches=len(switch_ms),
            build_s=build_s, adapters_held=st.adapters_held,
        )  # fmt: skip
        if name == "disk-swap" and raw_ms:
            size = float(np.mean([f.stat().st_size for f in files.values()]))
            row.update(
                note="LRU off: every switch reads the adapter file (warm page cache)",
                file_bytes=size, raw_read_p50_ms=pct(raw_ms, 50), raw_read_p99_ms=pct(raw_ms, 99),
                over_raw_read=pct(switch_ms, 50) / pct(raw_ms, 50),
            )  # fmt: skip
            rows.append({**base, "kind": "raw_read", "k": k, "file_bytes": size, "reads": len(raw_ms),
                         "read_p50_ms": pct(raw_ms, 50), "read_p99_ms": pct(raw_ms, 99),
                         "read_gb_per_s": size / (pct(raw_ms, 50) / 1e3) / 1e9})  # fmt: skip
            # LRU hits: bounce between two experts with room for both.
            regime.lru_size = 2
            before = regime.stats().extra["lru_hits"]
            hits = time_switches(regime, [ids[i % 2] for i in range(min(n, 200) + 4)], warmup=4)
            got = regime.stats().extra["lru_hits"] - before
            if got < len(hits):  # a figure labelled "LRU hit" must time hits, not file reads
                raise RuntimeError(f"disk-swap LRU hits: {got} of {len(hits)} timed switches hit the LRU")
            row.update(lru_hit_p50_ms=pct(hits, 50), lru_hit_p99_ms=pct(hits, 99))
    rows.append(row)


def _multi_lora_rows(bb: Backbone, cfg: Any, device: torch.device, base: dict, progress: Progress, frac: float) -> list[dict]:
    """Step under multi-LoRA over the merged copy (per batch size) and the mixed batch, at K_max."""
    ids = list(bb.adapters)
    e0 = ids[0]
    rows: list[dict] = []
    reps = _reps(bb, cfg, cfg.throughput_reps, cfg.mlp_throughput_reps)
    # The merged copy is built first: multi-LoRA wraps the backbone's layers in place.
    merged = make_regime("resident", bb.module, {e0: bb.adapters[e0]}, device=cfg.device)
    try:
        with open_regime("multi-lora", bb.module, bb.adapters, cfg.device) as ml:
            for b in cfg.merged_batches:
                progress(f"{bb.name}: one expert's step, multi-LoRA vs merged, batch {b}", frac)
                x = bb.inputs_for(b)
                t, c = alternate({"multi": lambda x=x: ml.infer(x, e0), "merged": lambda x=x: merged.infer(x, e0)}, reps, device)
                m, r = float(np.median(t["multi"])), float(np.median(t["merged"]))
                rows.append({
                    **base, "kind": "step_over_merged", "regime": "multi-lora", "k": len(ids), "batch": b, "reps": reps,
                    "multi_lora_step_ms": m * 1e3, "merged_step_ms": r * 1e3, "ratio": m / r,
                    "cpu_ratio": float(np.median(c["multi"]) / np.median(c["merged"])),
                    "note": "one expert: unmerged stacked factors over the shared backbone vs its merged resident copy, "
                    "timed alternately",
                })  # fmt: skip
            if len(ids) >= cfg.mixed_experts:
                progress(f"{bb.name}: mixed batch over {cfg.mixed_experts} experts", frac)
                rows.append(_mixed_row(ml, bb, ids, cfg, device, base, reps))
    finally:
        merged.close()
        del merged
        gc.collect()
    return rows


def _mixed_row(regime: Any, bb: Backbone, ids: list[str], cfg: Any, device: torch.device, base: dict, reps: int) -> dict:
    inputs = bb.inputs_for(cfg.mlp_batch if bb.name == "metaworld-mlp" else cfg.lm_batch)
    n = batch_size(inputs)
    mixed_ids = [ids[i % cfg.mixed_experts] for i in range(n)]
    single_ids = [ids[0]] * n
    t, c = alternate({"single": lambda: regime.infer_batch(inputs, single_ids),
                      "mixed": lambda: regime.infer_batch(inputs, mixed_ids)}, reps, device)  # fmt: skip
    s, m = n / float(np.median(t["single"])), n / float(np.median(t["mixed"]))
    return {
        **base, "kind": "mixed_batch", "regime": "multi-lora", "k": len(ids), "experts": cfg.mixed_experts,
        "batch": n, "reps": reps, "single_samples_per_s": s, "mixed_samples_per_s": m, "ratio": m / s,
        "cpu_ratio": float(np.median(c["single"]) / np.median(c["mixed"])),
        "note": "one forward pass, rows grouped by expert (bmm over gathered factors) vs one adapter for the whole batch",
    }  # fmt: skip


def _flatness_row(bb: Backbone, cfg: Any, rng: random.Random, base: dict) -> dict:
    """Multi-LoRA switch latency with 2 and with K_max adapters, timed in alternating rounds.

    Microsecond timings drift with machine state between the K rows (measured minutes apart), so
    the ratio comes from two live regimes (the small one on a copy of the backbone) timed round by round.
    """
    paths = bb.adapters
    ids = list(paths)
    small = make_regime("multi-lora", copy.deepcopy(bb.module), dict(list(paths.items())[:2]), device=cfg.device)
    big = make_regime("multi-lora", bb.module, paths, device=cfg.device)
    try:
        t_small: list[float] = []
        t_big: list[float] = []
        per_round = max(cfg.switches // 10, 50)
        for _ in range(10):
            t_small += time_switches(small, switch_sequence(ids[:2], per_round + 5, rng))
            t_big += time_switches(big, switch_sequence(ids, per_round + 5, rng))
    finally:
        big.close()
        small.close()
        del small
        gc.collect()
    p_small, p_big = pct(t_small, 50), pct(t_big, 50)
    return {
        **base, "kind": "flatness", "regime": "multi-lora", "k_small": 2, "k_large": len(ids),
        "switch_p50_ms_small": p_small, "switch_p50_ms_large": p_big, "switches": len(t_small) + len(t_big),
        "ratio": p_big / p_small,
        "note": "two live multi-LoRA regimes timed in alternating rounds",
    }  # fmt: skip


def bench_backbone(bb: Backbone, cfg: Any, progress: Progress) -> list[dict[str, Any]]:
    """Every row of one backbone (see the module docstring)."""
    device = torch.device(cfg.device)
    bb.module.to(device)
    gc.collect()
    rows: list[dict[str, Any]] = []
    kmax = max(cfg.ks)
    budget = cfg.resident_budget_bytes or available_bytes(device) // 4
    rng = random.Random(cfg.seed)
    base = {"backbone": bb.name, "device": str(device), "backbone_bytes": module_bytes(bb.module),
            "adapters": bb.adapter_source, "rank": bb.rank}  # fmt: skip
    steps = len(cfg.ks) * len(REGIMES) + 2
    done = 0
    for k in sorted(cfg.ks):
        for name in REGIMES:
            progress(f"{bb.name}: K={k} {name}", done / steps)
            done += 1
            _regime_row(name, k, bb, cfg, rng, device, base, budget, rows)
    rows += _multi_lora_rows(bb, cfg, device, base, progress, done / steps)
    if 2 in cfg.ks and kmax > 2:
        progress(f"{bb.name}: switch flatness, K=2 vs K={kmax} interleaved", (done + 1) / steps)
        rows.append(_flatness_row(bb, cfg, rng, base))
    progress(f"{bb.name}: done", 1.0)
    return rows
