"""`moira data ...`: record and inspect datasets.

Examples::

    moira data record metaworld --out data/metaworld --episodes 12 --seed 0
    moira data record metaworld --out /tmp/mw --tasks reach-v3,push-v3 --episodes 2
    moira data info data/metaworld

Mount with ``app.add_typer(moira.cli.data.app, name="data")``.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from moira.cli.common import handle_errors

app = typer.Typer(help="Record and inspect LeRobot datasets.", no_args_is_help=True)
record_app = typer.Typer(help="Record demonstrations.", no_args_is_help=True)
app.add_typer(record_app, name="record")


@record_app.command("metaworld")
@handle_errors
def record_metaworld_cmd(
    out: Path = typer.Option(..., help="Dataset folder to write (LeRobot v3.0)."),
    episodes: int = typer.Option(12, help="Successful episodes to keep per task."),
    tasks: str = typer.Option("", help="Comma-separated env names (default: all 50)."),
    seed: int = typer.Option(0, help="Base seed (use a different one for evaluation data)."),
    noise: float = typer.Option(0.1, help="Std of Gaussian noise on executed actions; labels stay clean."),
    max_steps: int = typer.Option(300, help="Step cap per episode."),
) -> None:
    """Record Meta-World scripted demonstrations; prints the scripted success rate per task."""
    from moira.data.metaworld_record import RecordConfig, print_record_stats, record_metaworld

    cfg = RecordConfig(out=out, tasks=tuple(t.strip() for t in tasks.split(",") if t.strip()),
                       episodes_per_task=episodes, seed=seed, noise=noise, max_steps=max_steps)
    root, stats = record_metaworld(cfg)
    print_record_stats(stats)
    typer.echo(f"wrote {root}")


@app.command("info")
@handle_errors
def info_cmd(path: Path = typer.Argument(..., help="A LeRobot dataset folder (v3.0 or v2.1).")) -> None:
    """Print a dataset's version, tasks and size as JSON."""
    from moira.data.lerobot import read_lerobot

    ds = read_lerobot(path)
    typer.echo(json.dumps({"version": ds.version, "episodes": ds.num_episodes,
                           "frames": int(len(ds.frames["frame_index"])), "tasks": ds.tasks}, indent=2))
