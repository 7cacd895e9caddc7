"""``moira bench serving``: memory and switch latency of the serving regimes against their floors.

Examples::

    moira bench serving --quick
    moira bench serving --quick --json --plot serving.png > serving.json
    moira bench serving --device cuda --json
    moira bench serving --backbone metaworld-mlp --ks 1,2,8

Mount it with ``bench_app.command("serving")(serving)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from moira.cli.common import err_console, handle_errors, print_json, quiet_libraries


@handle_errors
def serving(
    quick: Annotated[bool, typer.Option("--quick", help="Fewer K values, switches and repetitions (a few minutes on 2 cores).")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object and nothing else on stdout.")] = False,
    plot: Annotated[Path | None, typer.Option("--plot", help="Write the memory-vs-switch-latency PNG here.")] = None,
    device: Annotated[str, typer.Option(help="cpu | cuda | cuda:N.")] = "cpu",
    backbone: Annotated[
        list[str] | None, typer.Option("--backbone", "-b", help="metaworld-mlp | smollm2-135m (repeatable; default both).")
    ] = None,
    ks: Annotated[str | None, typer.Option(help="Comma-separated adapter counts, e.g. 1,2,16,64.")] = None,
    threads: Annotated[int | None, typer.Option(help="torch CPU threads (default 1: stable timings on a shared CPU).")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Also write the JSON result to this file.")] = None,
) -> None:
    """Measure resident bytes, switch cost (alone and to the first action), multi-LoRA vs merged steps,
    disk swap vs raw read and mixed-batch throughput; say which targets are met."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from moira.errors import InputError
    from moira.benchmarks.serving_bench import config_for, dumps, markdown_table, plot_memory_vs_switch, run_serving_bench

    quiet_libraries()
    k_values = None
    if ks:
        try:
            k_values = tuple(int(x) for x in ks.split(",") if x.strip())
        except ValueError:
            raise InputError(f"--ks must be comma-separated integers, got {ks!r}") from None
    cfg = config_for(quick, ks=k_values, backbones=tuple(backbone) if backbone else None, device=device, threads=threads)
    with Progress(
        TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(), console=err_console, transient=True
    ) as bar:
        task = bar.add_task("serving benchmark", total=1.0)

        def progress(msg: str, frac: float) -> None:
            bar.update(task, description=msg, completed=frac)

        result = run_serving_bench(cfg, progress)
    if plot is not None:
        result["plot"] = str(plot_memory_vs_switch(result, plot))
    if out is not None:
        out.write_text(dumps(result) + "\n", encoding="utf-8")
    if json_out:
        print_json(result)
        return
    err_console.print(markdown_table(result), markup=False, highlight=False, soft_wrap=True)
    for key, t in result["targets"].items():
        v = t["value"]
        shown = "not measured" if v is None else f"{v:.3f}"
        mark = {True: "met", False: "MISSED", None: "—"}[t["met"]]
        err_console.print(f"{key}: {shown} (target {t['target']}) {mark}", markup=False, highlight=False)
    if plot is not None:
        err_console.print(f"plot: {plot}", markup=False)


if __name__ == "__main__":  # python -m moira.cli.serving
    typer.run(serving)
