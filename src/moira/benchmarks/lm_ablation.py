"""What each debiasing step of the prompt router buys, measured (``moira lm ablation``).

Each row is one ``evaluate_routing`` run (the same path as ``moira eval routing``) of one prompt
router configuration on the pool's original and perturbed instructions.
"""

from __future__ import annotations

from typing import Any

from rich.console import Console

_console = Console(stderr=True)

# name -> PromptRouter options; the ladder from "asked plainly" to the default.
ABLATION: dict[str, dict[str, Any]] = {
    "score-plain": {"mode": "score", "shots": 0, "calibrate": False, "permutations": 1},
    "score-shots": {"mode": "score", "shots": 2, "calibrate": False, "permutations": 1},
    "score-shots-cal": {"mode": "score", "shots": 2, "calibrate": True, "permutations": 1},
    "score-shots-perm2": {"mode": "score", "shots": 2, "calibrate": False, "permutations": 2},
    "score-shots-cal-perm2": {"mode": "score", "shots": 2, "calibrate": True, "permutations": 2},
    "channel": {"mode": "channel", "calibrate": False},
    "channel-cal": {"mode": "channel", "calibrate": True},
    "generate": {"mode": "generate", "shots": 2, "permutations": 1},
}


def run_ablation(pool_name: str, configs: list[str], descriptions: list[str], tasks: str | None,
                 variants: list[str], model: str | None = None, endpoint: str | None = None) -> list[dict[str, Any]]:
    """One row per (config, description kind, variant): macro-F1, accuracy, n, latency p50."""
    from moira.benchmarks.routing_eval import evaluate_routing
    from moira.tasks import default_task_set, load_task_set
    from moira.errors import UnknownNameError
    from moira.experts import load_pool
    from moira.routers import make_router

    for c in configs:
        if c not in ABLATION:
            raise UnknownNameError("ablation config", c, ABLATION)
    pool = load_pool(pool_name)
    tasks = tasks or default_task_set(pool)
    sets = {v: load_task_set(tasks, pool, perturbed=(v == "perturbed")) for v in variants}
    rows = []
    for c in configs:
        for d in descriptions:
            router = make_router("prompt", pool, descriptions=d, model=model, endpoint=endpoint, **ABLATION[c])
            for v, items in sets.items():
                _console.print(f"{c} / {d} / {v} ({len(items)} instructions)")
                res = evaluate_routing(router, items, tasks_name=tasks)
                rows.append({"config": c, **ABLATION[c], "descriptions": d, "variant": v, "router": router.name,
                             "macro_f1": res.macro_f1, "accuracy": res.accuracy, "n": res.n,
                             "p50_ms": res.latency_ms.p50,
                             "unparseable": sum("unparseable" in r.flags for r in res.rows)})
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    """config × descriptions rows, one macro-F1 column per variant."""
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    keys = list(dict.fromkeys((r["config"], r["descriptions"]) for r in rows))
    out = ["| config | descriptions | " + " | ".join(variants) + " |", "|---|---|" + "---|" * len(variants)]
    for c, d in keys:
        cells = [next((f"{r['macro_f1']:.2f}" for r in rows if (r["config"], r["descriptions"], r["variant"]) == (c, d, v)), "")
                 for v in variants]
        out.append(f"| {c} | {d} | " + " | ".join(cells) + " |")
    return "\n".join(out)
