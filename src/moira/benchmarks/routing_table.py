"""The paper's Table 4 in our form: macro-F1 of router × mode × description kind, per pool, on
original and perturbed instructions, plus leave-one-out rows for example-based routing.

Every cell is one ``evaluate_routing`` run, exactly what ``moira eval routing`` does; the table
writer only arranges the results.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from moira.provenance import git_revision
from moira.benchmarks.routing_eval import evaluate_routing
from moira.tasks import default_task_set, load_task_set
from moira.experts import load_pool


@dataclass(frozen=True)
class TableRow:
    """One row of the table: a router configuration."""

    # Registered router name.
    router: str
    # make_router keyword arguments (mode, descriptions, ...).
    config: dict[str, Any] = field(default_factory=dict)
    # Hide each instruction's own task from the examples.
    leave_one_out: bool = False
    # Only these pools (None: all of the table's pools); for rows too slow to run everywhere.
    pools: tuple[str, ...] | None = None

    @property
    def label(self) -> str:
        parts = [self.router, *(str(v) for k, v in sorted(self.config.items()) if k in ("mode", "descriptions"))]
        extra = [f"{k}={v}" for k, v in sorted(self.config.items()) if k not in ("mode", "descriptions")]
        return "/".join(parts) + (f" ({', '.join(extra)})" if extra else "") + (" LOO" if self.leave_one_out else "")


POOLS = ("libero-spatial-goal", "libero-suites", "gr1-embodiments")

EMBEDDING_ROWS = [
    TableRow("embedding", {"descriptions": "simple"}),
    TableRow("embedding", {"descriptions": "abstract"}),
    TableRow("embedding", {"descriptions": "examples"}),
    TableRow("embedding", {"descriptions": "all"}),
    TableRow("embedding", {"descriptions": "examples"}, leave_one_out=True),
]


def run_table(rows: list[TableRow], pools: tuple[str, ...] = POOLS, out: Path | None = None) -> dict[str, Any]:
    """Evaluate every row on every pool × {original, perturbed}; write results.json and table.md."""
    from moira.routers import make_router

    cells = []
    plan = [(row, p, pert) for row in rows for p in pools for pert in (False, True) if row.pools is None or p in row.pools]
    console = Console(stderr=True)
    cols = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    routers: dict[tuple, Any] = {}
    with Progress(*cols, console=console) as bar:
        job = bar.add_task("routing table", total=len(plan))
        for row, pool_name, pert in plan:
            bar.update(job, description=f"{row.label} · {pool_name} · {'perturbed' if pert else 'original'}")
            pool = load_pool(pool_name)
            key = (row.router, json.dumps(row.config, sort_keys=True), pool_name)
            if key not in routers:
                routers[key] = make_router(row.router, pool, **row.config)
            name = default_task_set(pool)
            items = load_task_set(name, pool, perturbed=pert)
            t0 = time.perf_counter()
            res = evaluate_routing(routers[key], items, leave_one_out=row.leave_one_out, tasks_name=name, progress=False)
            cells.append({"row": row.label, "router": res.router, "config": row.config,
                          "leave_one_out": row.leave_one_out, "pool": pool_name, "perturbed": pert, "n": res.n,
                          "macro_f1": res.macro_f1, "accuracy": res.accuracy,
                          "latency_p50_ms": res.latency_ms.p50, "seconds": time.perf_counter() - t0})
            bar.advance(job)
    result = {"git_revision": git_revision(), "machine": platform.platform(), "pools": list(pools), "cells": cells}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(result, indent=2))
        (out / "table.md").write_text(markdown_table(result))
    return result


def markdown_table(result: dict[str, Any]) -> str:
    """Rows = router configuration, columns = pool × {orig, pert}; cells = macro-F1."""
    pools = result["pools"]
    head = "| router / mode / descriptions | " + " | ".join(f"{p} orig | {p} pert" for p in pools) + " |"
    sep = "|---|" + "---:|" * (2 * len(pools))
    by = {(c["row"], c["pool"], c["perturbed"]): c for c in result["cells"]}
    labels = list(dict.fromkeys(c["row"] for c in result["cells"]))
    lines = [head, sep]
    for lab in labels:
        vals = []
        for p in pools:
            for pert in (False, True):
                c = by.get((lab, p, pert))
                vals.append(f"{c['macro_f1']:.2f}" if c else "–")
        lines.append(f"| {lab} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"
# SmolLM2-135M rows: channel is the prompt router's default (see routers/prompt.py); score mode
# with its default debiasing (calibration, two orderings); generate (the paper's form) is slow on
# CPU, so it runs on the paper's LIBERO pool only.
LM_ROWS = [
    TableRow("prompt", {"mode": "channel", "descriptions": "simple"}),
    TableRow("prompt", {"mode": "channel", "descriptions": "abstract"}),
    TableRow("prompt", {"mode": "score", "descriptions": "simple"}),
    TableRow("prompt", {"mode": "score", "descriptions": "abstract"}),
    TableRow("prompt", {"mode": "generate", "descriptions": "simple"}, pools=("libero-spatial-goal",)),
    TableRow("cascade", {"mode": "channel", "descriptions": "simple", "shortlist": 2}, pools=("libero-suites",)),
]
