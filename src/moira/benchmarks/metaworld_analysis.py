"""Statistics of a Meta-World benchmark run: per-episode outcomes → summaries and paired tests.

Every method runs the same (training seed, task, start state) episodes, so comparisons are paired:

* success: exact McNemar on the discordant pairs pooled over seeds and tasks, and a
  Cochran-Mantel-Haenszel test stratified by (seed, task); Holm's correction across the four
  families for each comparison (the "better on at least one family" claim);
* intervals: percentile bootstrap over training seeds and tasks (``cluster_bootstrap_ci``), never
  over episodes; every rate also as mean ± sd over training seeds;
* original vs perturbed instruction: the same start states, so the drop is paired too;
* open-loop MSE: Wilcoxon signed-rank on per-episode pairs, trained and held-out tasks apart.

Usage::

    stats = analyse(results)   # results as run_bench builds them (episodes, offline, config)
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from moira.benchmarks.stats import cluster_bootstrap_ci, cmh_p, holm, mcnemar_exact_p, paired_signed_rank_p

FAMILY_ORDER = ("articulate", "press", "grasp", "push")
# Comparators of the paired tests, in order of preference: the headline one is the first present.
COMPARATORS = ("joint-compute", "joint-params", "joint")


def _mean_sd(xs: Iterable[float]) -> tuple[float, float]:
    v = np.asarray(list(xs), dtype=np.float64)
    if len(v) == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


class Outcomes:
    """Per-episode outcomes indexed by (condition, method) → {(seed, task, episode): (success, steps)}."""

    def __init__(self, results: dict):
        cols = results["episodes"]["columns"]
        ix = {c: k for k, c in enumerate(cols)}
        self.by: dict[tuple[str, str], dict[tuple, tuple[bool, int]]] = {}
        self.family: dict[str, str] = {}
        for r in results["episodes"]["rows"]:
            key = (r[ix["seed"]], r[ix["task"]], r[ix["episode"]])
            self.by.setdefault((r[ix["condition"]], r[ix["method"]]), {})[key] = (bool(r[ix["success"]]), int(r[ix["steps"]]))
            self.family[r[ix["task"]]] = r[ix["family"]]
        self.seeds = list(dict.fromkeys(r[ix["seed"]] for r in results["episodes"]["rows"]))

    def get(self, cond: str, method: str, family: str | None = None, within: int | None = None) -> dict[tuple, float]:
        d = self.by.get((cond, method), {})
        return {k: float(s and (within is None or n <= within)) for k, (s, n) in d.items()
                if family is None or self.family[k[1]] == family}


def _cells(values: dict[tuple, float]) -> dict[tuple, list[float]]:
    cells: dict[tuple, list[float]] = {}
    for (seed, task, _ep), v in sorted(values.items(), key=lambda kv: (str(kv[0][0]), kv[0][1], kv[0][2])):
        cells.setdefault((seed, task), []).append(v)
    return cells


def _per_seed(values: dict[tuple, float]) -> dict[Any, float]:
    """Seed → mean over its tasks of the task means."""
    by: dict[Any, list[float]] = {}
    for (seed, _t), v in _cells(values).items():
        by.setdefault(seed, []).append(float(np.mean(v)))
    return {s: float(np.mean(v)) for s, v in by.items()}


def summarise(values: dict[tuple, float], n_boot: int) -> dict:
    """Rate (or mean) as mean ± sd over seeds, with the seed-and-task bootstrap interval."""
    if not values:
        return {}
    seeds = _per_seed(values)
    m, sd = _mean_sd(seeds.values())
    lo, hi = cluster_bootstrap_ci(_cells(values), n_boot=n_boot)
    return {"mean": m, "sd": sd, "per_seed": seeds, "ci95": [lo, hi], "episodes": len(values),
            "tasks": len({k[1] for k in values})}


def paired(a: dict[tuple, float], b: dict[tuple, float], n_boot: int) -> dict:
    """A vs B on their common episodes: difference (mean ± sd over seeds, bootstrap CI), McNemar, CMH."""
    keys = sorted(set(a) & set(b), key=lambda k: (str(k[0]), k[1], k[2]))
    if not keys:
        return {}
    diff = {k: a[k] - b[k] for k in keys}
    bb = sum(1 for k in keys if a[k] > b[k])
    cc = sum(1 for k in keys if a[k] < b[k])
    strata: dict[tuple, list[float]] = {}
    for k in keys:
        t = strata.setdefault((k[0], k[1]), [0.0, 0.0, 0.0])
        t[0] += a[k]
        t[1] += b[k]
        t[2] += 1
    tables = [[[sa, n - sa], [sb, n - sb]] for sa, sb, n in strata.values()]
    s = summarise(diff, n_boot)
    return {"diff": s["mean"], "diff_sd": s["sd"], "diff_per_seed": s["per_seed"], "ci95": s["ci95"], "pairs": len(keys),
            "a_only": bb, "b_only": cc, "p_mcnemar": mcnemar_exact_p(bb, cc), "p_cmh": cmh_p(tables)}


def analyse(results: dict) -> dict:
    """Summaries, paired comparisons, perturbation drops, MSE and lists of uninformative tasks."""
    prof = results["config"]["profile"]
    n_boot = int(prof.get("bootstrap", 2000))
    within = int(prof.get("success_within", 150))
    o = Outcomes(results)
    methods = list(results["config"]["methods"])
    conds = [c for c in ("original", "perturbed", "held_out", "held_out_perturbed") if any((c, m) in o.by for m in methods)]
    fams = [f for f in FAMILY_ORDER if f in set(o.family.values())] + sorted(set(o.family.values()) - set(FAMILY_ORDER))

    success: list[dict] = []
    for c in conds:
        for m in methods:
            if (c, m) not in o.by:
                continue
            for f in [None, *fams]:
                v = o.get(c, m, f)
                if not v:
                    continue
                s = summarise(v, n_boot)
                w = summarise(o.get(c, m, f, within=within), n_boot)
                success.append({"condition": c, "method": m, "family": f or "all", **s,
                                "within": {"mean": w["mean"], "sd": w["sd"], "ci95": w["ci95"]}})

    comparators = [x for x in COMPARATORS if x in methods]
    comparisons: list[dict] = []
    for ref in comparators:
        for c in conds:
            for m in methods:
                if m == ref or m == "backbone" or (c, m) not in o.by:
                    continue
                fam_rows = []
                for f in [None, *fams]:
                    r = paired(o.get(c, m, f), o.get(c, ref, f), n_boot)
                    if r:
                        fam_rows.append({"comparator": ref, "condition": c, "method": m, "family": f or "all", **r})
                fam_only = [r for r in fam_rows if r["family"] != "all"]
                for r, ph in zip(fam_only, holm([r["p_mcnemar"] for r in fam_only]), strict=True):
                    r["p_holm"] = ph
                for r, ph in zip(fam_only, holm([r["p_cmh"] for r in fam_only]), strict=True):
                    r["p_cmh_holm"] = ph
                comparisons.extend(fam_rows)

    drops: list[dict] = []
    for base, pert in (("original", "perturbed"), ("held_out", "held_out_perturbed")):
        for m in methods:
            if (base, m) in o.by and (pert, m) in o.by:
                r = paired(o.get(base, m), o.get(pert, m), n_boot)
                drops.append({"condition": base, "method": m, **r})

    flat: dict[str, list[dict]] = {}
    for c in ("original", "held_out"):
        rates: dict[str, list[float]] = {}
        for m in methods:
            for (seed, task), v in _cells(o.get(c, m)).items():
                rates.setdefault(task, []).append(float(np.mean(v)))
        flat[c] = [{"task": t, "rate": v[0]} for t, v in sorted(rates.items()) if all(x == v[0] for x in v) and v[0] in (0.0, 1.0)]

    out = {"success": success, "comparisons": comparisons, "drops": drops, "uninformative_tasks": flat,
           "mse": analyse_mse(results.get("offline") or {}, comparators, n_boot)}
    out["findings"] = findings(out, methods, comparators)
    return out


def analyse_mse(off: dict, comparators: list[str], n_boot: int) -> dict:
    """Open-loop MSE: mean ± sd over seeds per split and method, paired Wilcoxon against each comparator."""
    if not off or not off.get("rows"):
        return {}
    vals: dict[tuple[str, str], dict[tuple, float]] = {}
    for seed, split, m, task, k, mse in off["rows"]:
        vals.setdefault((split, m), {})[(seed, task, k)] = float(mse)
    out: dict[str, Any] = {"summary": [], "paired": []}
    methods = list(dict.fromkeys(k[1] for k in vals))
    for split in ("trained", "held_out"):
        for m in methods:
            if (split, m) in vals:
                out["summary"].append({"split": split, "method": m, **summarise(vals[(split, m)], n_boot)})
        for ref in comparators:
            for m in methods:
                if m == ref or (split, m) not in vals or (split, ref) not in vals:
                    continue
                a, b = vals[(split, m)], vals[(split, ref)]
                keys = sorted(set(a) & set(b), key=lambda x: (str(x[0]), x[1], x[2]))
                s = summarise({k: a[k] - b[k] for k in keys}, n_boot)
                out["paired"].append({"split": split, "method": m, "comparator": ref, "diff": s["mean"], "diff_sd": s["sd"],
                                      "ci95": s["ci95"], "pairs": len(keys),
                                      "p_wilcoxon": paired_signed_rank_p([a[k] for k in keys], [b[k] for k in keys])})
    return out


def findings(stats: dict, methods: list[str], comparators: list[str]) -> dict:
    """Per routed method and the oracle: the comparison against the first comparator, in words (the
    other comparators under ``others``)."""
    if not comparators:
        return {}
    comp = {(r["comparator"], r["condition"], r["method"], r["family"]): r for r in stats["comparisons"]}
    out: dict[str, dict] = {}
    for m in methods:
        if not (m == "oracle" or m.startswith("moira/")):
            continue
        for ref in comparators:
            f = _finding(comp, m, ref)
            if f is None:
                continue
            if m not in out:
                out[m] = {**f, "others": []}
            else:
                out[m]["others"].append(f)
    return out


def _finding(comp: dict, m: str, ref: str) -> dict | None:
    """Method ``m`` against ``ref`` on trained tasks (original instructions), in numbers and words."""
    allr = comp.get((ref, "original", m, "all"))
    if not allr:
        return None
    fam = [r for (c, cond, mm, f), r in comp.items() if c == ref and cond == "original" and mm == m and f != "all"]
    better = [r["family"] for r in fam if r["diff"] > 0 and r.get("p_holm", 1) < 0.05]
    worse = [r["family"] for r in fam if r["diff"] < 0 and r.get("p_holm", 1) < 0.05]
    lo, hi = allr["ci95"]
    # Pooled McNemar treats the episodes of a task as independent draws; the seed-and-task bootstrap
    # does not. A verdict needs both: a pooled p < 0.05 whose interval covers 0 is task-to-task or
    # seed-to-seed variation, not a difference that would carry to other tasks or seeds.
    p_sig = allr["p_mcnemar"] < 0.05
    ci_sig = lo > 0 or hi < 0
    if p_sig and ci_sig:
        verdict = f"{'better than' if allr['diff'] > 0 else 'worse than'} {ref}"
    elif p_sig:
        verdict = (f"not distinguishable from {ref} over seeds and tasks (pooled McNemar p < 0.05, "
                   f"but the seed-and-task interval covers 0)")
    else:
        verdict = f"not distinguishable from {ref}"
    return {"comparator": ref, "diff_points": 100 * allr["diff"], "ci95_points": [100 * lo, 100 * hi],
            "p_mcnemar": allr["p_mcnemar"], "p_cmh": allr["p_cmh"], "significant": p_sig and ci_sig,
            "families_better_holm": better, "families_worse_holm": worse,
            "text": f"{m} vs {ref} on trained tasks: {100 * allr['diff']:+.1f} points "
                    f"[{100 * lo:+.1f}, {100 * hi:+.1f}], exact McNemar p={allr['p_mcnemar']:.3g}: {verdict}; "
                    f"better after Holm on {better or 'no family'}" + (f", worse on {worse}" if worse else "") + "."}
