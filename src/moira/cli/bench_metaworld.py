"""`moira bench metaworld`: the paper's experiment on Meta-World, closed loop and open loop.

Examples::

    moira bench metaworld --profile smoke --out runs/mw-smoke        # CI, a few minutes
    scripts/train_metaworld_seeds.sh                                 # once: pools of training seeds 1-3
    moira bench metaworld --profile standard --out docs/metaworld    # README numbers, <= 60 min on 2 cores
    moira bench metaworld --profile full --out runs/mw-full          # every task, 100 start states, hours

Mount with ``bench_app.command("metaworld")(moira.cli.bench_metaworld.bench_metaworld)``.
"""

from __future__ import annotations

import json
import os
import shlex
import sys
from pathlib import Path

import typer

from moira.cli.common import handle_errors


def _command_line() -> str:
    """This invocation as a shell line (with MOIRA_NUM_THREADS when set), for the report."""
    env = f"MOIRA_NUM_THREADS={os.environ['MOIRA_NUM_THREADS']} " if "MOIRA_NUM_THREADS" in os.environ else ""
    return env + " ".join(["moira", *(shlex.quote(x) for x in sys.argv[1:])])


@handle_errors
def bench_metaworld(
    profile: str = typer.Option("smoke", help="smoke | standard | quick | full."),
    out: Path = typer.Option(Path("runs/metaworld"), help="Folder for results.json, report.md and charts."),
    pool: str = typer.Option(None, help="One pool name or folder instead of the profile's pools."),
    pools: str = typer.Option(None, help="Comma-separated pools, one per training seed, instead of the profile's."),
    workers: int = typer.Option(None, help="Worker processes for the rollouts (default: the profile's)."),
    regime: str = typer.Option("multi-lora", help="Serving regime: multi-lora | disk-swap | resident."),
    offline_dataset: Path = typer.Option(None, help="LeRobot dataset for open-loop MSE (default: record one)."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as one JSON object."),
) -> None:
    """Run the Meta-World benchmark and write results.json, report.md and PNG charts."""
    from rich.console import Console

    from moira.benchmarks.metaworld_bench import run_bench

    console = Console(stderr=True)
    res = run_bench(profile, out=out, pool=pool, regime=regime, offline_dataset=offline_dataset, console=console,
                    pools=[p for p in pools.split(",") if p] if pools else None, workers=workers,
                    command=_command_line())
    summary = {"out": str(out), "findings": res["findings"], "routing": res["routing"], "timing": res["timing"]}
    if json_out:
        typer.echo(json.dumps(summary, default=float))
    else:
        console.print((out / "report.md").read_text())
