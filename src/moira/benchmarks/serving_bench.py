"""``moira bench serving``: memory and switch latency of every regime, measured against the floors.

For each backbone (the Meta-World MLP policy and SmolLM2-135M as a transformer trunk) and each
number of adapters K, every regime is built over K genuine PEFT adapters (random weights, written
by PEFT) and measured:

* ``resident_bytes``: every tensor the regime holds (``RegimeStats``), beside backbone + adapters;
* switch latency: wall time of ``activate()`` to a different expert, p50 / p99;
* disk-swap: with the LRU off every switch reads the adapter file; the raw read of the same files
  (open + one ``readinto`` into a preallocated buffer, warm page cache) is timed in the same run
  as its floor; LRU hits are timed too;
* mixed batches: multi-LoRA throughput over 8 experts in one batch beside a single-expert batch
  of the same size.

Resident copies that do not fit the memory budget are not built: their bytes are given
analytically (K x backbone) and the row says so (``measured: false``).
"""

from __future__ import annotations

import copy
import gc
import json
import os
import platform
import random
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from moira.provenance import git_revision
from moira.errors import InputError
from moira.serving import make_regime
from moira.serving.packed import empty_buffer, read_into
from moira.serving.stats import module_bytes
from moira.testing.serving import AdapterSpec, write_random_adapters

BACKBONES = ("metaworld-mlp", "smollm2-135m")
REGIMES = ("resident", "disk-swap", "multi-lora")
# The paper's quoted switch times, drawn on the plot for comparison.
QUOTED_MS = {"disk swap (quoted)": 10_000.0, "multi-LoRA (quoted)": 20.0}
TARGETS = {
    "hot_switch_p50_ms": ("<=", 0.2),
    "hot_switch_flatness": ("within", (0.8, 1.2)),
    "disk_swap_over_raw_read": ("<=", 2.0),
    "multi_lora_memory_ratio": ("<=", 1.1),
    "mixed_batch_throughput_ratio": (">=", 0.8),
}


@dataclass(frozen=True)
class ServingBenchConfig:
    """What ``moira bench serving`` measures."""

    # Numbers of adapters; 2 and the largest give the flatness ratio, the largest >= 8 the mixed batch.
    ks: tuple[int, ...] = (1, 2, 4, 16, 64)
    # Which backbones to run (both by default; the summary is the transformer's when it ran).
    backbones: tuple[str, ...] = BACKBONES
    # Timed switches per regime and K (after a short warm-up); in-memory switches take microseconds,
    # so thousands of them make a stable median.
    switches: int = 5000
    # Disk-swap and raw-read timings are slower; fewer of them suffice.
    disk_switches: int = 400
    # LoRA rank of the transformer's adapters (the paper's setting) and of the MLP's.
    lm_rank: int = 16
    mlp_rank: int = 8
    # Mixed-batch shape: MLP samples; transformer sequences x tokens.
    mlp_batch: int = 256
    lm_batch: int = 8
    lm_tokens: int = 16
    # Experts in the mixed batch.
    mixed_experts: int = 8
    # Timed forward passes per throughput measurement, alternating single and mixed (median taken).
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


FULL = ServingBenchConfig()
QUICK = ServingBenchConfig(
    ks=(1, 2, 16, 64), switches=2000, disk_switches=200, mlp_batch=128, lm_batch=8, lm_tokens=16, throughput_reps=8,
    mlp_throughput_reps=100,
)


# -- backbones -----------------------------------------------------------------------------------
@dataclass
class _Backbone:
    name: str
    module: nn.Module
    targets: tuple[str, ...]
    rank: int
    inputs: dict[str, Any]
    std: float


def _mlp_backbone(cfg: ServingBenchConfig) -> _Backbone:
    g = torch.Generator().manual_seed(cfg.seed)
    try:
        from moira.policies.metaworld_mlp import LORA_TARGETS, MetaWorldMLP, MetaWorldMLPConfig

        mc = MetaWorldMLPConfig()
        net: nn.Module = MetaWorldMLP(mc)
        targets = tuple(LORA_TARGETS)
        inputs = {"state": torch.randn(cfg.mlp_batch, mc.state_dim, generator=g),
                  "text": torch.randn(cfg.mlp_batch, mc.text_dim, generator=g)}  # fmt: skip
    except ImportError:  # the Meta-World policy is optional; a generic MLP of its size stands in
        from moira.testing.serving import TinyMLP

        net = TinyMLP(d_in=423, hidden=256, d_out=16, depth=3, seed=cfg.seed)
        targets = ("layers.0", "layers.1", "layers.2", "head")
        inputs = {"x": torch.randn(cfg.mlp_batch, 423, generator=g)}
    return _Backbone("metaworld-mlp", net.eval(), targets, cfg.mlp_rank, inputs, std=0.05)


def _lm_backbone(cfg: ServingBenchConfig) -> _Backbone:
    from moira.policies.lm_backbone import SMOLLM2_LORA_TARGETS, lm_inputs, load_smollm2

    model = load_smollm2()
    inputs = lm_inputs(cfg.lm_batch, cfg.lm_tokens, vocab=model.config.vocab_size, seed=cfg.seed)
    return _Backbone("smollm2-135m", model, SMOLLM2_LORA_TARGETS, cfg.lm_rank, inputs, std=0.02)


# -- measurement helpers ---------------------------------------------------------------------------
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _pct(xs: Sequence[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(xs), q)) if len(xs) else None


def _switch_sequence(ids: Sequence[str], n: int, rng: random.Random) -> list[str]:
    """``n`` activations, each to a different expert than the one before."""
    seq, prev = [], None
    for _ in range(n):
        choices = [e for e in ids if e != prev]
        prev = rng.choice(choices)
        seq.append(prev)
    return seq


def _time_switches(regime: Any, seq: Sequence[str], warmup: int = 5) -> list[float]:
    for e in seq[:warmup]:
        regime.activate(e)
    out = []
    for e in seq[warmup:]:
        t0 = time.perf_counter_ns()
        regime.activate(e)
        out.append((time.perf_counter_ns() - t0) / 1e6)
    return out


def _time_swaps_and_reads(
    regime: Any, seq: Sequence[str], files: dict[str, Path], buffer: torch.Tensor, warmup: int = 4
) -> tuple[list[float], list[float]]:
    """Raw reads (the floor) and disk swaps, interleaved step by step so that machine load hits
    both alike. Step i raw-reads the file of ``seq[i]`` and swaps to ``seq[i + n/2]``: the same
    files overall, but never one that was read a moment ago (it could still sit in the CPU cache)."""
    n = len(seq)
    off = n // 2 if (n // 2) % 2 else n // 2 + 1  # odd: with two experts, the other one's file
    raw, swap = [], []
    for i in range(n):
        f = files[seq[i]]
        target = seq[(i + off) % n]
        switches = target != regime.active  # False only where the rotation wraps around
        t0 = time.perf_counter_ns()
        read_into(f, buffer[: f.stat().st_size])
        t1 = time.perf_counter_ns()
        regime.activate(target)
        t2 = time.perf_counter_ns()
        if i >= warmup and switches:
            raw.append((t1 - t0) / 1e6)
            swap.append((t2 - t1) / 1e6)
    return raw, swap


def _available_bytes(device: torch.device) -> int:
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(free)
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


@contextmanager
def _regime(name: str, bb: _Backbone, adapters: dict[str, Path], device: str, **opts: Any) -> Iterator[Any]:
    regime = make_regime(name, bb.module, adapters, device=device, **opts)
    try:
        yield regime
    finally:
        regime.close()
        del regime
        gc.collect()
        if torch.device(device).type == "cuda":
            torch.cuda.empty_cache()


def _paired_throughput(
    fa: Callable[[], Any], fb: Callable[[], Any], n: int, reps: int, device: torch.device
) -> tuple[float, float]:
    """Samples per second of two calls, timed alternately (so machine load hits both alike);
    median over ``reps`` timed calls each, after one warm-up call each."""
    fa(), fb()
    _sync(device)
    ta, tb = [], []
    for _ in range(reps):
        for f, out in ((fa, ta), (fb, tb)):
            t0 = time.perf_counter()
            f()
            _sync(device)
            out.append(time.perf_counter() - t0)
    return n / float(np.median(ta)), n / float(np.median(tb))


# -- the benchmark ---------------------------------------------------------------------------------
Progress = Callable[[str, float], None]


def _bench_backbone(bb: _Backbone, cfg: ServingBenchConfig, tmp: Path, progress: Progress) -> list[dict[str, Any]]:
    device = torch.device(cfg.device)
    bb.module.to(device)
    rows: list[dict[str, Any]] = []
    kmax = max(cfg.ks)
    specs = [AdapterSpec(r=bb.rank, alpha=2 * bb.rank, targets=bb.targets, seed=cfg.seed + i, std=bb.std) for i in range(kmax)]
    progress(f"{bb.name}: writing {kmax} PEFT adapters", 0.0)
    paths = write_random_adapters(bb.module.cpu(), tmp / bb.name, specs)
    bb.module.to(device)
    gc.collect()
    backbone_bytes = module_bytes(bb.module)
    budget = cfg.resident_budget_bytes or _available_bytes(device) // 4
    rng = random.Random(cfg.seed)
    steps = len(cfg.ks) * len(REGIMES)
    done = 0
    base = {"backbone": bb.name, "device": str(device), "backbone_bytes": backbone_bytes}

    for k in sorted(cfg.ks):
        adapters = dict(list(paths.items())[:k])
        ids = list(adapters)
        files = [p / "adapter_model.safetensors" for p in adapters.values()]
        for f in files:  # warm the page cache: the floor and the swap both read from memory
            f.read_bytes()
        for name in REGIMES:
            progress(f"{bb.name}: K={k} {name}", done / steps)
            done += 1
            row: dict[str, Any] = {**base, "kind": "regime", "regime": name, "k": k, "measured": True, "note": None}
            if name == "resident" and k * backbone_bytes > budget:
                row.update(
                    resident_bytes=k * backbone_bytes, adapter_bytes=None, switch_p50_ms=None, switch_p99_ms=None,
                    switches=0, build_s=None, measured=False,
                    note=f"not built: {k} copies need {k * backbone_bytes / 1e9:.1f} GB, budget {budget / 1e9:.1f} GB; "
                    f"bytes are K x backbone (analytical)",
                )  # fmt: skip
                rows.append(row)
                continue
            opts = {"lru_size": 0} if name == "disk-swap" else {}
            t0 = time.perf_counter()
            with _regime(name, bb, adapters, cfg.device, **opts) as regime:
                build_s = time.perf_counter() - t0
                n = cfg.disk_switches if name == "disk-swap" else cfg.switches
                switch_ms: list[float] = []
                raw_ms: list[float] = []
                if k >= 2:
                    seq = _switch_sequence(ids, n + 5, rng)
                    if name == "disk-swap":
                        by_id = dict(zip(ids, files, strict=True))
                        buf = empty_buffer(max(f.stat().st_size for f in files), pin=device.type == "cuda")
                        buf.fill_(0)  # touch the pages once, as the swap's reused buffer is
                        raw_ms, switch_ms = _time_swaps_and_reads(regime, seq, by_id, buf)
                    else:
                        switch_ms = _time_switches(regime, seq)
                else:
                    regime.activate(ids[0])
                st = regime.stats()
                row.update(
                    resident_bytes=st.resident_bytes, adapter_bytes=st.adapter_bytes,
                    memory_ratio=st.resident_bytes / (st.backbone_bytes + st.adapter_bytes),
                    switch_p50_ms=_pct(switch_ms, 50), switch_p99_ms=_pct(switch_ms, 99), switches=len(switch_ms),
                    build_s=build_s, adapters_held=st.adapters_held,
                )  # fmt: skip
                if k == 1:
                    row["note"] = "one adapter: nothing to switch to"
                if name == "disk-swap" and raw_ms:
                    size = float(np.mean([f.stat().st_size for f in files]))
                    row.update(
                        note="LRU off: every switch reads the adapter file (warm page cache)",
                        file_bytes=size, raw_read_p50_ms=_pct(raw_ms, 50), raw_read_p99_ms=_pct(raw_ms, 99),
                        over_raw_read=_pct(switch_ms, 50) / _pct(raw_ms, 50),
                    )  # fmt: skip
                    rows.append({**base, "kind": "raw_read", "k": k, "file_bytes": size, "reads": len(raw_ms),
                                 "read_p50_ms": _pct(raw_ms, 50), "read_p99_ms": _pct(raw_ms, 99),
                                 "read_gb_per_s": size / (_pct(raw_ms, 50) / 1e3) / 1e9})  # fmt: skip
                    # LRU hits: bounce between two experts with room for both.
                    regime.lru_size = 2
                    hits = _time_switches(regime, [ids[i % 2] for i in range(min(n, 200) + 4)], warmup=4)
                    row.update(lru_hit_p50_ms=_pct(hits, 50), lru_hit_p99_ms=_pct(hits, 99))
                rows.append(row)
                if name == "multi-lora" and k == kmax and k >= cfg.mixed_experts:
                    progress(f"{bb.name}: mixed batch over {cfg.mixed_experts} experts", done / steps)
                    rows.append(_mixed_row(regime, bb, ids, cfg, device, base))

    if 2 in cfg.ks and kmax > 2:
        progress(f"{bb.name}: switch flatness, K=2 vs K={kmax} interleaved", 1.0)
        rows.append(_flatness_row(bb, paths, cfg, rng, base))
    progress(f"{bb.name}: done", 1.0)
    return rows


def _flatness_row(bb: _Backbone, paths: dict[str, Path], cfg: ServingBenchConfig, rng: random.Random, base: dict) -> dict:
    """Multi-LoRA switch latency with 2 and with K_max adapters, timed in alternating rounds.

    Microsecond timings drift with machine state between the K rows (measured minutes apart), so
    the flatness ratio comes from two live regimes (the small one on a copy of the backbone) timed
    round by round.
    """
    kmax = len(paths)
    ids = list(paths)
    small = make_regime("multi-lora", copy.deepcopy(bb.module), dict(list(paths.items())[:2]), device=cfg.device)
    big = make_regime("multi-lora", bb.module, paths, device=cfg.device)
    try:
        t_small: list[float] = []
        t_big: list[float] = []
        per_round = max(cfg.switches // 10, 50)
        for _ in range(10):
            t_small += _time_switches(small, _switch_sequence(ids[:2], per_round + 5, rng))
            t_big += _time_switches(big, _switch_sequence(ids, per_round + 5, rng))
    finally:
        big.close()
        small.close()
        del small
        gc.collect()
    p_small, p_big = _pct(t_small, 50), _pct(t_big, 50)
    return {
        **base, "kind": "flatness", "regime": "multi-lora", "k_small": 2, "k_large": kmax,
        "switch_p50_ms_small": p_small, "switch_p50_ms_large": p_big, "switches": len(t_small) + len(t_big),
        "ratio": p_big / p_small,
        "note": "two live multi-LoRA regimes timed in alternating rounds",
    }  # fmt: skip


def _mixed_row(regime: Any, bb: _Backbone, ids: list[str], cfg: ServingBenchConfig, device: torch.device, base: dict) -> dict:
    inputs = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in bb.inputs.items()}
    n = next(v.shape[0] for v in inputs.values() if isinstance(v, torch.Tensor))
    mixed_ids = [ids[i % cfg.mixed_experts] for i in range(n)]
    single_ids = [ids[0]] * n
    s, m = _paired_throughput(
        lambda: regime.infer_batch(inputs, single_ids), lambda: regime.infer_batch(inputs, mixed_ids),
        n, cfg.mlp_throughput_reps if bb.name == "metaworld-mlp" else cfg.throughput_reps, device,
    )  # fmt: skip
    return {
        **base, "kind": "mixed_batch", "regime": "multi-lora", "k": len(ids), "experts": cfg.mixed_experts,
        "batch": n, "single_samples_per_s": s, "mixed_samples_per_s": m, "ratio": m / s,
        "note": "one forward pass with per-sample gathered LoRA factors (bmm) vs one adapter for the whole batch",
    }  # fmt: skip


def summarise(rows: list[dict[str, Any]], backbone: str) -> dict[str, Any]:
    """The headline numbers of one backbone (see the module docstring); None where not measured."""

    def get(regime: str, k: int, key: str) -> Any:
        for r in rows:
            if r["backbone"] == backbone and r.get("kind") == "regime" and r["regime"] == regime and r["k"] == k:
                return r.get(key)
        return None

    ks = sorted({r["k"] for r in rows if r["backbone"] == backbone and r.get("kind") == "regime"})
    if not ks:
        return {}
    kmax = ks[-1]
    p2, pmax = get("multi-lora", 2, "switch_p50_ms"), get("multi-lora", kmax, "switch_p50_ms")
    mixed = [r for r in rows if r["backbone"] == backbone and r.get("kind") == "mixed_batch"]
    flat = [r for r in rows if r["backbone"] == backbone and r.get("kind") == "flatness"]
    flatness = flat[0]["ratio"] if flat else ((pmax / p2) if (p2 and pmax) else None)
    disk = [r["over_raw_read"] for r in rows if r["backbone"] == backbone and r.get("kind") == "regime"
            and r["regime"] == "disk-swap" and r.get("over_raw_read") is not None]  # fmt: skip
    return {
        "backbone": backbone,
        "k_max": kmax,
        "hot_switch_p50_ms": pmax,
        "hot_switch_flatness": flatness,
        "hot_switch_flatness_from_rows": (pmax / p2) if (p2 and pmax) else None,
        "disk_swap_over_raw_read": get("disk-swap", kmax, "over_raw_read"),
        "disk_swap_over_raw_read_worst": max(disk) if disk else None,
        "disk_swap_p50_ms": get("disk-swap", kmax, "switch_p50_ms"),
        "raw_read_p50_ms": get("disk-swap", kmax, "raw_read_p50_ms"),
        "lru_hit_p50_ms": get("disk-swap", kmax, "lru_hit_p50_ms"),
        "multi_lora_memory_ratio": get("multi-lora", kmax, "memory_ratio"),
        "mixed_batch_throughput_ratio": mixed[0]["ratio"] if mixed else None,
        "resident_bytes_at_k_max": {
            reg: get(reg, kmax, "resident_bytes") for reg in REGIMES
        },
    }


def check_targets(summary: dict[str, Any]) -> dict[str, Any]:
    """Each target with its value and whether it is met (None: not measured)."""
    out = {}
    for key, (op, goal) in TARGETS.items():
        v = summary.get(key)
        if v is None:
            met = None
        elif op == "<=":
            met = v <= goal
        elif op == ">=":
            met = v >= goal
        else:
            met = goal[0] <= v <= goal[1]
        out[key] = {"value": v, "target": f"{op} {goal}", "met": met}
    return out


def _run_all(cfg: ServingBenchConfig, progress: Progress) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    makers = {"metaworld-mlp": _mlp_backbone, "smollm2-135m": _lm_backbone}
    with tempfile.TemporaryDirectory(prefix="moira-serving-") as tmp:
        for name in cfg.backbones:
            progress(f"{name}: loading backbone", 0.0)
            bb = makers[name](cfg)
            rows += _bench_backbone(bb, cfg, Path(tmp), progress)
            del bb
            gc.collect()
    return rows


def run_serving_bench(cfg: ServingBenchConfig, progress: Progress | None = None) -> dict[str, Any]:
    """Run the benchmark; returns one JSON-ready object (``config``, ``summary``, ``rows``, ...)."""
    progress = progress or (lambda msg, frac: None)
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"device {cfg.device!r} requested but CUDA is not available; use --device cpu")
    t_start = time.perf_counter()
    threads_before = torch.get_num_threads()
    if cfg.threads and not cfg.device.startswith("cuda"):
        torch.set_num_threads(cfg.threads)
    try:
        rows = _run_all(cfg, progress)
        torch_threads = torch.get_num_threads()
    finally:
        torch.set_num_threads(threads_before)
    by_backbone = {b: summarise(rows, b) for b in cfg.backbones}

    headline = "smollm2-135m" if "smollm2-135m" in cfg.backbones else cfg.backbones[0]
    summary = by_backbone[headline]
    return {
        "benchmark": "serving",
        "config": asdict(cfg),
        "environment": {
            "device": cfg.device if not cfg.device.startswith("cuda") else torch.cuda.get_device_name(cfg.device),
            "torch": torch.__version__,
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "torch_threads": torch_threads,
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
            "git_revision": git_revision(short=True),
        },
        "summary": summary,
        "targets": check_targets(summary),
        "summary_by_backbone": by_backbone,
        "rows": rows,
        "wall_s": time.perf_counter() - t_start,
    }


def plot_memory_vs_switch(result: dict[str, Any], path: str | Path) -> Path:
    """The paper's Figure 3, measured: resident memory (x) against switch latency p50 (y), per regime."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    backbones = result["config"]["backbones"]
    fig, axes = plt.subplots(1, len(backbones), figsize=(6.2 * len(backbones), 4.6), squeeze=False)
    colors = {"resident": "tab:red", "disk-swap": "tab:blue", "multi-lora": "tab:green"}
    for ax, bb in zip(axes[0], backbones, strict=True):
        rows = [r for r in result["rows"] if r["backbone"] == bb and r.get("kind") == "regime"]
        for reg in REGIMES:
            pts = sorted((r["resident_bytes"] / 1e6, r["switch_p50_ms"], r["k"]) for r in rows
                         if r["regime"] == reg and r["measured"] and r.get("switch_p50_ms"))  # fmt: skip
            if not pts:
                continue
            xs, ys, ks = zip(*pts, strict=True)
            ax.plot(xs, ys, "o-", color=colors[reg], label=reg)
            for x, y, k in pts:
                ax.annotate(f"K={k}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
            if reg == "disk-swap":
                hits = [(r["resident_bytes"] / 1e6, r["lru_hit_p50_ms"]) for r in rows
                        if r["regime"] == reg and r.get("lru_hit_p50_ms")]  # fmt: skip
                if hits:
                    hx, hy = zip(*sorted(hits), strict=True)
                    ax.plot(hx, hy, "s--", color=colors[reg], alpha=0.5, label="disk-swap, LRU hit")
        analytic = [(r["resident_bytes"] / 1e6, r["k"]) for r in rows if r["regime"] == "resident" and not r["measured"]]
        for x, k in analytic:
            ax.axvline(x, color=colors["resident"], ls=":", lw=0.8)
            ax.annotate(f"resident K={k}\n(not built)", (x, 1), fontsize=7, color=colors["resident"], rotation=90,
                        xycoords=("data", "axes fraction"), va="top", ha="right")  # fmt: skip
        raw = [r["read_p50_ms"] for r in result["rows"] if r["backbone"] == bb and r.get("kind") == "raw_read"]
        if raw:
            ax.axhline(float(np.median(raw)), color="gray", ls="--", lw=0.8, label="raw read of the adapter file (floor)")
        for label, ms in QUOTED_MS.items():
            ax.axhline(ms, color="black", ls=":", lw=0.8)
            ax.annotate(label, (0.01, ms), xycoords=("axes fraction", "data"), fontsize=7, va="bottom")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("resident memory (MB)")
        ax.set_ylabel("switch latency p50 (ms)")
        ax.set_title(f"{bb} ({result['environment']['device']})")
        ax.grid(True, which="both", alpha=0.2)
        ax.legend(fontsize=7, loc="center right")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def markdown_table(result: dict[str, Any]) -> str:
    """The rows as a Markdown table (for the README)."""
    lines = [
        "| backbone | regime | K | resident MB | switch p50 ms | switch p99 ms | note |",
        "|---|---|---:|---:|---:|---:|---|",
    ]

    def f(v: Any, nd: int = 3) -> str:
        return "—" if v is None else f"{v:.{nd}f}"

    for r in result["rows"]:
        if r.get("kind") != "regime":
            continue
        note = r.get("note") or ""
        if r.get("over_raw_read") is not None:
            note = f"{r['over_raw_read']:.2f}x raw read ({r['raw_read_p50_ms']:.3f} ms); LRU hit {f(r.get('lru_hit_p50_ms'))} ms"
        lines.append(
            f"| {r['backbone']} | {r['regime']} | {r['k']} | {r['resident_bytes'] / 1e6:.1f} | {f(r['switch_p50_ms'])} | "
            f"{f(r['switch_p99_ms'])} | {note} |"
        )
    for r in result["rows"]:
        if r.get("kind") == "flatness":
            lines.append(
                f"| {r['backbone']} | multi-lora switch flatness | 2 vs {r['k_large']} | | {f(r['switch_p50_ms_small'], 4)} vs "
                f"{f(r['switch_p50_ms_large'], 4)} | | K={r['k_large']} / K=2 = {r['ratio']:.2f} (alternating rounds) |"
            )
        if r.get("kind") == "mixed_batch":
            lines.append(
                f"| {r['backbone']} | multi-lora mixed batch | {r['k']} | | | | {r['experts']} experts: "
                f"{r['mixed_samples_per_s']:.0f}/s vs one expert {r['single_samples_per_s']:.0f}/s = {r['ratio']:.2f}x |"
            )
    return "\n".join(lines)


def config_for(quick: bool, **overrides: Any) -> ServingBenchConfig:
    """The quick or full preset with overrides (None values ignored)."""
    base = QUICK if quick else FULL
    return replace(base, **{k: v for k, v in overrides.items() if v is not None})


def dumps(result: dict[str, Any]) -> str:
    return json.dumps(result, indent=2)
