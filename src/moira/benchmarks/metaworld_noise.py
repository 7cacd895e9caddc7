"""Choosing the Meta-World text noise on a seed, start states and rephrasings the report does not use.

``TrainConfig.text_noise`` (Gaussian noise on the instruction embedding in training) is the one
hyperparameter of the recipe chosen by looking at closed-loop results. This module makes that choice
reproducible and keeps it apart from the published `standard` report:

* **training seed 0** (its own demonstrations, recording seed 0, held-out fold 0: the shipped
  pool's recipe); the report uses training seeds 1-3;
* **evaluation seed 1000** (start states 0 .. ``episodes - 1``); the report uses seed 2000;
* the **dev half** of the hand-written rephrasings (``moira.tasks.splits``); the report's rephrased
  conditions use the test half only.

Every value of the grid trains one seed-0 pool (``scripts/select_metaworld_noise.sh``: no compute or
parameter baselines, only what the criterion needs) and runs, through the same episode engine and
worker units as the bench, the joint adapter and the oracle specialists on every trained task, on
the original instruction and on the dev-half rephrasing, the same (task, start state) episodes for
every value.

**Criterion, fixed before any result was seen:** the value with the highest mean success over
the four cells {oracle specialists, joint adapter} x {original instructions, dev rephrasings}, all
trained tasks of seed 0, pooled over episodes (every cell has the same number of episodes, so this
is the total number of successes). An exact tie goes to the incumbent (``TEXT_NOISE_DEFAULT``), and
otherwise to the smallest value. Paired differences against the incumbent (exact McNemar on the
matched episodes) are written beside the choice to show how firm it is; they do not enter it.

Usage::

    python -m moira.benchmarks.metaworld_noise --grid 0,0.02,0.04,0.08 --out docs/metaworld/noise-selection.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, replace
from fractions import Fraction
from pathlib import Path
from typing import Any

from moira.benchmarks.metaworld_bench import (EPISODE_COLUMNS, TRAINED_CONDITIONS, BenchProfile, _EX_LOO, _unit_worker,
                                              build_items, eval_tasks, run_unit)
from moira.errors import InputError

__all__ = ["CRITERION", "GRID", "SELECTION_PROFILE", "choose", "grid_pool", "run_selection", "summarise"]

# The grid: no noise, half, the incumbent, double.
GRID: tuple[float, ...] = (0.0, 0.02, 0.04, 0.08)
CRITERION = ("highest mean success over {oracle specialists, joint adapter} x {original instructions, dev-half "
             "rephrasings}, every trained task of training seed 0, evaluation seed 1000, pooled over episodes; an exact "
             "tie goes to the incumbent, otherwise to the smallest value; paired differences against the incumbent "
             "are reported and do not enter the choice")
# Cells of the criterion: the methods and conditions it averages over.
METHODS = ("joint", "oracle")
# 5 start states per task and condition: 46 trained tasks x 2 conditions x 2 methods x 5 = 920
# episodes per value, about 3.6 CPU-minutes each on this machine (measured); enough to separate
# values a few points apart in total, not per task.
SELECTION_PROFILE = BenchProfile(
    "noise-selection", tasks_per_family=None, episodes=5, max_steps=500, routers=(_EX_LOO,), offline_episodes=0,
    seed=1000, rephrasings="dev", methods=METHODS, pools=("metaworld",),
)


def grid_pool(value: float, root: str | Path = "runs/pools") -> str:
    """The folder of the seed-0 pool trained with text noise ``value`` (as the script names it)."""
    return str(Path(root) / f"noise-s0-{value:g}")


def _label(value: float) -> str:
    return f"noise={value:g}"


def summarise(rows: Sequence[Sequence[Any]], values: Sequence[float]) -> dict[str, dict[str, Any]]:
    """Per value (its label): successes and episodes per (method, condition) cell and over all cells.

    ``rows`` are the bench's episode rows (``EPISODE_COLUMNS``) with the value's label as the seed.
    """
    col = {c: k for k, c in enumerate(EPISODE_COLUMNS)}
    out: dict[str, dict[str, Any]] = {}
    for v in values:
        lab = _label(v)
        mine = [r for r in rows if r[col["seed"]] == lab]
        cells = {}
        for m in METHODS:
            for c in TRAINED_CONDITIONS:
                xs = [bool(r[col["success"]]) for r in mine if r[col["method"]] == m and r[col["condition"]] == c]
                cells[f"{m}/{c}"] = {"successes": sum(xs), "episodes": len(xs), "rate": sum(xs) / len(xs) if xs else None}
        n = sum(x["episodes"] for x in cells.values())
        s = sum(x["successes"] for x in cells.values())
        out[lab] = {"text_noise": v, "cells": cells, "successes": s, "episodes": n, "score": s / n if n else None}
    return out


def choose(summary: Mapping[str, Mapping[str, Any]], incumbent: float) -> float:
    """The criterion: the value with the highest pooled success; exact ties → incumbent, then smallest value."""
    scored = [(float(r["text_noise"]), Fraction(int(r["successes"]), int(r["episodes"])))
              for r in summary.values() if r["episodes"]]
    if not scored:
        raise InputError("no episodes to choose a text noise from")
    best = max(f for _, f in scored)
    tied = sorted(v for v, f in scored if f == best)
    return incumbent if incumbent in tied else tied[0]


def paired_against(rows: Sequence[Sequence[Any]], values: Sequence[float], incumbent: float) -> dict[str, dict]:
    """Each value against the incumbent on the same (method, condition, task, start state) episodes."""
    from moira.benchmarks.stats import mcnemar_exact_p

    col = {c: k for k, c in enumerate(EPISODE_COLUMNS)}

    def outcomes(v: float) -> dict[tuple, bool]:
        return {(r[col["method"]], r[col["condition"]], r[col["task"]], r[col["episode"]]): bool(r[col["success"]])
                for r in rows if r[col["seed"]] == _label(v)}

    ref = outcomes(incumbent)
    out = {}
    for v in values:
        if v == incumbent:
            continue
        mine = outcomes(v)
        keys = sorted(set(mine) & set(ref))
        a = sum(1 for k in keys if mine[k] and not ref[k])
        b = sum(1 for k in keys if ref[k] and not mine[k])
        out[_label(v)] = {"vs": _label(incumbent), "pairs": len(keys), "only_value": a, "only_incumbent": b,
                          "diff_points": 100 * (a - b) / len(keys) if keys else None, "p_mcnemar": mcnemar_exact_p(a, b)}
    return out


def _pool_record(ref: str) -> dict[str, Any]:
    from moira.experts import load_pool

    p = load_pool(ref)
    cfg = (p.manifest.meta or {}).get("train_config", {})
    return {"pool": ref, "fingerprint": p.fingerprint(), "train_seed": cfg.get("seed"), "text_noise": cfg.get("text_noise"),
            "backbone_sha256": p.manifest.backbone.sha256,
            "adapter_sha256": {e.id: e.adapter.sha256 for e in p if e.adapter is not None},
            "held_out": sorted(t for e in p for t in e.held_out_tasks)}


def run_selection(pools: Mapping[float, str], profile: BenchProfile = SELECTION_PROFILE, workers: int = 2,
                  incumbent: float | None = None, encoder: Any = None, progress: bool = True) -> dict[str, Any]:
    """Evaluate one seed-0 pool per text-noise value and apply the criterion.

    Args:
        pools: text-noise value → pool folder trained with it (training seed 0 for all).
        profile: the episode grid (``SELECTION_PROFILE``: evaluation seed 1000, dev rephrasings).
        workers: worker processes for the (pool, task) units; results do not depend on it.
        incumbent: the value ties go to (default ``TEXT_NOISE_DEFAULT``).
        encoder: a text encoder object (tests); forces one process.

    Returns:
        The self-describing result (config, per-pool provenance, per-episode rows, summary, choice).
    """
    import torch

    from moira.experts import load_pool
    from moira.provenance import git_revision, load_average
    from moira.train.metaworld import TEXT_NOISE_DEFAULT

    torch.set_num_threads(1)
    incumbent = TEXT_NOISE_DEFAULT if incumbent is None else incumbent
    if profile.rephrasings == "test":
        raise InputError("the text noise is chosen on the dev half (or all) of the rephrasings, never the test half")
    values = sorted(pools)
    if incumbent not in values:
        raise InputError(f"the grid {values} must hold the incumbent text noise {incumbent}")
    t0, load_start, revision = time.perf_counter(), load_average(), git_revision()
    loaded = {v: load_pool(pools[v]) for v in values}
    records = {_label(v): _pool_record(pools[v]) for v in values}
    for v, rec in zip(values, records.values(), strict=True):
        if rec["text_noise"] is not None and float(rec["text_noise"]) != v:
            raise InputError(f"pool {pools[v]} was trained with text noise {rec['text_noise']}, not {v}")
    if len({(r["train_seed"], tuple(r["held_out"])) for r in records.values()}) != 1:
        raise InputError("every pool of the grid needs the same training seed and held-out tasks")
    trained = eval_tasks(list(loaded.values()), profile)
    units = []
    for v in values:
        items = [i for i in build_items(loaded[v], profile, trained) if i.condition in TRAINED_CONDITIONS]
        by_task: dict[str, list] = {}
        for i in items:
            by_task.setdefault(i.task, []).append(i)
        units += [(pools[v], _label(v), its) for its in by_task.values()]
    rows: list[tuple] = []
    cpu = 0.0
    n_workers = 1 if encoder is not None else workers
    if n_workers == 1:
        for ref, lab, its in units:
            c0 = time.process_time()
            rows += run_unit(ref, lab, "multi-lora", profile, its, encoder=encoder)
            cpu += time.process_time() - c0
    else:
        import multiprocessing as mp

        from rich.progress import Progress

        with Progress(disable=not progress) as bar, mp.get_context("spawn").Pool(n_workers) as wp:
            job = bar.add_task("noise-selection units", total=len(units))
            args = [(k, ref, lab, "multi-lora", profile, its) for k, (ref, lab, its) in enumerate(units)]
            got: dict[int, list] = {}
            for k, r, c in wp.imap_unordered(_unit_worker, args, chunksize=1):
                got[k], cpu = r, cpu + c
                bar.advance(job)
            rows = [x for k in range(len(units)) for x in got[k]]
    shipped = _pool_record("metaworld")
    inc = records[_label(incumbent)]
    same_as_shipped = (inc["backbone_sha256"] == shipped["backbone_sha256"]
                       and inc["adapter_sha256"] == shipped["adapter_sha256"])
    summary = summarise(rows, values)
    chosen = choose(summary, incumbent)
    return {
        "benchmark": "metaworld-noise-selection",
        "criterion": CRITERION,
        "grid": values,
        "incumbent": incumbent,
        "chosen": chosen,
        "changed": chosen != incumbent,
        "summary": summary,
        "paired_vs_incumbent": paired_against(rows, values, incumbent),
        "config": {"profile": asdict(replace(profile, pools=tuple(pools[v] for v in values))),
                   "trained_tasks": trained, "methods": list(METHODS), "conditions": list(TRAINED_CONDITIONS),
                   "workers": n_workers},
        "pools": records,
        # Whether the incumbent's seed-0 pool is the shipped pool (same backbone and adapter bytes).
        "incumbent_pool_is_shipped": same_as_shipped,
        "git_revision": revision,
        "machine": {"python": platform.python_version(), "platform": platform.platform(), "cpus": os.cpu_count(),
                    "loadavg_start": load_start, "loadavg_end": load_average()},
        "timing": {"wall_s": time.perf_counter() - t0, "rollouts_cpu_s": cpu},
        "episodes": {"columns": list(EPISODE_COLUMNS), "rows": [list(r) for r in rows]},
    }


def to_json(res: Mapping[str, Any]) -> str:
    """The result as JSON: readable, with the per-episode rows one compact array."""
    text = json.dumps({**res, "episodes": "__ROWS__"}, indent=1, default=float)
    return text.replace('"__ROWS__"', json.dumps(res["episodes"], separators=(",", ":")), 1) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m moira.benchmarks.metaworld_noise", description=__doc__.split("\n")[0])
    ap.add_argument("--grid", default=",".join(f"{v:g}" for v in GRID), help="comma-separated text-noise values")
    ap.add_argument("--pools-root", default="runs/pools", help="folder holding noise-s0-<value> pools")
    ap.add_argument("--episodes", type=int, default=SELECTION_PROFILE.episodes, help="start states per task and condition")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="docs/metaworld/noise-selection.json")
    ap.add_argument("--command", default="", help="the command line to record in the result")
    a = ap.parse_args(argv)
    values = [float(x) for x in a.grid.split(",") if x]
    prof = replace(SELECTION_PROFILE, episodes=a.episodes)
    res = run_selection({v: grid_pool(v, a.pools_root) for v in values}, prof, workers=a.workers)
    if a.command:
        res["command"] = a.command
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(to_json(res), encoding="utf-8")
    for lab, r in res["summary"].items():
        cells = ", ".join(f"{k} {100 * c['rate']:.1f}" for k, c in r["cells"].items())
        print(f"{lab}: {100 * r['score']:.1f}% ({r['successes']}/{r['episodes']}; {cells})")
    print(f"chosen text noise: {res['chosen']:g} (incumbent {res['incumbent']:g}) -> {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
