"""Helpers every CLI command shares: error handling, JSON output, router construction."""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.markup import escape

from moira.errors import MoiraError

F = TypeVar("F", bound=Callable[..., Any])

# Progress and messages go to stderr so that `--json` output on stdout stays one clean object.
err_console = Console(stderr=True)


def handle_errors(fn: F) -> F:
    """Turn a ``MoiraError`` (a user mistake or a missing model) into one message and exit code 1."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except MoiraError as err:
            # The message is text, not markup: "list[str]" must print as written.
            err_console.print(f"[bold red]error:[/] {escape(str(err))}", markup=True, highlight=False, soft_wrap=True)
            raise typer.Exit(code=1) from None

    return wrapper  # type: ignore[return-value]


def print_json(obj: Any) -> None:
    """One JSON object on stdout, nothing else."""
    sys.stdout.write(json.dumps(obj, indent=2, default=_json_default) + "\n")
    sys.stdout.flush()


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if hasattr(o, "model_dump"):
        return o.model_dump(mode="json")
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def router_config(
    router: str,
    descriptions: str | None,
    mode: str | None,
    model: str | None,
    endpoint: str | None,
    threshold: float | None,
    shortlist: int | None,
) -> dict[str, Any]:
    """The keyword arguments of ``make_router`` that the user set (unset options keep defaults)."""
    cfg: dict[str, Any] = {"descriptions": descriptions, "model": model, "threshold": threshold}
    if router in ("prompt", "cascade"):
        cfg.update(mode=mode, endpoint=endpoint)
    if router == "cascade":
        cfg.update(shortlist=shortlist)
    return {k: v for k, v in cfg.items() if v is not None}


def quiet_libraries() -> None:
    """Keep third-party progress bars and info logs off the terminal (ours are enough), and pin torch's
    threads to ``MOIRA_NUM_THREADS``, without importing torch or transformers: a command that never
    needs them (``moira route`` on the ONNX path) must not pay their import."""
    import os
    import sys
    import warnings

    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    # Read by transformers and huggingface_hub when they are first imported.
    os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    # On a shared, loaded machine torch's spinning worker threads can make a 30 ms query take
    # 300 ms; MOIRA_NUM_THREADS pins the intra-op thread count (benchmarks report it). torch reads
    # OMP_NUM_THREADS when it is imported; one imported already is told directly. ONNX Runtime reads
    # MOIRA_NUM_THREADS itself (moira.onnx_encoder).
    threads = os.environ.get("MOIRA_NUM_THREADS")
    if threads:
        os.environ["OMP_NUM_THREADS"] = threads
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(int(threads))
    warnings.filterwarnings("ignore", category=FutureWarning)
    if "transformers" in sys.modules:
        from transformers.utils import logging as hf_logging

        hf_logging.set_verbosity_error()
        hf_logging.disable_progress_bar()
