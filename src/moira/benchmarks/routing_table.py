"""The paper's Table 4 in our form: macro-F1 of router × mode × description kind, per pool, on
original and perturbed instructions, plus leave-one-out rows for example-based routing, and the
blind development set (``routing-dev``) by style: macro-F1 and in-scope abstention per style, with
and without leave-one-out, beside its out-of-scope requests' abstention by kind.

Every cell is one ``evaluate_routing`` run, exactly what ``moira eval routing`` does (a blind cell
without leave-one-out is also one ``evaluate_ood`` run, ``moira eval routing --ood routing-dev``);
the table writer only arranges the results.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from moira.provenance import git_revision
from moira.benchmarks.routing_eval import evaluate_routing
from moira.tasks import default_task_set, load_task_set
from moira.experts import load_pool


@dataclass(frozen=True)
class TableRow:
    """One row of the table: a router configuration."""

    # Registered router name.
    router: str
    # make_router keyword arguments (mode, descriptions, ...).
    config: dict[str, Any] = field(default_factory=dict)
    # Hide each instruction's own task from the examples.
    leave_one_out: bool = False
    # Only these pools (None: all of the table's pools); for rows too slow to run everywhere.
    pools: tuple[str, ...] | None = None

    @property
    def label(self) -> str:
        parts = [self.router, *(str(v) for k, v in sorted(self.config.items()) if k in ("mode", "descriptions"))]
        extra = [f"{k}={v}" for k, v in sorted(self.config.items()) if k not in ("mode", "descriptions")]
        return "/".join(parts) + (f" ({', '.join(extra)})" if extra else "") + (" LOO" if self.leave_one_out else "")


POOLS = ("libero-spatial-goal", "libero-suites", "gr1-embodiments", "metaworld")


@dataclass(frozen=True)
class Variant:
    """One column kind: which instructions, which half, and whether each task's examples are hidden."""

    key: str
    perturbed: bool
    split: str
    leave_one_out: bool
    # The task set (None: the pool's own catalogue; "routing-dev": the blind set, reported by style).
    tasks: str | None = None


#: The columns of the Markdown table, per pool. Rephrasings: the test half only (descriptions,
#: thresholds and options were tuned on the dev half, which the JSON records as well).
VARIANTS = (
    Variant("orig", False, "all", False),
    Variant("orig LOO", False, "all", True),
    Variant("pert test", True, "test", False),
    Variant("pert test LOO", True, "test", True),
)
DEV_VARIANTS = (Variant("pert dev", True, "dev", False), Variant("pert dev LOO", True, "dev", True))
#: The blind set's halves, with and without leave-one-out; each cell carries its figures per style,
#: and the cells without leave-one-out the out-of-scope abstention by kind of the same half.
BLIND_VARIANTS = tuple(Variant(f"blind {split}{' LOO' if loo else ''}", False, split, loo, tasks="routing-dev")
                       for split in ("test", "dev") for loo in (False, True))

# Plain rows set the fusion weights to 0 explicitly: a pool whose default router is the embedding
# router would otherwise lend them its manifest options (make_router's defaults rule).
# Every row names every option (the probe's too), so none is lent by the manifest.
PLAIN_OPTIONS = {"description_weight": 0.0, "template_weight": 0.0, "template_min_df": 3, "probe_c": None,
                 "probe_augment": 0, "probe_template": True, "novelty_threshold": None, "novel_description_weight": None,
                 "normalize": False, "spelling": 0, "spelling_real_words": 0.0, "lexical_weight": 0.0}
EMBEDDING_ROWS = [
    TableRow("embedding", {"descriptions": "simple", **PLAIN_OPTIONS}),
    TableRow("embedding", {"descriptions": "abstract", **PLAIN_OPTIONS}),
    TableRow("embedding", {"descriptions": "examples", **PLAIN_OPTIONS}),
    TableRow("embedding", {"descriptions": "all", **PLAIN_OPTIONS}),
    TableRow("embedding", {**PLAIN_OPTIONS, "descriptions": "all", "description_weight": 0.3, "template_weight": 1.0}),
    TableRow("embedding", {**PLAIN_OPTIONS, "descriptions": "all", "description_weight": 0.6, "template_weight": 1.0}),
    # The LIBERO cascade's embedding stage: novel instructions (no example within 0.9) weigh the
    # descriptions by 2 (chosen on dev, docs/results/routing-novelty-dev.json).
    TableRow("embedding", {**PLAIN_OPTIONS, "descriptions": "all", "description_weight": 0.3, "template_weight": 1.0,
                           "novelty_threshold": 0.9, "novel_description_weight": 2.0}),
    # The linear probe (logistic regression fitted at load on the pool's texts): best dev LOO on the
    # LIBERO pools (1.00 spatial-goal, 0.86 four suites), recorded as an option and not the default,
    # because a fitted classifier is not MoIRA's zero-shot router.
    TableRow("embedding", {**PLAIN_OPTIONS, "descriptions": "all", "description_weight": 0.3, "template_weight": 1.0,
                           "template_min_df": 5, "probe_c": 100.0},
             pools=("libero-spatial-goal", "libero-suites")),
    # The linear probe with slot substitution: best dev LOO on four suites (0.92), but it fell below
    # the routing tests' 0.95 floor on rephrasings of trained tasks, so it is recorded, not shipped.
    TableRow("embedding", {**PLAIN_OPTIONS, "descriptions": "all", "description_weight": 0.3, "template_weight": 1.0,
                           "template_min_df": 5, "probe_c": 10.0, "probe_augment": 20, "probe_template": False},
             pools=("libero-suites",)),
]


def key_name(row: TableRow) -> str | None:
    """A row's label: the embedding router's own name (it spells out descriptions and weights)."""
    if row.router != "embedding":
        return None
    from moira.routers.embedding import embedding_name

    c = row.config
    names = ("description_weight", "template_weight", "template_min_df", "probe_c", "probe_augment", "probe_template",
             "novelty_threshold", "novel_description_weight", "normalize", "spelling", "spelling_real_words", "lexical_weight")
    return embedding_name(c.get("descriptions", "simple"), **{k: c[k] for k in names if k in c})


def run_table(rows: list[TableRow], pools: tuple[str, ...] = POOLS, out: Path | None = None,
              variants: tuple[Variant, ...] = VARIANTS + DEV_VARIANTS + BLIND_VARIANTS,
              default_rows: bool = True) -> dict[str, Any]:
    """Evaluate every row on every pool × variant; write results.json and table.md.

    ``default_rows`` adds one row per pool: its recommended router (``make_router(None, pool)``),
    labelled "default".
    """
    from moira.benchmarks.routing_eval import evaluate_ood
    from moira.routers import make_router
    from moira.tasks.splits import load_out_of_scope, split_items

    cells = []
    plan = [(row, p, v) for row in rows for p in pools for v in variants if row.pools is None or p in row.pools]
    if default_rows:
        plan = [(None, p, v) for p in pools for v in variants] + plan
    console = Console(stderr=True)
    cols = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    routers: dict[tuple, Any] = {}
    with Progress(*cols, console=console) as bar:
        job = bar.add_task("routing table", total=len(plan))
        for row, pool_name, v in plan:
            label = "default" if row is None else row.label
            if row is not None and key_name(row) is not None:
                label = key_name(row)
            bar.update(job, description=f"{label} · {pool_name} · {v.key}")
            pool = load_pool(pool_name)
            key = (label, json.dumps(None if row is None else row.config, sort_keys=True), pool_name)
            if key not in routers:
                routers[key] = make_router(None, pool) if row is None else make_router(row.router, pool, **row.config)
            name = v.tasks or default_task_set(pool)
            items = split_items(load_task_set(name, pool, perturbed=v.perturbed), v.split)
            t0 = time.perf_counter()
            res = evaluate_routing(routers[key], items, leave_one_out=v.leave_one_out, tasks_name=name, progress=False)
            cell = {"row": label, "router": res.router, "config": None if row is None else row.config,
                    "variant": v.key, "leave_one_out": v.leave_one_out, "pool": pool_name, "tasks": name,
                    "perturbed": v.perturbed, "split": v.split, "n": res.n,
                    "macro_f1": res.macro_f1, "macro_f1_ci": res.macro_f1_ci, "accuracy": res.accuracy, "abstained": res.abstained,
                    "latency_p50_ms": res.latency_ms.p50,
                    "by_style": {k: sc.model_dump() for k, sc in res.by_style.items()}}
            if v.tasks is not None and not v.leave_one_out:
                o = evaluate_ood(routers[key], items, load_out_of_scope(v.tasks, v.split), tasks_name=name,
                                 ood_name=v.tasks, split=v.split, progress=False)
                cell["ood"] = {"out_abstained": o.out_abstained, "out_abstained_by_kind": o.out_abstained_by_kind,
                               "in_abstained": o.in_abstained, "in_abstained_by_style": o.in_abstained_by_style,
                               "score_threshold": o.score_threshold, "n_out": o.n_out}
            cell["seconds"] = time.perf_counter() - t0
            cells.append(cell)
            bar.advance(job)
    result = {"git_revision": git_revision(), "machine": platform.platform(), "pools": list(pools),
              "variants": [v.key for v in variants], "cells": cells}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(result, indent=2))
        (out / "table.md").write_text(markdown_table(result) + "\n" + interval_table(result) + "\n" + style_table(result))
    return result


def markdown_table(result: dict[str, Any], variants: tuple[str, ...] | None = None) -> str:
    """Rows = router configuration, columns = pool × variant (``VARIANTS``); cells = macro-F1."""
    pools = result["pools"]
    keys = [k for k in (variants or [v.key for v in VARIANTS]) if k in result.get("variants", [k])]
    head = "| router / mode / descriptions | " + " | ".join(f"{p} {k}" for p in pools for k in keys) + " |"
    sep = "|---|" + "---:|" * (len(keys) * len(pools))
    by = {(c["row"], c["pool"], c.get("variant")): c for c in result["cells"]}
    labels = list(dict.fromkeys(c["row"] for c in result["cells"]))
    lines = [head, sep]
    for lab in labels:
        vals = []
        for p in pools:
            for k in keys:
                c = by.get((lab, p, k))
                vals.append(f"{c['macro_f1']:.2f}" if c else "–")
        lines.append(f"| {lab} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def interval_table(result: dict[str, Any], row: str = "default") -> str:
    """One row per pool, ``row``'s macro-F1 with its 95% interval (tasks resampled within each expert)
    in every column of ``VARIANTS``; cells without an interval show the estimate alone."""
    keys = [v.key for v in VARIANTS if v.key in result.get("variants", [v.key])]
    by = {(c["pool"], c.get("variant")): c for c in result["cells"] if c["row"] == row}
    lines = [f"| {row} router, macro-F1 [95% interval, tasks resampled] | " + " | ".join(keys) + " |",
             "|---|" + "---:|" * len(keys)]
    for p in result["pools"]:
        vals = []
        for k in keys:
            c = by.get((p, k))
            ci = c.get("macro_f1_ci") if c else None
            vals.append("–" if c is None else f"{c['macro_f1']:.2f}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else ""))
        lines.append(f"| {p} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def style_table(result: dict[str, Any], row: str = "default") -> str:
    """``row``'s figures on the blind set, one line per pool × blind variant: macro-F1 / in-scope
    abstention per style, then (without leave-one-out) the out-of-scope abstention by kind."""
    from moira.tasks import STYLES

    cells = [c for c in result["cells"] if c["row"] == row and c.get("tasks") == "routing-dev"]
    if not cells:
        return ""
    styles = [s for s in STYLES if any(s in c["by_style"] for c in cells)]
    kinds = sorted({k for c in cells for k in c.get("ood", {}).get("out_abstained_by_kind", {})})
    lines = [f"| {row} router on routing-dev (macro-F1 / in-scope abstained) | "
             + " | ".join(styles) + " | " + " | ".join(f"out-of-scope {k} abstained" for k in kinds) + " |",
             "|---|" + "---:|" * (len(styles) + len(kinds))]
    for c in cells:
        vals = [f"{c['by_style'][s]['macro_f1']:.2f} / {c['by_style'][s]['abstained_share']:.0%}" if s in c["by_style"]
                else "–" for s in styles]
        by_kind = c.get("ood", {}).get("out_abstained_by_kind", {})
        vals += [f"{by_kind[k]:.0%}" if k in by_kind else "–" for k in kinds]
        lines.append(f"| {c['pool']} {c['variant']} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


# SmolLM2-135M rows: channel is the prompt router's default (see routers/prompt.py); score mode
# with its default debiasing (calibration, two orderings); generate (the paper's form) is slow on
# CPU, so it runs on the paper's LIBERO pool only.
LM_ROWS = [
    TableRow("prompt", {"mode": "channel", "descriptions": "simple"}),
    TableRow("prompt", {"mode": "channel", "descriptions": "abstract"}),
    TableRow("prompt", {"mode": "score", "descriptions": "simple"}),
    TableRow("prompt", {"mode": "score", "descriptions": "abstract"}),
    TableRow("prompt", {"mode": "generate", "descriptions": "simple"}, pools=("libero-spatial-goal",)),
    # The cascade: the pool's recommended embedding router shortlists two, the LM decides only
    # where the embedding stage's best two probabilities are within the gate (0.05, tuned on dev).
    # gate_on and lm_weight named, so this row is gap-gated even on a pool whose default is the
    # novelty-gated cascade; its embedding stage is still the pool's (on LIBERO the novelty stage).
    TableRow("cascade", {"mode": "channel", "descriptions": "simple", "shortlist": 2, "gate_on": "probability",
                         "lm_weight": None}),
]
