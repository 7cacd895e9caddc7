"""moira: route instructions to experts, evaluate routing, inspect pools, run benchmarks.

\b
Examples:
    moira route --pool libero-spatial-goal "put the black bowl on the plate"
    moira route --pool libero-suites --router prompt --json "turn on the stove"
    moira eval routing --pool libero-suites --tasks libero --perturbed --plot confusion.png
    moira eval routing --pool gr1-embodiments --tasks my_tasks.jsonl --descriptions examples --leave-one-out
    moira eval routing --pool metaworld --tasks routing-dev --split dev --leave-one-out    # macro-F1 per style
    moira eval routing --pool metaworld --tasks routing-dev --split dev --ood routing-dev  # abstention per style and kind
    moira pools init my-pool && moira calibrate --pool my-pool/pool.yaml
    moira pools check my-pool/pool.yaml
    moira pools show libero-suites > pool.yaml
    moira bench routing --json
    moira demo
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from rich.markup import escape

from moira.cli.common import err_console, handle_errors, print_json, quiet_libraries, router_config

app = typer.Typer(
    name="moira", help=__doc__, no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
    rich_markup_mode=None,
)
eval_app = typer.Typer(help="Evaluate routing and control.", no_args_is_help=True)
bench_app = typer.Typer(help="Benchmarks: latency, memory, closed-loop success.", no_args_is_help=True)
app.add_typer(eval_app, name="eval")
app.add_typer(bench_app, name="bench")


def _mount() -> None:
    # Commands that live in their own modules (each imports its heavy libraries lazily).
    from moira.cli import bench_lifelong, bench_metaworld, data, lm, pools, pools_edit, serving, train
    from moira.cli import serve as serve_cli

    app.add_typer(pools.app, name="pools")
    app.add_typer(lm.app, name="lm")
    app.add_typer(train.app, name="train")
    app.add_typer(data.app, name="data")
    bench_app.command("metaworld")(bench_metaworld.bench_metaworld)
    bench_app.command("serving")(serving.serving)
    app.command("serve")(serve_cli.serve)
    bench_app.command("server")(serve_cli.bench_server)
    bench_app.command("ray")(serve_cli.bench_ray)
    pools_edit.mount(pools.app)
    bench_app.command("lifelong")(bench_lifelong.bench_lifelong)


_mount()

PoolOpt = Annotated[str, typer.Option("--pool", "-p", help="Built-in pool name (`moira pools list`) or a pool.yaml path.")]
RouterOpt = Annotated[
    str | None,
    typer.Option("--router", "-r", help="embedding (MiniLM similarity to the experts' texts) | prompt (SmolLM2 reads the "
                 "descriptions) | cascade (MiniLM, then the LM on near-ties or novel instructions). Default: the "
                 "pool's recommended router (routing.router in its manifest)."),
]
DescOpt = Annotated[
    str | None,
    typer.Option("--descriptions", "-d", help="Which expert texts the router reads: simple | abstract (the two "
                 "meta-descriptions) | examples (the example instructions) | all (both). Default: the pool's "
                 "routing.descriptions for its own router, else the router's."),
]
ModeOpt = Annotated[
    str | None,
    typer.Option(help="Prompt and cascade routers: channel (how well each expert's description explains the "
                 "instruction; default) | score (the log-probability of each expert's label) | generate (the LM "
                 "writes an answer)."),
]
ModelOpt = Annotated[
    str | None,
    typer.Option(help="Another model folder: a sentence-transformers model for the embedding router, a causal LM "
                 "(folder or .gguf file) for the prompt and cascade routers. Default: the bundled MiniLM and SmolLM2-135M."),
]
EndpointOpt = Annotated[
    str | None, typer.Option(help="OpenAI-compatible LM server base URL (vLLM, llama.cpp, Ollama), e.g. http://localhost:8080/v1.")
]
ThresholdOpt = Annotated[
    float | None,
    typer.Option(help="An extra abstention gate on the softmax confidence (the top probability, 0-1): a decision "
                 "below it abstains even when its best score passes the calibrated threshold. Default: the "
                 "pool's confidence_threshold (0: off). Out-of-scope requests are caught by the calibrated score "
                 "threshold (`moira calibrate`), not by this."),
]
ShortlistOpt = Annotated[
    int | None, typer.Option(help="Cascade: how many of MiniLM's best experts the LM chooses among (default 4).")
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object and nothing else on stdout.")]


def _router(p, router: str | None, descriptions, mode, model, endpoint, threshold, shortlist):
    """(router, the options the user set) for an already loaded pool: a bad pool or task file is refused
    before this loads any model. Warns on stderr when the router cannot abstain (no calibration)."""
    from moira.routers import make_router
    from moira.routers.calibration import calibration_warning

    quiet_libraries()
    router = router or p.manifest.routing.router
    cfg = router_config(router, descriptions, mode, model, endpoint, threshold, shortlist)
    r = make_router(router, p, **cfg)
    warning = calibration_warning(p, r)
    if warning:
        err_console.print(f"[bold yellow]warning:[/] {escape(warning)}", soft_wrap=True, highlight=False)
    return r, cfg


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
    """Route one instruction: the expert that runs (or, when the router abstains, the fallback or a refusal, with
    the score and threshold that decided), then the ranking."""
    from moira.experts import load_pool
    from moira.routers import check_instruction

    check_instruction(instruction)  # refuse an empty instruction, then a bad pool, before loading any model
    p = load_pool(pool)
    r, _ = _router(p, router, descriptions, mode, model, endpoint, threshold, shortlist)
    d = r.route(instruction)
    from moira.cli.decision import decision_json, print_decision

    if json:
        print_json(decision_json(d))
        return
    print_decision(d)


@eval_app.command("routing")
@handle_errors
def eval_routing(
    pool: PoolOpt = "libero-suites",
    tasks: Annotated[
        str | None,
        typer.Option(help="Catalogue name (libero, gr1, metaworld), routing-dev (the blind set, by style), a .jsonl task file, or a LeRobot dataset folder; default: the pool's catalogue."),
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
        typer.Option(help="Out-of-scope rows (a .yaml/.jsonl/.txt file, 'out-of-scope' for the built-in set, 'routing-dev' for the blind set's): report abstention and AUROC instead of macro-F1."),
    ] = None,
    split: Annotated[str, typer.Option(help="Which half of the rephrasings and out-of-scope rows: dev | test | all.")] = "all",
    json: JsonOpt = False,
) -> None:
    """Route a task set and report macro-F1, accuracy, per-expert scores, confusion and latency."""
    from moira.benchmarks.routing_eval import evaluate_routing, plot_confusion
    from moira.tasks import default_task_set, load_task_set
    from moira.tasks.splits import split_items

    from moira.experts import load_pool
    from moira.tasks.splits import load_out_of_scope

    p = load_pool(pool)
    name = tasks or default_task_set(p)
    # The task set and the out-of-scope rows are read before any model loads: a typo fails in a second.
    items = split_items(load_task_set(name, p, perturbed=perturbed, language=language), split)
    ood_rows = load_out_of_scope(ood, split) if ood is not None else None
    r, cfg = _router(p, router, descriptions, mode, model, endpoint, threshold, shortlist)
    label = f"{name}{'/perturbed' if perturbed else ''}{'/bddl' if language == 'bddl' else ''}" + (
        f"/{split}" if split != "all" else "")
    if ood_rows is not None:
        _eval_ood(p, r, cfg, items, label, ood, ood_rows, split, plot, json)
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
        f"latency p50 {res.latency_ms.p50:.1f} ms  p95 {res.latency_ms.p95:.1f} ms", soft_wrap=True,
    )
    if res.by_style:
        st = Table(title="by style")
        for col in ("style", "n", "macro-F1", "accuracy", "abstained"):
            st.add_column(col, justify="right" if col != "style" else "left")
        for style, sc in res.by_style.items():
            st.add_row(style, str(sc.n), f"{sc.macro_f1:.3f}", f"{sc.accuracy:.3f}", f"{sc.abstained} ({sc.abstained_share:.1%})")
        con.print(st)
    wrong = [row for row in res.rows if row.predicted != row.expert]
    for row in wrong[:10]:
        con.print(f"  ✗ {row.instruction!r}: {row.expert} → {row.predicted}", highlight=False)
    if len(wrong) > 10:
        con.print(f"  … and {len(wrong) - 10} more misrouted")


def _eval_ood(p, r, cfg, items, label, ood, ood_rows, split, plot, json) -> None:
    from moira.benchmarks.routing_eval import evaluate_ood, plot_ood

    res = evaluate_ood(r, items, ood_rows, tasks_name=label, ood_name=ood, split=split)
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
    for k, v in res.in_abstained_by_style.items():
        con.print(f"  in-scope, {k}: {v:.1%} abstained")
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
    descriptions: DescOpt = None,
    lm: Annotated[bool, typer.Option(help="Also calibrate the prompt router (SmolLM2, channel mode; slow on CPU).")] = False,
    rephrasings: Annotated[bool, typer.Option(help="Add the dev half of the pool's rephrasings (its catalogue's, or its examples' own) to the in-scope texts.")] = True,
    dry_run: Annotated[bool, typer.Option(help="Print the records, do not write the manifest.")] = False,
    json: JsonOpt = False,
) -> None:
    """Compute calibrated abstention thresholds from the pool's in-scope texts and write them into its manifest."""
    from moira.experts import load_pool
    from moira.routers import make_router
    from moira.routers.calibration import calibration_records, write_calibration

    quiet_libraries()
    p = load_pool(pool)
    # --descriptions applies to the routers named (or the default), not to the prompt router --lm adds.
    asked = {"descriptions": descriptions} if descriptions else {}
    names = [(n, asked) for n in (router or [p.manifest.routing.router])]
    names += [("prompt", {})] if lm and "prompt" not in (router or []) else []
    records = []
    for name, kw in names:
        r = make_router(name, p, calibrated=False, **kw)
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
