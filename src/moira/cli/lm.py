"""``moira lm ...``: what each debiasing step of the prompt router buys, measured.

Usage:
    moira lm ablation --pool libero-spatial-goal --json
    moira lm ablation --pool libero-suites --configs channel --descriptions simple

Each row is one ``evaluate_routing`` run (the same path as ``moira eval routing``) of one prompt
router configuration on the pool's original and perturbed instructions.
"""

from __future__ import annotations

from typing import Annotated, Any

import typer

from moira.cli.common import err_console, handle_errors, print_json, quiet_libraries

app = typer.Typer(help="Prompt-router (LM) measurements.", no_args_is_help=True)


@app.callback()
def _group() -> None:
    """Prompt-router (LM) measurements."""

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
    from moira.benchmarks.routing_eval import default_task_set, evaluate_routing
    from moira.benchmarks.tasksets import load_task_set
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
                err_console.print(f"{c} / {d} / {v} ({len(items)} instructions)")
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


@app.command("ablation")
@handle_errors
def ablation(
    pool: Annotated[str, typer.Option(help="Built-in pool name or manifest path.")] = "libero-spatial-goal",
    configs: Annotated[str, typer.Option(help=f"Comma-separated: {', '.join(ABLATION)}.")] = ",".join(
        c for c in ABLATION if c != "generate"),
    descriptions: Annotated[str, typer.Option(help="Comma-separated description kinds.")] = "simple,abstract",
    tasks: Annotated[str | None, typer.Option(help="Task set (default: the pool's catalogue).")] = None,
    variants: Annotated[str, typer.Option(help="original,perturbed or one of them.")] = "original,perturbed",
    model: Annotated[str | None, typer.Option(help="Causal LM folder or .gguf file.")] = None,
    endpoint: Annotated[str | None, typer.Option(help="OpenAI-compatible LM server URL.")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Macro-F1 of prompt-router configurations (plain → calibrated → rotations → channel)."""
    quiet_libraries()
    rows = run_ablation(pool, [c.strip() for c in configs.split(",") if c.strip()],
                        [d.strip() for d in descriptions.split(",") if d.strip()], tasks,
                        [v.strip() for v in variants.split(",") if v.strip()], model=model, endpoint=endpoint)
    if json_out:
        print_json({"pool": pool, "rows": rows, "markdown": markdown(rows)})
    else:
        typer.echo(markdown(rows))
