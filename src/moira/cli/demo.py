"""``moira demo``: the main job on bundled defaults.

1. Routes a few LIBERO and GR1 instructions (rephrased ones and a held-out GR1 task among them) with
   the embedding and the prompt router and prints each decision.
2. Meta-World: a few instructions (one rephrased, one a held-out task) are routed, the chosen LoRA
   expert is made active on the shipped backbone, and it runs one episode in the simulator;
   decision, success and timing are printed.
"""

from __future__ import annotations

import time

from rich.console import Console
from rich.table import Table

# (pool, instruction, expected expert, what it shows)
ROUTING_DEMO = [
    ("libero-spatial-goal", "pick up the black bowl next to the ramekin and place it on the plate", "libero_spatial", "original"),
    ("libero-spatial-goal", "switch the stove on", "libero_goal", "rephrased"),
    ("libero-suites", "put both the alphabet soup and the tomato sauce in the basket", "libero_10", "original"),
    ("libero-suites", "grab the ketchup and drop it into the basket", "libero_object", "rephrased"),
    ("gr1-embodiments", "pick the can from the counter and place it in the sorting bin", "gr1_arms_only", "template"),
    ("gr1-embodiments", "pick up the wine bottle, place it into the cabinet and close the cabinet", "gr1_arms_waist", "held-out task"),
]


def routing_demo(console: Console, routers: tuple[str, ...] = ("embedding", "prompt")) -> list[dict]:
    """Route the demo instructions with each router; print a table; return the rows."""
    from moira.experts import load_pool
    from moira.routers import make_router

    rows = []
    pools = {name: load_pool(name) for name in dict.fromkeys(p for p, *_ in ROUTING_DEMO)}
    for rname in routers:
        t0 = time.perf_counter()
        with console.status(f"loading the {rname} router (first load of a bundled model takes a while)"):
            built = {name: make_router(rname, pool) for name, pool in pools.items()}
        console.print(f"[dim]{rname} router ready in {time.perf_counter() - t0:.1f} s[/]")
        table = Table(title=f"routing with {next(iter(built.values())).name}")
        for col in ("pool", "instruction", "kind", "expert", "conf.", "ms", "ok"):
            table.add_column(col, overflow="fold")
        for pool_name, text, expected, kind in ROUTING_DEMO:
            d = built[pool_name].route(text)
            ok = d.expert_id == expected
            rows.append({"router": d.router, "pool": pool_name, "instruction": text, "expected": expected,
                         "expert": d.expert_id, "confidence": d.confidence, "latency_ms": d.latency_ms, "ok": ok})
            table.add_row(pool_name, text, kind, d.expert_id, f"{d.confidence:.2f}", f"{d.latency_ms:.0f}",
                          "✓" if ok else f"✗ (want {expected})")
        console.print(table)
    return rows
