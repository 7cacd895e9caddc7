"""moira: route instructions to experts, evaluate routing, inspect pools, run benchmarks.

\b
Examples:
    moira route --pool libero-spatial-goal "put the black bowl on the plate"
    moira route --pool libero-suites --router prompt --json "turn on the stove"
    moira eval routing --pool libero-suites --tasks libero --perturbed --plot confusion.png
    moira eval routing --pool gr1-embodiments --tasks my_tasks.jsonl --descriptions examples --leave-one-out
    moira pools list
    moira pools show libero-suites --json
    moira bench routing --json
    moira demo
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from moira.cli.common import err_console, handle_errors, print_json, quiet_libraries, router_config

app = typer.Typer(
    name="moira", help=__doc__, no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
    rich_markup_mode=None,
)
pools_app = typer.Typer(help="List and show expert pools.", no_args_is_help=True)
eval_app = typer.Typer(help="Evaluate routing and control.", no_args_is_help=True)
bench_app = typer.Typer(help="Benchmarks: latency, memory, closed-loop success.", no_args_is_help=True)
app.add_typer(pools_app, name="pools")
app.add_typer(eval_app, name="eval")
app.add_typer(bench_app, name="bench")


def _mount() -> None:
    # Commands that live in their own modules (each imports its heavy libraries lazily).
    from moira.cli import bench_lifelong, bench_metaworld, data, lm, pools_edit, serving, train
    from moira.cli import serve as serve_cli

    app.add_typer(lm.app, name="lm")
    app.add_typer(train.app, name="train")
    app.add_typer(data.app, name="data")
    bench_app.command("metaworld")(bench_metaworld.bench_metaworld)
    bench_app.command("serving")(serving.serving)
    app.command("serve")(serve_cli.serve)
    bench_app.command("server")(serve_cli.bench_server)
    pools_edit.mount(pools_app)
    bench_app.command("lifelong")(bench_lifelong.bench_lifelong)


_mount()

PoolOpt = Annotated[str, typer.Option("--pool", "-p", help="Built-in pool name or a pool.yaml path.")]
RouterOpt = Annotated[
    str | None, typer.Option("--router", "-r", help="embedding | prompt | cascade (default: the pool's recommended router).")
]
DescOpt = Annotated[
    str | None, typer.Option("--descriptions", "-d", help="simple | abstract | examples | all (router default if unset).")
]
ModeOpt = Annotated[str | None, typer.Option(help="Prompt-router mode: score | generate | channel.")]
ModelOpt = Annotated[str | None, typer.Option(help="Model folder (sentence-transformers for embedding, causal LM for prompt).")]
EndpointOpt = Annotated[
    str | None, typer.Option(help="OpenAI-compatible LM server base URL (vLLM, llama.cpp, Ollama), e.g. http://localhost:8080/v1.")
]
ThresholdOpt = Annotated[float | None, typer.Option(help="Abstain below this confidence (default: the pool's).")]
ShortlistOpt = Annotated[int | None, typer.Option(help="Cascade: how many experts the embedding stage shortlists.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object and nothing else on stdout.")]


def _router(pool_name: str, router: str, descriptions, mode, model, endpoint, threshold, shortlist):
    from moira.experts import load_pool
    from moira.routers import make_router

    quiet_libraries()
    pool = load_pool(pool_name)
    router = router or pool.manifest.routing.router
    cfg = router_config(router, descriptions, mode, model, endpoint, threshold, shortlist)
    return pool, make_router(router, pool, **cfg), cfg


@app.command()
@handle_errors
def route(
    instruction: Annotated[str, typer.Argument(help="The task instruction, in words.")],
    pool: PoolOpt = "libero-suites",
    router: RouterOpt = None,
    descriptions: DescOpt = None,
    mode: ModeOpt = None,
    model: ModelOpt = None,
    endpoint: EndpointOpt = None,
    threshold: ThresholdOpt = None,
    shortlist: ShortlistOpt = None,
    json: JsonOpt = False,
) -> None:
    """Route one instruction and print the decision."""
    from moira.routers import check_instruction

    check_instruction(instruction)  # refuse an empty instruction before loading any model
    _, r, _ = _router(pool, router, descriptions, mode, model, endpoint, threshold, shortlist)
    d = r.route(instruction)
    if json:
        print_json(d.to_dict())
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{d.router}: {d.instruction!r}")
    for col in ("expert", "score", "probability"):
        t.add_column(col)
    for eid, s in list(d.scores.items())[:10]:
        mark = " ← chosen" if eid == d.expert_id else ""
        t.add_row(eid + mark, f"{s:.4f}", f"{d.probabilities[eid]:.3f}")
    con = Console()
    con.print(t)
    con.print(
        f"expert: [bold]{d.expert_id}[/]  confidence {d.confidence:.3f}  abstained {d.abstained}  "
        f"latency {d.latency_ms:.1f} ms" + (f"  flags {list(d.flags)}" if d.flags else "")
    )


@eval_app.command("routing")
@handle_errors
def eval_routing(
    pool: PoolOpt = "libero-suites",
    tasks: Annotated[
        str | None,
        typer.Option(help="Catalogue name (libero, gr1, metaworld), a .jsonl task file, or a LeRobot dataset folder; default: the pool's catalogue."),
    ] = None,
    perturbed: Annotated[bool, typer.Option(help="Use the rephrased (perturbed) instructions.")] = False,
    language: Annotated[str, typer.Option(help="LIBERO instruction string: task (Task.language) | bddl.")] = "task",
    leave_one_out: Annotated[bool, typer.Option(help="Hide each instruction's own task from the examples.")] = False,
    router: RouterOpt = None,
    descriptions: DescOpt = None,
    mode: ModeOpt = None,
    model: ModelOpt = None,
    endpoint: EndpointOpt = None,
    threshold: ThresholdOpt = None,
    shortlist: ShortlistOpt = None,
    plot: Annotated[Path | None, typer.Option(help="Write the confusion matrix (with --ood: the score histogram) to this PNG.")] = None,
    ood: Annotated[
        str | None,
        typer.Option(help="Out-of-scope rows (a .yaml/.jsonl/.txt file, or 'out-of-scope' for the built-in set): report abstention and AUROC instead of macro-F1."),
    ] = None,
    split: Annotated[str, typer.Option(help="Which half of the rephrasings and out-of-scope rows: dev | test | all.")] = "all",
    json: JsonOpt = False,
) -> None:
    """Route a task set and report macro-F1, accuracy, per-expert scores, confusion and latency."""
    from moira.benchmarks.routing_eval import evaluate_routing, plot_confusion
    from moira.tasks import default_task_set, load_task_set
    from moira.tasks.splits import split_items

    p, r, cfg = _router(pool, router, descriptions, mode, model, endpoint, threshold, shortlist)
    name = tasks or default_task_set(p)
    items = split_items(load_task_set(name, p, perturbed=perturbed, language=language), split)
    label = f"{name}{'/perturbed' if perturbed else ''}{'/bddl' if language == 'bddl' else ''}" + (
        f"/{split}" if split != "all" else "")
    if ood is not None:
        _eval_ood(p, r, cfg, items, label, ood, split, plot, json)
        return
    res = evaluate_routing(r, items, leave_one_out=leave_one_out, tasks_name=label, progress=True)
    res.config = cfg | {
        "router": res.router, "pool": pool, "tasks": name, "perturbed": perturbed, "language": language,
    }
    if plot is not None:
        plot_confusion(res, plot)
        err_console.print(f"confusion matrix → {plot}")
    if json:
        print_json(res.model_dump(mode="json"))
        return
    from rich.console import Console
    from rich.table import Table

    con = Console()
    t = Table(title=f"{res.router} on {res.pool} / {label}{' (leave-one-out)' if leave_one_out else ''}")
    for col in ("expert", "precision", "recall", "f1", "support"):
        t.add_column(col, justify="right" if col != "expert" else "left")
    for eid, s in res.per_expert.items():
        t.add_row(eid, f"{s.precision:.3f}", f"{s.recall:.3f}", f"{s.f1:.3f}", str(s.support))
    con.print(t)
    ci = "" if res.macro_f1_ci is None else f" [95% {res.macro_f1_ci[0]:.2f}–{res.macro_f1_ci[1]:.2f}, tasks resampled]"
    con.print(
        f"macro-F1 [bold]{res.macro_f1:.3f}[/]{ci}  accuracy {res.accuracy:.3f}  n {res.n}  abstained {res.abstained}  "
        f"latency p50 {res.latency_ms.p50:.1f} ms  p95 {res.latency_ms.p95:.1f} ms"
    )
    wrong = [row for row in res.rows if row.predicted != row.expert]
    for row in wrong[:10]:
        con.print(f"  ✗ {row.instruction!r}: {row.expert} → {row.predicted}", highlight=False)
    if len(wrong) > 10:
        con.print(f"  … and {len(wrong) - 10} more misrouted")


def _eval_ood(p, r, cfg, items, label, ood, split, plot, json) -> None:
    from moira.benchmarks.routing_eval import evaluate_ood, plot_ood
    from moira.tasks.splits import load_out_of_scope

    res = evaluate_ood(r, items, load_out_of_scope(ood, split), tasks_name=label, ood_name=ood, split=split)
    res.config = cfg | {"router": res.router, "pool": p.name, "tasks": label, "ood": ood, "split": split}
    if plot is not None:
        plot_ood(res, plot)
        err_console.print(f"score histogram → {plot}")
    if json:
        print_json(res.model_dump(mode="json"))
        return
    from rich.console import Console

    con = Console()
    thr = "none" if res.score_threshold is None else f"{res.score_threshold:.4f}"
    con.print(f"{res.router} on {res.pool} / {label} against {ood} ({split}): score threshold {thr}")
    con.print(f"out-of-scope abstained [bold]{res.out_abstained:.1%}[/] of {res.n_out}  "
              f"in-scope abstained [bold]{res.in_abstained:.1%}[/] of {res.n_in}  "
              f"AUROC {res.auroc:.3f} (softmax confidence {res.auroc_confidence:.3f})")
    for k, v in res.out_abstained_by_kind.items():
        con.print(f"  {k}: {v:.1%} abstained")
    missed = [row for row in res.rows if row.expert is None and not row.abstained]
    for row in missed[:10]:
        con.print(f"  ✗ taken: {row.instruction!r} → {row.predicted} (score {row.support:.3f})", highlight=False)


@app.command()
@handle_errors
def calibrate(
    pool: PoolOpt = "libero-suites",
    alpha: Annotated[float, typer.Option(help="Target share of in-scope instructions that abstain (not a guarantee).")] = 0.05,
    router: Annotated[
        list[str] | None,
        typer.Option("--router", "-r", help="Router(s) to calibrate (repeatable; default: the pool's recommended router)."),
    ] = None,
    lm: Annotated[bool, typer.Option(help="Also calibrate the prompt router (SmolLM2, channel mode; slow on CPU).")] = False,
    rephrasings: Annotated[bool, typer.Option(help="Add the dev half of the pool's catalogue rephrasings to the in-scope texts.")] = True,
    dry_run: Annotated[bool, typer.Option(help="Print the records, do not write the manifest.")] = False,
    json: JsonOpt = False,
) -> None:
    """Compute calibrated abstention thresholds from the pool's in-scope texts and write them into its manifest."""
    from moira.experts import load_pool
    from moira.routers import make_router
    from moira.routers.calibration import calibration_records, write_calibration

    quiet_libraries()
    p = load_pool(pool)
    names = list(router or [p.manifest.routing.router]) + (["prompt"] if lm and "prompt" not in (router or []) else [])
    records = []
    for name in names:
        r = make_router(name, p, calibrated=False)
        err_console.print(f"calibrating {r.name} on {p.name} (alpha {alpha})")
        records += calibration_records(r, alpha=alpha, rephrasings=rephrasings)  # a cascade's stage too
    if not dry_run:
        path = write_calibration(p.source, records)
        err_console.print(f"{len(records)} calibration record(s) → {path}")
    if json:
        print_json({"pool": p.name, "calibration": records, "written": not dry_run})
        return
    for rec in records:
        typer.echo(f"{rec['router']} ({rec['model']}): score_threshold {rec['score_threshold']} "
                   f"alpha {rec['alpha']} n {rec['n']}")


@app.command()
@handle_errors
def describe(
    pool: PoolOpt = "libero-suites",
    expert: Annotated[str | None, typer.Option(help="Describe only this expert (default: every expert with examples).")] = None,
    json: JsonOpt = False,
) -> None:
    """Write meta-descriptions from each expert's example instructions (their shared shapes and slot words)."""
    from moira.experts import load_pool
    from moira.routers.describe import describe_expert, describe_pool

    p = load_pool(pool)
    out = {expert: describe_expert(p, expert)} if expert else describe_pool(p)
    if json:
        print_json({"pool": p.name, "descriptions": out})
        return
    for eid, text in out.items():
        typer.echo(f"{eid}: {text}")


@pools_app.command("list")
@handle_errors
def pools_list(json: JsonOpt = False) -> None:
    """List the built-in pools."""
    from moira.experts import builtin_pool_names, load_pool

    rows = []
    for name in builtin_pool_names():
        p = load_pool(name)
        rows.append({"name": name, "experts": p.ids, "fallback": p.fallback,
                     "backbone": p.manifest.backbone.kind if p.manifest.backbone else None,
                     "description": p.manifest.description})
    if json:
        print_json({"pools": rows})
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title="built-in pools")
    for col in ("name", "experts", "backbone", "fallback"):
        t.add_column(col)
    for r in rows:
        t.add_row(r["name"], ", ".join(r["experts"]), r["backbone"] or "-", r["fallback"] or "-")
    Console().print(t)


@pools_app.command("show")
@handle_errors
def pools_show(
    pool: Annotated[str, typer.Argument(help="Built-in pool name or a pool.yaml path.")], json: JsonOpt = False
) -> None:
    """Show a pool's manifest (experts, descriptions, tasks)."""
    from moira.experts import load_pool

    p = load_pool(pool)
    data = p.to_dict()
    if json:
        print_json(data)
        return
    import yaml
    from rich.console import Console

    Console().print(yaml.safe_dump(data, sort_keys=False, allow_unicode=True), highlight=False, markup=False)


@bench_app.command("routing")
@handle_errors
def bench_routing(
    routers: Annotated[str, typer.Option(help="Comma-separated routers to measure.")] = "embedding,prompt,cascade",
    embedding_sizes: Annotated[str, typer.Option(help="Pool sizes K for the embedding router.")] = "2,10,100,1000,10000",
    lm_sizes: Annotated[str, typer.Option(help="Pool sizes K for the prompt and cascade routers.")] = "2,8,32",
    queries: Annotated[int, typer.Option(help="Timed queries per router and size.")] = 20,
    json: JsonOpt = False,
) -> None:
    """Latency of each router as the pool grows (synthetic experts), medians and ratios in one run."""
    from moira.benchmarks.routing_bench import bench_routing as run

    quiet_libraries()
    res = run(
        routers=[r.strip() for r in routers.split(",") if r.strip()],
        embedding_sizes=_ints(embedding_sizes, "--embedding-sizes"),
        lm_sizes=_ints(lm_sizes, "--lm-sizes"),
        queries=queries,
    )
    if json:
        print_json(res)
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title="routing latency vs pool size (per query)")
    for col in ("router", "K", "p50 ms", "p95 ms"):
        t.add_column(col)
    for row in res["rows"]:
        t.add_row(row["router"], str(row["K"]), f"{row['p50_ms']:.2f}", f"{row['p95_ms']:.2f}")
    con = Console()
    con.print(t)
    for k, v in res["summary"].items():
        con.print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")


def _ints(text: str, flag: str) -> list[int]:
    from moira.errors import InputError

    try:
        vals = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise InputError(f"{flag} takes comma-separated whole numbers, got {text!r}") from None
    if not vals or min(vals) < 2:
        raise InputError(f"{flag} needs pool sizes of at least 2, got {text!r}")
    return vals


@bench_app.command("routing-table")
@handle_errors
def bench_routing_table(
    out: Annotated[Path, typer.Option(help="Folder for results.json and table.md.")] = Path("runs/routing-table"),
    pools: Annotated[str, typer.Option(help="Comma-separated pools.")] = "libero-spatial-goal,libero-suites,gr1-embodiments",
    lm: Annotated[bool, typer.Option(help="Include the prompt and cascade router rows (slow on CPU).")] = True,
) -> None:
    """The paper's Table 4 in our form: macro-F1 per router configuration, pool and instruction set."""
    from moira.benchmarks.routing_table import EMBEDDING_ROWS, LM_ROWS, run_table

    quiet_libraries()
    rows = EMBEDDING_ROWS + (LM_ROWS if lm else [])
    res = run_table(rows, tuple(p.strip() for p in pools.split(",") if p.strip()), out=out)
    typer.echo((out / "table.md").read_text(), nl=False)
    err_console.print(f"{len(res['cells'])} cells → {out / 'results.json'}")


@app.command()
@handle_errors
def demo(
    routers: Annotated[str, typer.Option(help="Comma-separated routers to demonstrate.")] = "embedding,prompt",
) -> None:
    """The main job on bundled defaults: route instructions, then run routed Meta-World experts in the simulator."""
    import time

    from rich.console import Console

    from moira.benchmarks.metaworld_demo import run_demo
    from moira.cli.demo import routing_demo

    quiet_libraries()
    con = Console()
    t0 = time.perf_counter()
    routing_demo(con, tuple(r.strip() for r in routers.split(",") if r.strip()))
    run_demo(con)
    con.print(f"[dim]demo finished in {time.perf_counter() - t0:.0f} s[/]")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
