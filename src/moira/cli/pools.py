"""moira pools: list, show, start (init), describe (schema) and check expert pools.

\b
Examples:
    moira pools list
    moira pools show metaworld > my-pool.yaml      # valid YAML: loads back as the same pool, from any folder
    moira pools init my-pool                       # my-pool/pool.yaml, a commented three-expert template
    moira pools schema > pool.schema.json          # the manifest's JSON Schema, for editors
    moira pools check my-pool/pool.yaml            # everything to fix before serving
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from moira.cli.common import err_console, handle_errors, print_json, quiet_libraries

app = typer.Typer(help=__doc__, no_args_is_help=True, rich_markup_mode=None)

JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object and nothing else on stdout.")]
PoolArg = Annotated[str, typer.Argument(help="Built-in pool name (`moira pools list`) or a pool.yaml path.")]


@app.command("list")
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


def show_yaml(pool, as_written: bool = False) -> str:
    """A pool's manifest as YAML that loads back as the same pool (``pools show``): with its weights'
    paths made absolute, so the file loads and serves from any folder (``as_written``: the manifest
    verbatim, its relative paths relative to the pool's folder)."""
    import yaml

    head = f"# pool {pool.name} (moira pools show), from {pool.source}"
    data = pool.to_dict() if as_written else absolute_paths(pool)
    if pool.root is not None:
        head += (f"\n# relative paths below are relative to {pool.root}" if as_written else
                 f"\n# the weights' paths below are absolute (they were relative to {pool.root})")
    # Plain text on stdout, never through rich: a terminal's width must not fold a line of YAML.
    body = yaml.safe_dump(data, sort_keys=False, allow_unicode=True, width=float("inf"))
    return f"{head}\n{body}"


def absolute_paths(pool) -> dict:
    """The manifest with every relative weights path (backbone, adapters, LeRobot policies) resolved
    against the pool's folder."""
    data = pool.to_dict()
    if pool.root is None:
        return data

    def fix(ref: dict | None, key: str = "path") -> None:
        if ref and ref.get(key) and not Path(ref[key]).is_absolute():
            ref[key] = str((pool.root / ref[key]).resolve())

    fix(data.get("backbone"))
    for e in data["experts"]:
        fix(e.get("adapter"))
        pol = e.get("policy")
        if pol and pol.get("kind") == "lerobot":
            fix(pol)
            fix(pol.get("adapter"))
    return data


@app.command("show")
@handle_errors
def pools_show(
    pool: PoolArg,
    json: JsonOpt = False,
    as_written: Annotated[bool, typer.Option("--as-written", help="Keep relative paths as the manifest has them "
                                             "(relative to the pool's folder) instead of making them absolute.")] = False,
) -> None:
    """Print a pool's manifest (experts, descriptions, tasks, calibration) as YAML that loads back as the same
    pool from any folder (the weights' paths made absolute)."""
    from moira.experts import load_pool

    p = load_pool(pool)
    if not p.manifest.calibration:
        err_console.print(f"note: pool {p.name!r} has no calibration: its routers never abstain; `moira pools check` "
                          "says what to run", markup=False, highlight=False, soft_wrap=True)
    if json:
        print_json(p.to_dict() if as_written else absolute_paths(p))
        return
    sys.stdout.write(show_yaml(p, as_written=as_written))
    sys.stdout.flush()


@app.command("init")
@handle_errors
def pools_init(
    folder: Annotated[Path, typer.Argument(help="The new pool's folder (created if needed).")],
    name: Annotated[str | None, typer.Option(help="The pool's name (default: the folder's name).")] = None,
    force: Annotated[bool, typer.Option(help="Overwrite an existing pool.yaml.")] = False,
) -> None:
    """Write a commented three-expert pool template (pool.yaml) and its JSON Schema into FOLDER."""
    from moira.experts.template import SCHEMA_FILE, write_template

    path = write_template(folder, name=name, force=force)
    err_console.print(f"wrote {path} and {path.parent / SCHEMA_FILE}", highlight=False)
    err_console.print(f"next: edit it, then `moira pools check {path}` and `moira calibrate --pool {path}`",
                      highlight=False, soft_wrap=True)


@app.command("schema")
@handle_errors
def pools_schema() -> None:
    """Print the pool manifest's JSON Schema (from its pydantic models), for editors to complete and check pool files."""
    from moira.experts.manifest import manifest_schema

    print_json(manifest_schema())


@app.command("check")
@handle_errors
def pools_check(
    pool: PoolArg,
    alpha: Annotated[float, typer.Option(help="The abstention target the in-scope text count is checked against.")] = 0.05,
    json: JsonOpt = False,
) -> None:
    """Report everything to fix before serving a pool, in one go: missing weights, no calibration for its router,
    too few in-scope texts, examples without tasks, experts without examples, ... Exit 1 when an error or a
    warning is found."""
    from moira.experts import load_pool
    from moira.experts.pool import pool_ref
    from moira.pool_check import check_pool
    from moira.routers import make_router

    quiet_libraries()
    p = load_pool(pool)  # a manifest that does not validate: every problem in one message, exit 1
    found = check_pool(p, make_router(None, p), alpha=alpha)
    bad = [f for f in found if f.level != "note"]
    if json:
        print_json({"pool": p.name, "source": p.source, "ok": not bad,
                    "findings": [{"level": f.level, "where": f.where, "message": f.message} for f in found]})
    else:
        counts = ", ".join(f"{sum(f.level == lv for f in found)} {lv}(s)" for lv in ("error", "warning", "note"))
        typer.echo(f"{pool_ref(p)}: {counts}" + ("" if bad else " (nothing to fix)"))
        for f in found:
            typer.echo(f"  {f.level:<8} {f.where}: {f.message}")
    if bad:
        raise typer.Exit(code=1)
