"""Regenerate the routing result files the README quotes (issue 9), from the committed code.

    MOIRA_NUM_THREADS=1 .venv/bin/python scripts/routing_results.py ood      # docs/results/routing-ood.json
    MOIRA_NUM_THREADS=1 .venv/bin/python scripts/routing_results.py cascade  # docs/results/routing-cascade.json
    MOIRA_NUM_THREADS=1 .venv/bin/python scripts/routing_results.py channel  # docs/results/routing-channel-suites.json
    MOIRA_NUM_THREADS=1 .venv/bin/python scripts/routing_results.py novelty  # docs/results/routing-novelty-dev.json
    MOIRA_NUM_THREADS=1 .venv/bin/python scripts/routing_results.py strict   # docs/results/routing-strict-loo.json
    MOIRA_NUM_THREADS=1 .venv/bin/python scripts/routing_results.py paired   # docs/results/routing-paired.json
    MOIRA_NUM_THREADS=1 .venv/bin/python scripts/routing_results.py robust-dev      # docs/results/routing-robust-dev.json
    MOIRA_NUM_THREADS=1 .venv/bin/python scripts/routing_results.py robust-cascade  # docs/results/routing-robust-cascade-dev.json
    MOIRA_NUM_THREADS=1 .venv/bin/python scripts/routing_results.py robust   # docs/results/routing-robust.json, its page's tables, PNG
    MOIRA_NUM_THREADS=1 .venv/bin/python scripts/routing_results.py robust-gate  # docs/results/routing-robust-gate.json

Every cell is what ``moira eval routing`` computes (``evaluate_routing`` / ``evaluate_ood``), except
``strict``'s, which route each hidden task with its own router and score all rows with the same
``metrics``; each file records the git revision, the machine and the load average. The routing table itself is
``moira bench routing-table`` (docs/results/routing-table.json and .md).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("MOIRA_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from moira.benchmarks.routing_eval import evaluate_ood, evaluate_routing, metrics  # noqa: E402
from moira.benchmarks.routing_table import PLAIN_OPTIONS  # noqa: E402
from moira.experts import load_pool  # noqa: E402
from moira.provenance import git_revision, load_average  # noqa: E402
from moira.routers import make_router  # noqa: E402
from moira.routers.cascade import DEFAULT_GATE  # noqa: E402
from moira.routers.describe import describe_pool  # noqa: E402
from moira.routers.lm import make_backend  # noqa: E402
from moira.tasks import default_task_set, load_task_set  # noqa: E402
from moira.tasks.splits import load_out_of_scope, split_items  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "docs" / "results"
POOLS = ("libero-spatial-goal", "libero-suites", "gr1-embodiments", "metaworld")
# (key, perturbed, split, leave_one_out): the routing table's test-half columns.
COLUMNS = (("orig", False, "all", False), ("orig LOO", False, "all", True),
           ("pert test", True, "test", False), ("pert test LOO", True, "test", True))


def header() -> dict:
    return {"git_revision": git_revision(), "machine": platform.platform(), "threads": 1,
            "load_average_start": load_average()}


def items(pool, perturbed: bool, split: str):
    return split_items(load_task_set(default_task_set(pool), pool, perturbed=perturbed), split)


def ood() -> dict:
    """Out-of-scope abstention of every pool's default router (dev and test halves), and of the
    SmolLM2 channel router on libero-spatial-goal (test half)."""
    res = {**header(), "command": "moira eval routing --pool P --perturbed --split dev|test --ood out-of-scope --json "
           "(default router; prompt: --router prompt)", "summary": [], "runs": {}}
    plan = [(p, s, None) for p in POOLS for s in ("dev", "test")] + [("libero-spatial-goal", "test", "prompt")]
    for pool_name, split, router in plan:
        pool = load_pool(pool_name)
        r = make_router(router, pool)
        its = items(pool, True, split)
        o = evaluate_ood(r, its, load_out_of_scope("out-of-scope", split), tasks_name=f"{default_task_set(pool)}/perturbed/{split}",
                         ood_name="out-of-scope", split=split, progress=False)
        key = f"{pool_name}/{split}" if router is None else f"{pool_name}/{router}/{split}"
        res["runs"][key] = o.model_dump()
        res["summary"].append({"pool": pool_name, "split": split, "router": o.router, "score_threshold": o.score_threshold,
                               "n_in": o.n_in, "n_out": o.n_out, "out_abstained": o.out_abstained,
                               "in_abstained": o.in_abstained, "auroc": o.auroc, "auroc_confidence": o.auroc_confidence,
                               "by_kind": o.out_abstained_by_kind})
        print(key, o.router, f"out {o.out_abstained:.3f} in {o.in_abstained:.3f}", flush=True)
    return res


def cascade() -> dict:
    """Each cascade against its two parts, its embedding stage and the SmolLM2 channel router alone,
    on every column: the gap-gated cascade (the router's defaults: the LM decides near-ties among
    the best two) on every pool, and the novelty-gated cascade where it is the pool's default."""
    res = {**header(), "cells": {}}
    for pool_name in POOLS:
        pool = load_pool(pool_name)
        lm = make_router("prompt", pool, mode="channel", descriptions="simple")
        cascades = {"gap": make_router("cascade", pool, mode="channel", descriptions="simple", shortlist=2,
                                       gate_on="probability", gate=DEFAULT_GATE, lm_weight=None)}
        if pool.manifest.routing.router == "cascade":
            cascades["novelty"] = make_router(None, pool)
        for key, pert, split, loo in COLUMNS:
            its = items(pool, pert, split)
            p = evaluate_routing(lm, its, leave_one_out=loo, progress=False)
            for kind, cas in cascades.items():
                t0 = time.perf_counter()
                c = evaluate_routing(cas, its, leave_one_out=loo, progress=False)
                e = evaluate_routing(cas.embedding, its, leave_one_out=loo, progress=False)
                cell = {"cascade": c.macro_f1, "embedding": e.macro_f1, "channel": p.macro_f1,
                        "at_least_both_parts": c.macro_f1 >= max(e.macro_f1, p.macro_f1) - 1e-12,
                        "lm_decided": sum("embedding-decided" not in r.flags for r in c.rows), "n": c.n,
                        "cascade_name": c.router, "embedding_name": e.router, "channel_name": lm.name,
                        "seconds": time.perf_counter() - t0}
                res["cells"][f"{pool_name}/{kind}/{key}"] = cell
                print(pool_name, kind, key, json.dumps({k: v for k, v in cell.items()
                                                        if k in ("cascade", "embedding", "channel", "lm_decided")}),
                      flush=True)
    return res


def channel() -> dict:
    """The SmolLM2-135M channel router on libero-suites rephrasings, dev and test halves."""
    res = {**header(), "note": "SmolLM2-135M channel router on libero-suites rephrasings; channel_examples chosen on "
           "the dev half (prompt.CHANNEL_EXAMPLES), the test half reported", "rows": []}
    pool = load_pool("libero-suites")
    for x in (0, 6):
        r = make_router("prompt", pool, mode="channel", descriptions="simple", channel_examples=x)
        for split in ("dev", "test"):
            t0 = time.perf_counter()
            o = evaluate_routing(r, items(pool, True, split), progress=False)
            res["rows"].append({"router": o.router, "pool": pool.name, "variant": f"pert {split}", "n": o.n,
                                "macro_f1": o.macro_f1, "abstained": o.abstained,
                                "seconds": time.perf_counter() - t0, "rows": [row.model_dump() for row in o.rows]})
            print(o.router, split, round(o.macro_f1, 3), flush=True)
    return res


#: The dev cells the novelty gate is chosen on: rephrasings of the dev half with and without each task's
#: examples hidden, and the original instructions (which belong to both halves) with and without.
DEV_COLUMNS = (("pert dev LOO", True, "dev", True), ("pert dev", True, "dev", False),
               ("orig LOO", False, "all", True), ("orig", False, "all", False))
NOVELTY_GRID = (0.8, 0.85, 0.9)
# λ up to 20: the stage's softmax (temperature 0.05) is peaked; the larger λ, the more often the LM overrules it.
LM_WEIGHTS = (None, 1.0, 2.0, 3.0, 5.0, 8.0, 12.0, 20.0)


class MemoLM:
    """The bundled LM with its channel scores memoised: a grid point's LM posterior depends on the
    instruction, the hidden task and the shortlist, never on τ or λ, so each is computed once for
    the whole grid (the same numbers, about 20× fewer LM passes)."""

    def __init__(self, lm):
        self._lm, self._memo = lm, {}

    def continuation_logprobs(self, prefixes, continuation):
        key = (tuple(prefixes), continuation)
        if key not in self._memo:
            self._memo[key] = self._lm.continuation_logprobs(prefixes, continuation)
        return self._memo[key]

    def __getattr__(self, name):
        return getattr(self._lm, name)


def novelty() -> dict:
    """Dev-half choice of the novelty gate (issue 9: unseen tasks). For each threshold τ, the
    embedding router with novel instructions weighing descriptions by 2 (LM weight "none"; the 2
    itself came from an earlier exploration on the same dev cells, not from this grid) and the
    novelty-gated cascade (the SmolLM2 channel router's probabilities multiply the stage's, power λ)
    on every dev cell; the choice per pool family (the LIBERO pools together, Meta-World) is the
    highest summed macro-F1 over its cells, ties to the smaller λ, then the smaller τ."""
    res = {**header(), "criterion": "highest summed macro-F1 over the DEV_COLUMNS cells of the family's pools; "
           "ties: smaller lm_weight (none < numbers), then smaller novelty_threshold",
           "families": {"libero": ["libero-spatial-goal", "libero-suites"], "metaworld": ["metaworld"]},
           "cells": [], "chosen": {}}
    base = {"libero": {"description_weight": 0.3, "template_weight": 1.0},
            "metaworld": {"description_weight": 1.0, "template_weight": 1.0, "template_min_df": 5}}
    # Each pool and each cell's rows are read once, not once per grid point.
    loaded = {name: load_pool(name) for names in res["families"].values() for name in names}
    lm = MemoLM(make_backend(None))
    cells = {name: [(key, loo, items(pool, pert, split)) for key, pert, split, loo in DEV_COLUMNS]
             for name, pool in loaded.items()}
    for family, pools in res["families"].items():
        best = None
        for tau in NOVELTY_GRID:
            for lam in LM_WEIGHTS:
                opts = {**base[family], "novelty_threshold": tau, "novel_description_weight": 2.0}
                total = 0.0
                for pool_name in pools:
                    pool = loaded[pool_name]
                    # calibrated=False: macro-F1 scores the router's own pick, and no grid point should
                    # abstain on a record shipped for another (records exist for the chosen ones only).
                    r = (make_router("embedding", pool, descriptions="all", calibrated=False, **opts) if lam is None else
                         make_router("cascade", pool, mode="channel", descriptions="simple", embedding_descriptions="all",
                                     embedding_options=opts, gate_on="novelty", lm_weight=lam, shortlist=len(pool),
                                     calibrated=False, backend=lm))
                    for key, loo, its in cells[pool_name]:
                        o = evaluate_routing(r, its, leave_one_out=loo, progress=False)
                        total += o.macro_f1
                        res["cells"].append({"family": family, "pool": pool_name, "novelty_threshold": tau,
                                             "lm_weight": lam, "variant": key, "router": o.router, "n": o.n,
                                             "macro_f1": o.macro_f1})
                        print(family, pool_name, tau, lam, key, round(o.macro_f1, 3), flush=True)
                rank = (round(total, 9), -(0 if lam is None else lam + 1), -tau)
                if best is None or rank > best[0]:
                    best = (rank, {"novelty_threshold": tau, "lm_weight": lam, "summed_macro_f1": total})
        res["chosen"][family] = best[1]
    return res


def _with_auto_descriptions(pool, hidden: str | None):
    """``pool`` with ``hidden``'s examples removed (none when None) and the *simple* description of
    every expert with examples replaced by ``moira describe``'s, written from the examples left (the
    abstract ones, which name no objects, are kept; so is the simple one of an expert that never had
    examples, such as Meta-World's generalist)."""
    experts = [e.model_copy(update={"examples": [x for x in e.examples if hidden is None or x.task != hidden]})
               for e in pool.experts]
    # An expert whose only examples are the hidden task's would keep its hand-written description,
    # written with that task in view: refuse rather than report a "strict" cell that is not.
    emptied = [e.id for e, c in zip(pool.experts, experts, strict=True) if e.examples and not c.examples]
    if emptied:
        raise ValueError(f"hiding {hidden!r} leaves {emptied} with no example to describe them from")
    cut = pool.with_experts(experts, name=pool.name)
    auto = describe_pool(cut)
    return cut.with_experts([e.model_copy(update={"descriptions": e.descriptions.model_copy(
        update={"simple": auto.get(e.id, e.descriptions.simple)})}) for e in cut.experts], name=pool.name)


def strict() -> dict:
    """How much of leave-one-out routing comes from descriptions written with the hidden task in view.
    For every pool with examples, the default router (uncalibrated: macro-F1 scores its own pick) on
    the LOO cells three ways: the hand-written descriptions; automatic simple descriptions written
    from all examples ("auto"); and, per hidden task, automatic ones written without that task's
    examples ("auto strict": no text the router reads was written with the task in view, bar the
    object-free abstract descriptions)."""
    res = {**header(), "note": "default router, calibrated=False; LOO cells of the routing table", "cells": {}}
    for pool_name in ("libero-spatial-goal", "libero-suites", "metaworld"):
        pool = load_pool(pool_name)
        auto_pool = _with_auto_descriptions(pool, None)
        for key, pert, split, loo in COLUMNS:
            if not loo:
                continue
            its = items(pool, pert, split)
            cell = {"n": len(its)}
            for kind, p in (("hand-written", pool), ("auto", auto_pool)):
                cell[kind] = evaluate_routing(make_router(None, p, calibrated=False), its, leave_one_out=True,
                                              progress=False).macro_f1
            pred = {}
            for task in sorted({it.task for it in its}):
                r = make_router(None, _with_auto_descriptions(pool, task), calibrated=False)
                for i, it in enumerate(its):
                    if it.task == task:
                        pred[i] = r.route(it.instruction, exclude_task=task).predicted_id
            cell["auto strict"] = metrics([it.expert for it in its], [pred[i] for i in range(len(its))], pool.ids)[0]
            res["cells"][f"{pool_name}/{key}"] = cell
            print(pool_name, key, json.dumps(cell), flush=True)
    return res


#: What the default router is compared with, per pool family (every option named, so none is lent by
#: the manifest): "baseline", the issue's reference, max-similarity over the example instructions alone
#: (the routing table's ``embedding/examples`` row); "previous default", the default router before issue 9's
#: novelty gate (LIBERO ``embedding/all+d0.3+t1``, Meta-World ``embedding/all+d1+t1+m5``).
COMPARATORS = {
    "baseline": {family: {**PLAIN_OPTIONS, "descriptions": "examples"} for family in ("libero", "metaworld")},
    "previous default": {
        "libero": {**PLAIN_OPTIONS, "descriptions": "all", "description_weight": 0.3, "template_weight": 1.0},
        "metaworld": {**PLAIN_OPTIONS, "descriptions": "all", "description_weight": 1.0, "template_weight": 1.0, "template_min_df": 5},
    },
}


def paired() -> dict:
    """Does the default router route unseen tasks better than each comparator (``COMPARATORS``), on
    the same rows? Every LOO cell of the test half (and the originals) of the pools with examples:
    exact McNemar on the rows only one of the two routed right, Holm's correction over the cells of
    each comparator, and a 95% interval of the macro-F1 difference drawing the same tasks for both."""
    from moira.benchmarks.stats import holm, macro_f1_difference_bootstrap, mcnemar_exact_p

    res = {**header(), "comparators": {k: {f: dict(v) for f, v in c.items()} for k, c in COMPARATORS.items()},
           "test": "exact McNemar on discordant rows; Holm over the six cells of each comparator; interval: tasks "
                   "resampled within each expert, the same draws for both routers", "cells": []}
    for pool_name in ("libero-spatial-goal", "libero-suites", "metaworld"):
        pool = load_pool(pool_name)
        family = "metaworld" if pool_name == "metaworld" else "libero"
        default = make_router(None, pool, calibrated=False)
        others = {k: make_router("embedding", pool, calibrated=False, **c[family]) for k, c in COMPARATORS.items()}
        for key, pert, split, loo in COLUMNS:
            if not loo:
                continue
            its = items(pool, pert, split)
            truth = [it.expert for it in its]
            a = evaluate_routing(default, its, leave_one_out=True, progress=False, bootstrap=0)
            ra = [r.predicted == t for r, t in zip(a.rows, truth, strict=True)]
            for name, other in others.items():
                b = evaluate_routing(other, its, leave_one_out=True, progress=False, bootstrap=0)
                rb = [r.predicted == t for r, t in zip(b.rows, truth, strict=True)]
                only_a = sum(x and not y for x, y in zip(ra, rb))
                only_b = sum(y and not x for x, y in zip(ra, rb))
                delta, lo, hi = macro_f1_difference_bootstrap(truth, [r.predicted for r in a.rows],
                                                              [r.predicted for r in b.rows], [it.task for it in its], pool.ids)
                cell = {"comparator": name, "pool": pool_name, "variant": key, "n": len(its),
                        "tasks": len({it.task for it in its}), "router": a.router, "macro_f1": a.macro_f1,
                        "comparator_router": b.router, "comparator_macro_f1": b.macro_f1, "delta": delta,
                        "delta_ci": [lo, hi], "only_default_right": only_a, "only_comparator_right": only_b,
                        "mcnemar_p": mcnemar_exact_p(only_a, only_b)}
                res["cells"].append(cell)
                print(name, pool_name, key, json.dumps({k: cell[k] for k in (
                    "macro_f1", "comparator_macro_f1", "delta", "delta_ci", "only_default_right", "only_comparator_right",
                    "mcnemar_p")}), flush=True)
    for name in COMPARATORS:
        cells = [c for c in res["cells"] if c["comparator"] == name]
        for cell, p in zip(cells, holm([c["mcnemar_p"] for c in cells]), strict=True):
            cell["mcnemar_p_holm"] = p
    return res


# -- issue 22: instructions as people say them --------------------------------------------------
#: The preparation grid (normalize, spelling, spelling_real_words) and each family's lexical weights.
ROBUST_PREP = tuple((f, sp, rw) for sp, rw in ((0, 0.0), (2, 0.0), (2, 5.0), (2, 10.0)) for f in (False, True))
ROBUST_LEXICAL = {"libero": (0.0, 0.5, 1.0, 2.0), "gr1": (0.0, 0.25, 0.5, 1.0), "metaworld": (0.0, 0.5, 1.0, 2.0)}
ROBUST_FAMILIES = {"libero": ("libero-spatial-goal", "libero-suites"), "gr1": ("gr1-embodiments",),
                   "metaworld": ("metaworld",)}
#: The out-of-scope kinds whose abstention counts in the objective (near-misses are reported apart).
ROBUST_OOD_KINDS = ("chore", "non_robot")


def _stage_options(pool) -> tuple[str, dict]:
    """The pool default's embedding router: its descriptions and options (a cascade's stage on LIBERO)."""
    rt = pool.manifest.routing
    if rt.router == "cascade":
        return rt.options.get("embedding_descriptions") or rt.descriptions, dict(rt.options.get("embedding_options", {}))
    return rt.descriptions, dict(rt.options)


def robust_cells(router, pool, calibrate: bool = True) -> dict:
    """Every dev cell of issue 22 for one router: the catalogue's originals and dev rephrasings (with
    and without LOO; GR1's routers read no examples, so no LOO there), the blind set's dev half per
    style with and without LOO, its out-of-scope dev rows by kind and in-scope abstention per style,
    with the router calibrated the way ``moira calibrate`` would (``calibrate_router``)."""
    from moira.routers.calibration import calibrate_router

    if calibrate:
        stage = getattr(router, "embedding", router)
        router._score_threshold = calibrate_router(stage)["score_threshold"]
    cat = default_task_set(pool)
    blind = split_items(load_task_set("routing-dev", pool), "dev")
    loo_ok = pool.name != "gr1-embodiments"
    out = {"router": router.name, "score_threshold": router.score_threshold, "f1": {}, "by_style": {}}
    for key, its, loo in (("orig", load_task_set(cat, pool), False), ("orig LOO", load_task_set(cat, pool), True),
                          ("pert dev", items(pool, True, "dev"), False), ("pert dev LOO", items(pool, True, "dev"), True),
                          ("blind dev", blind, False), ("blind dev LOO", blind, True)):
        if loo and not loo_ok:
            continue
        res = evaluate_routing(router, its, leave_one_out=loo, progress=False, bootstrap=0, batch=True)
        if key.startswith("blind"):
            out["by_style"][key] = {k: v.model_dump() for k, v in res.by_style.items()}
            out["f1"].update({f"{key} {k}": v.macro_f1 for k, v in res.by_style.items()})
        else:
            out["f1"][key] = res.macro_f1
    o = evaluate_ood(router, blind, load_out_of_scope("routing-dev", "dev"), progress=False, batch=True)
    out["ood_by_kind"] = o.out_abstained_by_kind
    out["in_abstained_by_style"] = o.in_abstained_by_style
    out["objective"] = (sum(out["f1"].values()) + sum(o.out_abstained_by_kind[k] for k in ROBUST_OOD_KINDS)
                        - sum(o.in_abstained_by_style.values()))
    return out


def _robust_rank(total: float, opts: dict) -> tuple:
    """Highest summed objective (to 1e-9), then the fewest and smallest changes."""
    return (round(total, 9), -int(opts["normalize"]), -opts["spelling"], -opts["spelling_real_words"],
            -opts["lexical_weight"])


def robust_dev() -> dict:
    """Dev-half choice of issue 22's preparation and word-coverage options, per family (the LIBERO
    pools together: their cascade's MiniLM stage, which decides every non-novel request; GR1 and
    Meta-World: the default embedding router). Objective per pool: the summed macro-F1 of every dev
    cell (``robust_cells``) + the share of the blind set's dev chores and non-robot requests abstained
    − the summed in-scope abstention per style; summed over the family's pools; ties to fewer changes.
    Each grid point is calibrated on the pool's in-scope texts first. Nothing of a test half is read."""
    res = {**header(), "criterion": _robust_rank.__doc__ + " Objective: see robust_dev's docstring.",
           "grid": {"prep": ROBUST_PREP, "lexical": ROBUST_LEXICAL}, "cells": [], "chosen": {}}
    for family, pools in ROBUST_FAMILIES.items():
        best = None
        ranked = []
        for f, sp, rw in ROBUST_PREP:
            for lw in ROBUST_LEXICAL[family]:
                opts = {"normalize": f, "spelling": sp, "spelling_real_words": rw, "lexical_weight": lw}
                total = 0.0
                for pool_name in pools:
                    pool = load_pool(pool_name)
                    desc, base = _stage_options(pool)
                    r = make_router("embedding", pool, descriptions=desc, calibrated=False, **{**base, **opts})
                    t0 = time.perf_counter()
                    cell = robust_cells(r, pool)
                    total += cell["objective"]
                    res["cells"].append({"family": family, "pool": pool_name, "options": opts, **cell,
                                         "seconds": time.perf_counter() - t0})
                    print(family, pool_name, r.name, f"objective {cell['objective']:.3f}",
                          json.dumps({k: round(v, 3) for k, v in cell["f1"].items()}),
                          json.dumps(cell["ood_by_kind"]), flush=True)
                rank = _robust_rank(total, opts)
                ranked.append((rank, opts, total))
                if best is None or rank > best[0]:
                    best = (rank, opts, total)
        res["chosen"][family] = {"options": best[1], "objective": best[2],
                                 "ranking": [{"options": o, "objective": t} for _, o, t in sorted(ranked, key=lambda x: x[0], reverse=True)]}
        print("chosen", family, json.dumps(res["chosen"][family]["options"]), flush=True)
    return res


#: How many of the stage grid's best LIBERO points the cascade is run on (``robust_cascade``).
ROBUST_CASCADE_TOP = 3


def robust_cascade() -> dict:
    """Second step for the LIBERO pools: the default cascade (SmolLM2-135M channel on novel requests,
    power 8) with the ``ROBUST_CASCADE_TOP`` best stage options of routing-robust-dev.json, and with
    the stage unchanged, on the same dev cells and objective; the highest summed objective is chosen."""
    dev = json.loads((OUT / "routing-robust-dev.json").read_text())
    cands = [c["options"] for c in dev["chosen"]["libero"]["ranking"][:ROBUST_CASCADE_TOP]]
    none = {"normalize": False, "spelling": 0, "spelling_real_words": 0.0, "lexical_weight": 0.0}
    if none not in cands:
        cands.append(none)
    res = {**header(), "stage_file_revision": dev["git_revision"], "candidates": cands, "cells": [], "chosen": None}
    lm = MemoLM(make_backend(None))
    best = None
    for opts in cands:
        total = 0.0
        for pool_name in ROBUST_FAMILIES["libero"]:
            pool = load_pool(pool_name)
            base = dict(pool.manifest.routing.options["embedding_options"])
            r = make_router(None, pool, calibrated=False, backend=lm, embedding_options={**base, **opts})
            t0 = time.perf_counter()
            cell = robust_cells(r, pool)
            total += cell["objective"]
            res["cells"].append({"pool": pool_name, "options": opts, **cell, "seconds": time.perf_counter() - t0})
            print(pool_name, r.embedding.name, f"objective {cell['objective']:.3f}",
                  json.dumps({k: round(v, 3) for k, v in cell["f1"].items()}), json.dumps(cell["ood_by_kind"]), flush=True)
        rank = _robust_rank(total, opts)
        if best is None or rank > best[0]:
            best = (rank, opts, total)
    res["chosen"] = {"options": best[1], "objective": best[2]}
    print("chosen", json.dumps(res["chosen"]), flush=True)
    return res


#: The pool defaults before issue 22, every option named (no option of a newer manifest can leak in);
#: their calibration records stay in the manifests under their own names.
_STAGE_BEFORE = {**PLAIN_OPTIONS, "description_weight": 0.3, "template_weight": 1.0, "novelty_threshold": 0.9,
                 "novel_description_weight": 2.0}
PREVIOUS_DEFAULTS = {
    "libero-spatial-goal": ("cascade", {"descriptions": "simple", "mode": "channel", "shortlist": 4, "gate_on": "novelty",
                                        "lm_weight": 8.0, "embedding_descriptions": "all", "embedding_options": _STAGE_BEFORE}),
    "libero-suites": ("cascade", {"descriptions": "simple", "mode": "channel", "shortlist": 4, "gate_on": "novelty",
                                  "lm_weight": 8.0, "embedding_descriptions": "all", "embedding_options": _STAGE_BEFORE}),
    "gr1-embodiments": ("embedding", {**PLAIN_OPTIONS, "descriptions": "simple"}),
    "metaworld": ("embedding", {**PLAIN_OPTIONS, "descriptions": "all", "description_weight": 1.0, "template_weight": 1.0,
                                "template_min_df": 5, "novelty_threshold": 0.8, "novel_description_weight": 2.0}),
}
#: Their shipped thresholds (checked, so a comparison never runs on a recalibrated "previous" router).
PREVIOUS_THRESHOLDS = {"libero-spatial-goal": 1.4266, "libero-suites": 1.4846, "gr1-embodiments": 0.3292,
                       "metaworld": 1.6598}


#: The revision whose manifests hold the defaults before issue 22 (the merge base of issue-22 and main
#: before issue 22's defaults were written); ``_check_previous`` reads them there, so the hand-written
#: ``PREVIOUS_DEFAULTS`` cannot drift from what was shipped.
PREVIOUS_REVISION = "d2e5214"
_MANIFESTS = {"libero-spatial-goal": "libero-spatial-goal.yaml", "libero-suites": "libero-suites.yaml",
              "gr1-embodiments": "gr1-embodiments.yaml", "metaworld": "metaworld/pool.yaml"}


def _check_previous(pool_name: str, prev) -> None:
    """Refuse to compare unless ``PREVIOUS_DEFAULTS[pool_name]`` is the routing block of the manifest at
    ``PREVIOUS_REVISION`` (every option it names has that value, every other option its default) and
    ``prev``'s threshold is the record that manifest kept for the router's scores."""
    import subprocess

    import yaml

    text = subprocess.run(["git", "show", f"{PREVIOUS_REVISION}:src/moira/experts/pools/{_MANIFESTS[pool_name]}"],
                          cwd=OUT.parents[1], capture_output=True, text=True, check=True).stdout
    old = yaml.safe_load(text)
    name, cfg = PREVIOUS_DEFAULTS[pool_name]
    rt = old["routing"]
    assert rt["router"] == name and rt["descriptions"] == cfg["descriptions"], (pool_name, rt)
    opts = dict(rt.get("options", {}))
    stage_old = opts.pop("embedding_options", None)
    for k, v in opts.items():
        assert cfg[k] == v, (pool_name, k, cfg[k], v)
    stage_cfg = cfg.get("embedding_options", cfg)
    stage_old = stage_old if stage_old is not None else opts
    for k, v in stage_cfg.items():
        if k in PLAIN_OPTIONS:
            assert v == stage_old.get(k, PLAIN_OPTIONS[k]), (pool_name, k, v, stage_old.get(k))
    stage = getattr(prev, "embedding", prev)
    rec = [c for c in old["calibration"] if c["router"] == stage.name]
    assert rec and rec[0]["score_threshold"] == prev.score_threshold == PREVIOUS_THRESHOLDS[pool_name], (
        pool_name, stage.name, rec, prev.score_threshold)


def _pair(cond: str, kind: str, a_ok, b_ok, a_val: float, b_val: float, extra: dict | None = None) -> dict:
    """One condition of the table: both routers' figure on the same rows and the exact McNemar test
    on the rows only one of them treats right."""
    from moira.benchmarks.stats import mcnemar_exact_p

    only_new = sum(x and not y for x, y in zip(a_ok, b_ok, strict=True))
    only_prev = sum(y and not x for x, y in zip(a_ok, b_ok, strict=True))
    return {"condition": cond, "kind": kind, "n": len(a_ok), "new": a_val, "previous": b_val, "delta": a_val - b_val,
            "only_new_right": only_new, "only_previous_right": only_prev, "mcnemar_p": mcnemar_exact_p(only_new, only_prev),
            **(extra or {})}


def _worse(c: dict) -> bool:
    """The new default treats fewer of the condition's rows right than the previous one."""
    return c["only_previous_right"] > c["only_new_right"]


def robust() -> dict:
    """Issue 22's table: every condition of every built-in pool, the default before issue 22
    (``PREVIOUS_DEFAULTS``, checked against the manifests at ``PREVIOUS_REVISION``) against the current
    default on the same rows: the test halves of the catalogue's rephrasings and of the blind set (per
    style), the originals (which have no halves), with and without leave-one-task-out (not on GR1,
    whose defaults route by descriptions alone); in-scope abstention per style; the test halves of the
    blind set's and the built-in out-of-scope requests, by kind. Macro-F1 conditions: exact McNemar on
    the rows only one router routes right, and a 95% interval of Δ macro-F1 that resamples tasks (the
    same draws for both). Abstention conditions: McNemar on the rows only one router treats right
    (in scope: not abstained; out of scope: abstained). Holm over every condition of the table (all
    pools). Beside the table, not in Holm's family: all 100 of the blind set's out-of-scope requests by
    kind (the dev half among them chose the defaults). Latency: both routers on the same test rows in
    one process, interleaved (alternating which goes first per row), p50 and p95 of each and the p50
    ratio; the load average before and after each pool's latency loop is recorded."""
    from moira.benchmarks.stats import holm, macro_f1_difference_bootstrap
    from moira.tasks import STYLES

    res = {**header(), "test": robust.__doc__, "previous_revision": PREVIOUS_REVISION, "pools": {}, "cells": [],
           "ood_all": [], "latency": {}, "rows": {}}
    lm = make_backend(None)
    for pool_name, (prev_name, prev_cfg) in PREVIOUS_DEFAULTS.items():
        t_pool = time.perf_counter()
        pool = load_pool(pool_name)
        kw = {"backend": lm} if prev_name == "cascade" else {}
        prev = make_router(prev_name, pool, **kw, **prev_cfg)
        _check_previous(pool_name, prev)
        new = make_router(None, pool, **({"backend": lm} if pool.manifest.routing.router == "cascade" else {}))
        stage = getattr(new, "embedding", new)
        res["pools"][pool_name] = {"previous": prev.name, "new": new.name,
                                   "previous_stage": getattr(prev, "embedding", prev).name, "new_stage": stage.name,
                                   "previous_threshold": prev.score_threshold, "new_threshold": new.score_threshold}
        print(pool_name, res["pools"][pool_name], flush=True)
        cat = default_task_set(pool)
        blind = split_items(load_task_set("routing-dev", pool), "test")
        cells = []
        plans = [("originals", load_task_set(cat, pool), False), ("originals LOO", load_task_set(cat, pool), True),
                 ("rephrasings test", items(pool, True, "test"), False),
                 ("rephrasings test LOO", items(pool, True, "test"), True),
                 ("blind test", blind, False), ("blind test LOO", blind, True)]
        for key, its, loo in plans:
            if loo and pool_name == "gr1-embodiments":
                continue  # both GR1 defaults route by descriptions alone: no example to hide
            t0 = time.perf_counter()
            # batch=True: the same decisions as one route() per row (tested); latency is measured below.
            a = evaluate_routing(new, its, leave_one_out=loo, progress=False, bootstrap=0, batch=True)
            b = evaluate_routing(prev, its, leave_one_out=loo, progress=False, bootstrap=0, batch=True)
            groups = [(key, list(range(len(its))))] if not key.startswith("blind") else [
                (f"{key} {st}", [i for i, it in enumerate(its) if it.style == st]) for st in STYLES
                if any(it.style == st for it in its)]
            for cond, idx in groups:
                truth = [its[i].expert for i in idx]
                pa, pb = [a.rows[i].predicted for i in idx], [b.rows[i].predicted for i in idx]
                fa, fb = metrics(truth, pa, pool.ids)[0], metrics(truth, pb, pool.ids)[0]
                d, lo, hi = macro_f1_difference_bootstrap(truth, pa, pb, [its[i].task for i in idx], pool.ids)
                cells.append(_pair(cond, "macro-F1", [x == t for x, t in zip(pa, truth, strict=True)],
                                   [x == t for x, t in zip(pb, truth, strict=True)], fa, fb,
                                   {"delta_ci": [lo, hi], "tasks": len({its[i].task for i in idx})}))
                print(pool_name, cond, json.dumps({k: cells[-1][k] for k in ("new", "previous", "only_new_right",
                                                                             "only_previous_right", "mcnemar_p")}), flush=True)
                if not loo:
                    ka = [a.rows[i].abstained for i in idx]
                    kb = [b.rows[i].abstained for i in idx]
                    cells.append(_pair(f"{cond}: in-scope abstained", "abstained (in scope, lower is better)",
                                       [not x for x in ka], [not x for x in kb], float(np.mean(ka)), float(np.mean(kb))))
            res["rows"][f"{pool_name}/{key}"] = [
                {"instruction": it.instruction, "task": it.task, "style": it.style, "expert": it.expert,
                 "new": ra.predicted, "previous": rb.predicted, "new_abstained": ra.abstained,
                 "previous_abstained": rb.abstained} for it, ra, rb in zip(its, a.rows, b.rows, strict=True)]
            print(f"  {time.perf_counter() - t0:.0f} s", flush=True)
        for ood_name, label in (("routing-dev", "blind out-of-scope"), ("out-of-scope", "built-in out-of-scope")):
            rows_all = load_out_of_scope(ood_name, "all")
            test_set = {o.instruction for o in load_out_of_scope(ood_name, "test")}
            da = [d.abstained for d in new.route_batch([o.instruction for o in rows_all])]
            db = [d.abstained for d in prev.route_batch([o.instruction for o in rows_all])]
            for kind in sorted({o.kind for o in rows_all}):
                for half, target in (("test", cells), ("all", res["ood_all"])):
                    idx = [i for i, o in enumerate(rows_all) if o.kind == kind and (half == "all" or o.instruction in test_set)]
                    if half == "all" and ood_name != "routing-dev":
                        continue
                    cell = _pair(f"{label} {half}: {kind}", "abstained (out of scope, higher is better)",
                                 [da[i] for i in idx], [db[i] for i in idx], float(np.mean([da[i] for i in idx])),
                                 float(np.mean([db[i] for i in idx])))
                    if half == "all":
                        cell["pool"] = pool_name
                    target.append(cell)
                    print(pool_name, cell["condition"], cell["new"], cell["previous"], flush=True)
            res["rows"][f"{pool_name}/{ood_name}"] = [
                {"instruction": o.instruction, "kind": o.kind, "test_half": o.instruction in test_set,
                 "new_abstained": x, "previous_abstained": y} for o, x, y in zip(rows_all, da, db, strict=True)]
        for cell in cells:
            cell["pool"] = pool_name
        res["cells"] += cells
        # Latency: the same test rows, both routers, interleaved, alternating which goes first.
        texts = [it.instruction for it in items(pool, True, "test") + blind]
        lat = {"new": [], "previous": []}
        load_before = load_average()
        for i, t in enumerate(texts):
            order = (("new", new), ("previous", prev)) if i % 2 == 0 else (("previous", prev), ("new", new))
            for name, r in order:
                lat[name].append(r.route(t).latency_ms)
        p50 = {k: float(np.percentile(v, 50)) for k, v in lat.items()}
        res["latency"][pool_name] = {"n": len(texts), "new_p50_ms": p50["new"], "previous_p50_ms": p50["previous"],
                                     "new_p95_ms": float(np.percentile(lat["new"], 95)),
                                     "previous_p95_ms": float(np.percentile(lat["previous"], 95)),
                                     "ratio_p50": p50["new"] / p50["previous"],
                                     "load_average_before": load_before, "load_average_after": load_average()}
        print(pool_name, "latency", json.dumps(res["latency"][pool_name]),
              f"pool total {time.perf_counter() - t_pool:.0f} s", flush=True)
    for cell, p in zip(res["cells"], holm([c["mcnemar_p"] for c in res["cells"]]), strict=True):
        cell["mcnemar_p_holm"] = p
    res["holm_family"] = len(res["cells"])
    res["acceptance"] = robust_acceptance(res)
    return res


def robust_gate() -> dict:
    """Why the LIBERO cascades' latency moves: the share of ``robust``'s latency rows (the same test
    rows) whose MiniLM stage flags them novel, which sends them to SmolLM2 (the LM itself is not run)."""
    res = {**header(), "pools": {}}
    for pool_name in ("libero-spatial-goal", "libero-suites"):
        pool = load_pool(pool_name)
        prev = make_router(PREVIOUS_DEFAULTS[pool_name][0], pool, **PREVIOUS_DEFAULTS[pool_name][1]).embedding
        new = make_router(None, pool).embedding
        texts = [it.instruction for it in items(pool, True, "test") + split_items(load_task_set("routing-dev", pool), "test")]
        res["pools"][pool_name] = {"n": len(texts), **{
            f"{who}_to_lm": float(np.mean(["novel" in f for f in r.score_batch(texts, [None] * len(texts))[3]]))
            for who, r in (("previous", prev), ("new", new))}}
        print(pool_name, json.dumps(res["pools"][pool_name]), flush=True)
    return res


#: Issue 22's acceptance targets that name a figure: leave-one-task-out on the test half, per pool.
LOO_TARGETS = {"libero-spatial-goal": 0.93, "libero-suites": 0.83, "metaworld": 0.87}
BLIND_STYLES = ("plain", "spoken", "noisy", "terse", "verbose")


def robust_acceptance(res: dict) -> list[dict]:
    """Each acceptance target of issue 22, per pool where it applies: the figure, the bound, met or not."""
    by = {(c["pool"], c["condition"]): c for c in res["cells"]}
    out = []

    def add(target: str, pool: str, cond: str, value: float, ok: bool) -> None:
        out.append({"target": target, "pool": pool, "condition": cond, "value": value, "met": bool(ok)})

    for pool in res["pools"]:
        for st in BLIND_STYLES:
            c = by[(pool, f"blind test {st}")]
            add("macro-F1 on trained tasks >= 0.97 in every style", pool, c["condition"], c["new"], c["new"] >= 0.97)
        c = by[(pool, "rephrasings test")]
        add("macro-F1 on trained tasks >= 0.97 in every style", pool, c["condition"], c["new"], c["new"] >= 0.97)
        c = by[(pool, "originals")]
        add("original instructions 1.00", pool, c["condition"], c["new"], c["new"] >= 1.0)
        if pool in LOO_TARGETS:
            c = by[(pool, "rephrasings test LOO")]
            add(f"leave-one-task-out >= {LOO_TARGETS[pool]:.2f} (the figure before)", pool, c["condition"], c["new"],
                c["new"] >= LOO_TARGETS[pool])
            for st in BLIND_STYLES:
                c = by[(pool, f"blind test LOO {st}")]
                add("leave-one-task-out: no style below 0.80", pool, c["condition"], c["new"], c["new"] >= 0.80)
        for cond in ([f"blind test {st}: in-scope abstained" for st in BLIND_STYLES]
                     + ["rephrasings test: in-scope abstained", "originals: in-scope abstained"]):
            c = by[(pool, cond)]
            add("in-scope abstention <= 5% in every style", pool, cond, c["new"], c["new"] <= 0.05)
        for kind in ("chore", "non_robot"):
            c = by[(pool, f"blind out-of-scope test: {kind}")]
            add("out-of-scope abstention >= 95% (blind set's chores, non-robot requests)", pool, c["condition"],
                c["new"], c["new"] >= 0.95)
        worse = [c for c in res["cells"] if c["pool"] == pool and _worse(c) and c["mcnemar_p_holm"] < 0.05]
        add("no condition worse than the previous default (paired, 5% after Holm)", pool,
            "; ".join(c["condition"] for c in worse) or "none", len(worse), not worse)
        lat = res["latency"][pool]
        add("routing latency p50 <= 1.2 x the previous default's", pool, "p50 ratio", lat["ratio_p50"],
            lat["ratio_p50"] <= 1.2)
    return out


def robust_markdown(res: dict) -> str:
    """The results page's tables from ``routing-robust.json``: every condition, previous and new, the
    paired test; the blind set's 100 out-of-scope requests; latency; the acceptance targets."""
    def fmt(c, x):
        return f"{x:.0%}" if not c["kind"].startswith("macro") else f"{x:.2f}"

    lines = ["| pool | condition | n | previous | new | Δ [95%, tasks resampled] | only new / only previous right | "
             "McNemar p (Holm) |", "|---|---|---:|---:|---:|---|---:|---:|"]
    for c in res["cells"]:
        pct = not c["kind"].startswith("macro")
        ci = f" [{c['delta_ci'][0]:+.2f}, {c['delta_ci'][1]:+.2f}]" if c.get("delta_ci") else ""
        delta = f"{c['delta'] * 100:+.0f} pts" if pct else f"{c['delta']:+.2f}"
        p, ph = c["mcnemar_p"], c["mcnemar_p_holm"]
        sig = "**" if ph < 0.05 else ""
        lines.append(f"| {c['pool']} | {c['condition']} | {c['n']} | {fmt(c, c['previous'])} | {fmt(c, c['new'])} | "
                     f"{delta}{ci} | {c['only_new_right']} / {c['only_previous_right']} | {p:.2g} ({sig}{ph:.2g}{sig}) |")
    ood = ["| pool | blind set, all 100 out-of-scope requests | n | previous | new | only new / only previous right | "
           "McNemar p (not adjusted) |", "|---|---|---:|---:|---:|---:|---:|"]
    for c in res["ood_all"]:
        ood.append(f"| {c['pool']} | {c['condition'].split(': ')[1]} | {c['n']} | {c['previous']:.0%} | {c['new']:.0%} | "
                   f"{c['only_new_right']} / {c['only_previous_right']} | {c['mcnemar_p']:.2g} |")
    lat = ["| pool | rows | previous p50 ms | new p50 ms | ratio | previous p95 ms | new p95 ms |",
           "|---|---:|---:|---:|---:|---:|---:|"]
    for pool, v in res["latency"].items():
        lat.append(f"| {pool} | {v['n']} | {v['previous_p50_ms']:.1f} | {v['new_p50_ms']:.1f} | {v['ratio_p50']:.2f} | "
                   f"{v['previous_p95_ms']:.0f} | {v['new_p95_ms']:.0f} |")
    acc = ["| target | pool | condition | new | met |", "|---|---|---|---:|---|"]
    for a in res["acceptance"]:
        v = a["value"]
        shown = f"{v:.0%}" if "abstention" in a["target"] else (str(v) if isinstance(v, int) else f"{v:.2f}")
        acc.append(f"| {a['target']} | {a['pool']} | {a['condition']} | {shown} | {'met' if a['met'] else '**missed**'} |")
    return "\n\n".join("\n".join(t) for t in (lines, ood, lat, acc)) + "\n"


def robust_plot(res: dict, path: Path) -> Path:
    """Macro-F1 and in-scope abstention per style (blind test half, no LOO), previous against new, per pool."""
    from moira.benchmarks.plotting import pyplot, save_figure
    from moira.tasks import STYLES

    plt = pyplot()
    pools = list(res["pools"])
    styles = [s for s in STYLES if s != "original"]
    fig, axes = plt.subplots(2, len(pools), figsize=(3.6 * len(pools), 6.2), sharey="row", squeeze=False)
    by = {(c["pool"], c["condition"]): c for c in res["cells"]}
    x = np.arange(len(styles))
    for j, pool in enumerate(pools):
        for i, (suffix, label) in enumerate((("", "macro-F1 (trained tasks)"), (": in-scope abstained", "in-scope abstained"))):
            ax = axes[i][j]
            cs = [by.get((pool, f"blind test {s}{suffix}")) for s in styles]
            for k, (who, colour) in enumerate((("previous", "#999999"), ("new", "#1f77b4"))):
                ax.bar(x + (k - 0.5) * 0.38, [c[who] if c else 0 for c in cs], 0.38, label=f"{who} default", color=colour)
            ax.set_xticks(x, styles, rotation=30)
            if i == 0:
                ax.set_title(pool, fontsize=10)
                ax.set_ylim(0.6, 1.02)
                ax.axhline(0.97, color="black", lw=0.8, ls="--")
            else:
                ax.set_ylim(0, 0.35)
                ax.axhline(0.05, color="black", lw=0.8, ls="--")
            if j == 0:
                ax.set_ylabel(label)
    axes[0][0].legend(fontsize=8, loc="lower left")
    fig.suptitle("blind set, test half: previous vs new default (dashed: issue 22 targets)", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


#: The generated part of a results page lies between these two lines.
MARKERS = ("<!-- generated by scripts/routing_results.py: start -->", "<!-- generated by scripts/routing_results.py: end -->")


def write_between_markers(page: Path, text: str) -> None:
    """Replace what lies between ``MARKERS`` in ``page`` (the hand-written rest stays); a page without
    them gets them, with ``text``, at its end."""
    old = page.read_text() if page.exists() else ""
    start, end = MARKERS
    if start in old and end in old:
        head, rest = old.split(start, 1)
        tail = rest.split(end, 1)[1]
    else:
        head, tail = old + ("\n" if old else ""), "\n"
    page.write_text(f"{head}{start}\n\n{text}\n{end}{tail}")


FILES = {"strict": ("routing-strict-loo.json", strict), "novelty": ("routing-novelty-dev.json", novelty), "ood": ("routing-ood.json", ood), "cascade": ("routing-cascade.json", cascade),
         "channel": ("routing-channel-suites.json", channel), "paired": ("routing-paired.json", paired),
         "robust-dev": ("routing-robust-dev.json", robust_dev),
         "robust-cascade": ("routing-robust-cascade-dev.json", robust_cascade),
         "robust": ("routing-robust.json", robust), "robust-gate": ("routing-robust-gate.json", robust_gate)}

if __name__ == "__main__":
    if len(sys.argv) != 2 or sys.argv[1] not in FILES:
        sys.exit(f"usage: {sys.argv[0]} {'|'.join(FILES)}")
    from moira.cli.common import quiet_libraries

    quiet_libraries()
    name, fn = FILES[sys.argv[1]]
    out = fn()
    out["load_average_end"] = load_average()
    (OUT / name).write_text(json.dumps(out, indent=2) + "\n")
    print(f"→ {OUT / name}")
    if sys.argv[1] == "robust":
        page = OUT / "routing-robust.md"
        write_between_markers(page, robust_markdown(out))
        robust_plot(out, OUT.parent / "routing-robust-styles.png")
        print(f"→ {page} (its generated tables), {OUT.parent / 'routing-robust-styles.png'}")
