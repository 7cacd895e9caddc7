"""`moira bench metaworld`: the paper's experiment on Meta-World, closed loop and open loop.

Examples::

    moira bench metaworld --profile smoke --out runs/mw-smoke     # CI, a few minutes
    moira bench metaworld --profile quick --out runs/mw-quick     # README numbers
    moira bench metaworld --profile full --out runs/mw-full       # >= 50 episodes per task and method

Mount with ``bench_app.command("metaworld")(moira.cli.bench_metaworld.bench_metaworld)``.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from moira.cli.common import handle_errors


@handle_errors
def bench_metaworld(
    profile: str = typer.Option("smoke", help="smoke | quick | full."),
    out: Path = typer.Option(Path("runs/metaworld"), help="Folder for results.json, report.md and charts."),
    pool: str = typer.Option("metaworld", help="Pool name or folder (default: the shipped pool)."),
    regime: str = typer.Option("multi-lora", help="Serving regime: multi-lora | disk-swap | resident."),
    offline_dataset: Path = typer.Option(None, help="LeRobot dataset for open-loop MSE (default: record one)."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as one JSON object."),
) -> None:
    """Run the Meta-World benchmark and write results.json, report.md and PNG charts."""
    from rich.console import Console

    from moira.benchmarks.metaworld_bench import run_bench

    console = Console(stderr=True)
    res = run_bench(profile, out=out, pool=pool, regime=regime, offline_dataset=offline_dataset, console=console)
    summary = {"out": str(out), "overall": res["overall"], "routing": res["routing"], "targets": res["targets"],
               "timing": res["timing"]}
    if json_out:
        typer.echo(json.dumps(summary, default=float))
    else:
        console.print((out / "report.md").read_text())
