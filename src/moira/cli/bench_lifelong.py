"""`moira bench lifelong`: skill families arriving one per stage on Meta-World; SeqL, ER, EWC, MTL and MoIRA.

Examples::

    moira bench lifelong --profile smoke --out runs/lifelong-smoke          # CI, a few minutes
    MOIRA_NUM_THREADS=1 moira bench lifelong --profile standard --out runs/lifelong   # <= 60 min on 2 cores
    cp runs/lifelong/{report.md,results.json,success_matrix.png,nbt_compute.png} docs/lifelong/

Mount with ``bench_app.command("lifelong")(moira.cli.bench_lifelong.bench_lifelong)``.
"""

from __future__ import annotations

from pathlib import Path

import typer

from moira.cli.common import handle_errors, print_json


@handle_errors
def bench_lifelong(
    profile: str = typer.Option("smoke", help="smoke | standard."),
    out: Path = typer.Option(Path("runs/lifelong"), help="Folder for results.json, report.md and charts."),
    workers: int = typer.Option(None, help="Worker processes (default: the profile's)."),
    json_out: bool = typer.Option(False, "--json", help="Print the acceptance summary as one JSON object."),
) -> None:
    """Train every method stage by stage, roll out through the episode engine, write the report."""
    from rich.console import Console

    from moira.benchmarks.lifelong import run_lifelong
    from moira.cli.bench_metaworld import _command_line
    from moira.cli.common import quiet_libraries

    quiet_libraries()
    console = Console(stderr=True)
    res = run_lifelong(profile, out=out, workers=workers, console=console, command=_command_line())
    if json_out:
        print_json({"out": str(out), "acceptance": res["acceptance"], "timing": res["timing"]})
    else:
        console.print((out / "report.md").read_text())
