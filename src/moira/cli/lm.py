"""``moira lm ...``: what each debiasing step of the prompt router buys, measured.

Usage:
    moira lm ablation --pool libero-spatial-goal --json
    moira lm ablation --pool libero-suites --configs channel --descriptions simple

Each row is one ``evaluate_routing`` run (the same path as ``moira eval routing``) of one prompt
router configuration on the pool's original and perturbed instructions.
"""

from __future__ import annotations

from typing import Annotated

import typer

from moira.benchmarks.lm_ablation import ABLATION, markdown, run_ablation
from moira.cli.common import handle_errors, print_json, quiet_libraries
from moira.provenance import git_revision

app = typer.Typer(help="Prompt-router (LM) measurements.", no_args_is_help=True)


@app.callback()
def _group() -> None:
    """Prompt-router (LM) measurements."""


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
        print_json({"pool": pool, "git_revision": git_revision(), "rows": rows, "markdown": markdown(rows)})
    else:
        typer.echo(markdown(rows))
