"""Timing primitives of the serving benchmark.

The machine is shared and drifts, so every compared pair of quantities is timed interleaved in the
same process — alternating calls or alternating rounds — and compared by medians.
"""

from __future__ import annotations

import gc
import os
import random
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from moira.serving.packed import read_into
from moira.serving.registry import make_regime


def sync(device: torch.device) -> None:
    """Wait for queued GPU work, so that wall time covers it."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def pct(xs: Sequence[float], q: float) -> float | None:
    """The ``q``-th percentile, or None for no samples."""
    return float(np.percentile(np.asarray(xs), q)) if len(xs) else None


def switch_sequence(ids: Sequence[str], n: int, rng: random.Random) -> list[str]:
    """``n`` activations, each to a different expert than the one before."""
    seq, prev = [], None
    for _ in range(n):
        prev = rng.choice([e for e in ids if e != prev])
        seq.append(prev)
    return seq


def time_switches(regime: Any, seq: Sequence[str], warmup: int = 5) -> list[float]:
    """Milliseconds of each ``activate()`` in ``seq`` after ``warmup`` untimed ones."""
    for e in seq[:warmup]:
        regime.activate(e)
    out = []
    for e in seq[warmup:]:
        t0 = time.perf_counter_ns()
        regime.activate(e)
        out.append((time.perf_counter_ns() - t0) / 1e6)
    return out


def time_swaps_and_reads(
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


def time_first_actions(
    regime: Any,
    ids: Sequence[str],
    inputs: Any,
    rounds: int,
    rng: random.Random,
    device: torch.device,
    files: dict[str, Path] | None = None,
    buffer: torch.Tensor | None = None,
    warmup: int = 3,
) -> dict[str, list[float]]:
    """Rounds of: switch to a different expert and run its first inference (timed together), then
    one warm step of that expert on the same batch (timed). With ``files`` (disk-swap), each round
    first raw-reads the file of an expert that is neither the next nor the active one — the floor
    of the swap, timed in the same round.

    Returns:
        ``first`` and ``warm`` (and ``raw`` with ``files``) wall milliseconds, one per timed round;
        ``first_cpu`` and ``warm_cpu`` the same in process CPU time.
    """
    out: dict[str, list[float]] = {"first": [], "warm": [], "raw": [], "first_cpu": [], "warm_cpu": []}
    regime.infer(inputs, ids[0])  # the first call of a backbone pays one-off costs
    for i, e in enumerate(switch_sequence([x for x in ids], rounds + warmup, rng)):
        if e == regime.active:  # the sequence starts where the warm-up left off
            continue
        if files is not None and buffer is not None:
            others = [x for x in ids if x not in (e, regime.active)] or [regime.active]
            f = files[rng.choice(others)]
            t0 = time.perf_counter_ns()
            read_into(f, buffer[: f.stat().st_size])
            raw_ms = (time.perf_counter_ns() - t0) / 1e6
        c0, t0 = time.process_time_ns(), time.perf_counter_ns()
        regime.activate(e)
        regime.infer(inputs, e)
        sync(device)
        c1, t1 = time.process_time_ns(), time.perf_counter_ns()
        regime.infer(inputs, e)
        sync(device)
        c2, t2 = time.process_time_ns(), time.perf_counter_ns()
        if i >= warmup:
            out["first"].append((t1 - t0) / 1e6)
            out["warm"].append((t2 - t1) / 1e6)
            out["first_cpu"].append((c1 - c0) / 1e6)
            out["warm_cpu"].append((c2 - c1) / 1e6)
            if files is not None:
                out["raw"].append(raw_ms)
    return out


def alternate(
    calls: dict[str, Callable[[], Any]], reps: int, device: torch.device
) -> tuple[dict[str, list[float]], dict[str, list[float]]]:
    """Wall and CPU seconds of each call, timed in alternating order (forward, then reversed, ...)
    so that machine load and cache state hit every call alike; one untimed warm-up call each first.

    CPU time (this process, all threads) leaves out the time the process waited for a core: on a
    shared, oversubscribed CPU it shows whether a wall-time ratio is compute or contention.
    """
    names = list(calls)
    for f in calls.values():
        f()
    sync(device)
    wall: dict[str, list[float]] = {k: [] for k in names}
    cpu: dict[str, list[float]] = {k: [] for k in names}
    for r in range(reps):
        for k in names if r % 2 == 0 else names[::-1]:
            c0, t0 = time.process_time(), time.perf_counter()
            calls[k]()
            sync(device)
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return wall, cpu


def available_bytes(device: torch.device) -> int:
    """Free memory of the device (host: MemAvailable)."""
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
def open_regime(name: str, module: torch.nn.Module, adapters: dict[str, Path], device: str, **opts: Any) -> Iterator[Any]:
    """A regime that is closed (backbone restored, memory freed) on exit."""
    regime = make_regime(name, module, adapters, device=device, **opts)
    try:
        yield regime
    finally:
        regime.close()
        del regime
        gc.collect()
        if torch.device(device).type == "cuda":
            torch.cuda.empty_cache()
