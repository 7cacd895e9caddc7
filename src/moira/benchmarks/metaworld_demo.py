"""The main job of `moira demo`: route a few instructions and run the chosen expert in Meta-World.

One instruction is the catalogue's own, one is a rephrasing the experts never saw, one is a task no
adapter was trained on. Each starts an episode of the episode engine: the pool's recommended router
chooses among the specialists (a calibrated abstention would go to the generalist),
the chosen adapter is served on the backbone (multi-LoRA regime), and the episode runs in the
simulator, action chunk by action chunk. Decision, confidence, success and timings are printed.

Usage::

    from rich.console import Console
    from moira.benchmarks.metaworld_demo import run_demo
    run_demo(Console())
"""

from __future__ import annotations

import time
from typing import Any

DEMO_ITEMS = (
    # (env name, which instruction: "original" | "perturbed" | "held_out")
    ("drawer-open-v3", "original"),
    ("button-press-topdown-v3", "perturbed"),
    ("window-close-v3", "held_out"),
)


def run_demo(console: Any = None, pool: str = "metaworld", max_steps: int = 200, seed: int = 1000) -> list[dict]:
    """Route each demo instruction, run its expert for one episode, print and return the records."""
    import torch
    from rich.console import Console
    from rich.table import Table

    from moira.benchmarks.metaworld_bench import generalist_id, specialists_pool
    from moira.benchmarks.metaworld_eval import ClosedLoop, EpisodeJob
    from moira.engine import Engine, backend_for_pool
    from moira.experts import load_pool
    from moira.routers.base import make_router
    from moira.tasks.metaworld import task_by_id

    torch.set_num_threads(1)
    console = console or Console()
    t0 = time.perf_counter()
    p = load_pool(pool)
    router = make_router(None, specialists_pool(p))  # the pool's recommended router, calibrated abstention included
    engine = Engine(router, backend_for_pool(p), fallback=generalist_id(p))
    loop = ClosedLoop(seed=seed, max_steps=max_steps)
    console.print(f"[dim]loaded pool {p.name!r} ({len(p)} experts), router and simulator in {time.perf_counter() - t0:.1f} s[/]")
    catalogue = task_by_id()
    table = Table(title="MoIRA on Meta-World: instruction → expert → one episode")
    for col in ("instruction", "kind", "routed to", "conf.", "right?", "success", "steps", "route ms", "episode s"):
        table.add_column(col)
    out = []
    for k, (task, kind) in enumerate(DEMO_ITEMS):
        info = catalogue[task]
        text = info.perturbed[0] if kind == "perturbed" else info.instruction
        t1 = time.perf_counter()
        res = loop.run(engine, [EpisodeJob(task, text, None, k)])[0]
        ep_s = time.perf_counter() - t1
        d = res.decision
        right = res.expert == p.expert_for_task(task)
        shown = res.expert + (" (fallback)" if d["fallback"] else "")
        table.add_row(text, kind, shown, f"{d['confidence']:.2f}", "yes" if right else "no",
                      "[green]yes[/]" if res.success else "[red]no[/]", str(res.steps), f"{d['latency_ms']:.1f}", f"{ep_s:.1f}")
        out.append({"task": task, "instruction": text, "kind": kind, "expert": res.expert, "confidence": d["confidence"],
                    "abstained": d["abstained"], "fallback": d["fallback"], "correct_route": right,
                    "success": res.success, "steps": res.steps, "route_ms": d["latency_ms"], "episode_s": ep_s})
    console.print(table)
    console.print(f"[dim]total {time.perf_counter() - t0:.1f} s[/]")
    return out
