"""`moira pools add-expert` / `remove-expert`: grow and shrink a pool on disk (``moira.experts.editing``).

Examples::

    cp -r "$(python -c 'import moira.experts, pathlib; print(pathlib.Path(moira.experts.__file__).parent / "pools/metaworld")')" my-pool
    moira pools add-expert my-pool --id mw_drawer --adapter runs/drawer-adapter \\
        --description "opens and closes drawers" --abstract "moves sliding fixtures along their rails" \\
        --examples drawer.jsonl          # one instruction per line, or {"instruction": ..., "task": ...} per line
    moira pools remove-expert my-pool --id mw_drawer

A refused edit (bad adapter, taken id, wrong backbone, unwritable pool, unparsable examples) prints
one ``error:`` line and leaves the pool folder byte-identical.

Mounted on ``moira pools`` by ``moira.cli.main`` (``mount(moira.cli.pools.app)``).
"""

from __future__ import annotations

from pathlib import Path

import typer

from moira.cli.common import err_console, handle_errors, print_json, quiet_libraries


@handle_errors
def add_expert_cmd(
    pool: str = typer.Argument(..., help="The pool folder (with pool.yaml) or its pool.yaml path."),
    expert_id: str = typer.Option(..., "--id", help="The new expert's id."),
    description: str = typer.Option(..., help="Simple meta-description: the literal actions and objects."),
    abstract: str = typer.Option(..., help="Abstract meta-description: the intent, no object names."),
    examples: Path = typer.Option(..., help="Example instructions: one per line, or JSON Lines with instruction and task."),
    adapter: Path = typer.Option(None, help="PEFT LoRA adapter folder trained on the pool's backbone (copied into the pool)."),
    name: str = typer.Option(None, help="Display name (default: the id)."),
    tag: list[str] = typer.Option(None, help="Tags (repeatable)."),
    alpha: float = typer.Option(None, help="Calibration target (default: the pool's current one, else 0.05)."),
    json: bool = typer.Option(False, "--json", help="Print one JSON object and nothing else on stdout."),
) -> None:
    """Add an expert: copy and check its adapter, write its texts, recalibrate, validate, write atomically."""
    from moira.experts.editing import add_expert, read_examples

    quiet_libraries()
    exs = read_examples(examples)
    if adapter is None:
        from moira.errors import InputError

        raise InputError("--adapter is required (a policy expert is added with moira.experts.editing.add_expert(policy=...))")
    res = add_expert(pool, expert_id, description=description, abstract=abstract, examples=exs, adapter=adapter,
                     name=name, tags=tag or (), alpha=alpha)
    _report(res, "added", json)


@handle_errors
def remove_expert_cmd(
    pool: str = typer.Argument(..., help="The pool folder (with pool.yaml) or its pool.yaml path."),
    expert_id: str = typer.Option(..., "--id", help="The expert to remove."),
    alpha: float = typer.Option(None, help="Calibration target (default: the pool's current one, else 0.05)."),
    json: bool = typer.Option(False, "--json", help="Print one JSON object and nothing else on stdout."),
) -> None:
    """Remove an expert (and the adapter folder the pool holds for it), recalibrate, write atomically."""
    from moira.experts.editing import remove_expert

    quiet_libraries()
    _report(remove_expert(pool, expert_id, alpha=alpha), "removed", json)


def _report(res, verb: str, as_json: bool) -> None:
    if as_json:
        print_json({"pool": res.pool.source, "expert": res.expert_id, verb: True, "experts": res.pool.ids,
                    "calibration": list(res.calibration), "stale_calibration": list(res.stale_calibration),
                    "adapter_dir": str(res.adapter_dir) if res.adapter_dir else None, "uncalibrated": res.uncalibrated})
        return
    typer.echo(f"{verb} {res.expert_id!r}: pool {res.pool.name!r} at {res.pool.source} now has {len(res.pool)} "
               f"experts ({', '.join(res.pool.ids)})")
    for rec in res.calibration:
        typer.echo(f"recalibrated {rec['router']} ({rec['model']}): score_threshold {rec['score_threshold']} "
                   f"alpha {rec['alpha']} n {rec['n']}")
    if res.uncalibrated:
        err_console.print(f"warning: not recalibrated, so the pool does not abstain: {res.uncalibrated}", markup=False,
                          highlight=False)
    if res.stale_calibration:
        err_console.print(f"kept calibration of {', '.join(res.stale_calibration)} from the old expert set; rerun "
                          f"`moira calibrate --pool {res.pool.source} --router NAME` for them")


def mount(pools_app: typer.Typer) -> None:
    """Put both commands under ``moira pools``."""
    pools_app.command("add-expert")(add_expert_cmd)
    pools_app.command("remove-expert")(remove_expert_cmd)
