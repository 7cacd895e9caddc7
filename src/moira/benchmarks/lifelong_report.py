"""Statistics, ``report.md`` and charts of a `moira bench lifelong` run (``moira.benchmarks.lifelong``).

* FWT, NBT and AUC per method (``lifelong_metrics``, LIBERO's definitions), computed per Meta-World
  task with its family's best checkpoints (they average exactly to LIBERO's per-stage values), with a
  95% percentile bootstrap over training seeds and, within a seed, its (order, task) cells
  (``moira.benchmarks.stats.cluster_bootstrap_ci``); MoIRA minus each baseline the same way, paired;
* the final stage: every method ran the same (seed, order, task, start state) episodes, so MoIRA
  against each baseline is an exact McNemar test on the discordant pairs, Holm's correction over the
  baselines, with the success difference's seed-and-task interval;
* routing after every stage (macro-F1, abstention; originals and test-half rephrasings) and
  routing-induced forgetting; training compute per method, cumulative over the stages.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from moira.benchmarks.lifelong_metrics import from_checkpoints, libero_metrics, routing_forgetting
from moira.benchmarks.stats import cluster_bootstrap_ci, holm, mcnemar_exact_p

__all__ = ["analyse", "write_report"]

BASELINES = ("SeqL", "ER", "EWC", "MTL")
METRICS = ("FWT", "NBT", "AUC")


def _success(results: dict) -> dict[tuple, dict[tuple, list[float]]]:
    """(seed, order, method, stage, checkpoint) → {task: [successes in episode order]}, plus the
    (seed, order, task, episode) keys behind them, from the per-episode rows."""
    cols = results["episodes"]["columns"]
    ix = {c: k for k, c in enumerate(cols)}
    out: dict[tuple, dict] = {}
    for r in results["episodes"]["rows"]:
        key = (r[ix["seed"]], r[ix["order"]], r[ix["method"]], r[ix["stage"]], r[ix["checkpoint"]])
        out.setdefault(key, {}).setdefault(r[ix["task"]], {})[r[ix["episode"]]] = float(r[ix["success"]])
    return out


def _rows_of(succ: dict, u: dict, method: str, stage: int, ckpt: int) -> dict:
    """A method's episodes at (stage, checkpoint); stage 1 of a method that shares it reads the shared rows."""
    own = succ.get((u["seed"], u["order"], method, stage, ckpt))
    if own is None and stage == 0:
        own = succ.get((u["seed"], u["order"], "shared", 0, ckpt))
    if own is None:
        raise KeyError(f"no episodes of {method} at stage {stage}, checkpoint {ckpt} in unit {u['seed']}/{u['order']}")
    return own


def _per_task(succ: dict, u: dict, method: str, E: int) -> dict[str, dict]:
    """Task → LIBERO metrics of that task's rows, at its method's family-level best checkpoints."""
    fams, K = u["families"], len(u["families"])
    best = u["best"][method]
    out = {}
    for k, fam in enumerate(fams):
        for t in u["tasks"][fam]:
            full = np.full((K, K, E), np.nan)
            for s in range(K):
                if s == k:
                    for e in range(E):
                        full[s, k, e] = np.mean(list(_rows_of(succ, u, method, s, e)[t].values()))
                elif s > k:
                    full[s, k, best[s]] = np.mean(list(_rows_of(succ, u, method, s, best[s])[t].values()))
            # The other families' entries are 0: only stage k's terms of the result are this task's.
            rows = np.zeros((K, K, E))
            rows[:, k] = full[:, k]
            curves, after, _ = from_checkpoints(rows, best=best)
            m = libero_metrics(curves, after, best=best)["per_stage"][k]
            out[t] = {"stage": k, **m}
    return out


def analyse(results: dict) -> dict:
    """Everything the report states, computed from the per-episode rows and the units' records."""
    prof = results["config"]["profile"]
    E, n_boot = prof["train"]["checkpoints"], prof["bootstrap"]
    units = results["units"]
    succ = _success(results)
    methods = list(results["config"]["methods"])
    per_unit: dict[str, list[dict]] = {m: [] for m in methods}
    cells: dict[str, dict[str, dict]] = {m: {x: {} for x in METRICS} for m in methods}
    for u in units:
        for m in methods:
            K = len(u["families"])
            after = np.full((K, K), np.nan)
            for key, v in u["after"][m].items():
                t, k = map(int, key.split(","))
                after[t, k] = v
            lm = libero_metrics(u["curves"][m], after, best=u["best"][m])
            per_unit[m].append({"seed": u["seed"], "order": u["order"], **{x: lm[x] for x in METRICS},
                                "c_kk": lm["c_kk"], "best": lm["best"]})
            for t, tm in _per_task(succ, u, m, E).items():
                for x in METRICS:
                    cells[m][x][(u["seed"], (u["order"], t))] = [tm[x]]
    summary: dict[str, dict] = {}
    for m in methods:
        summary[m] = {}
        for x in METRICS:
            vals = cells[m][x]
            mean = float(np.mean([v[0] for v in vals.values()]))
            lo, hi = cluster_bootstrap_ci(vals, n_boot=n_boot)
            by_seed = {}
            for (s, _), v in vals.items():
                by_seed.setdefault(s, []).append(v[0])
            seed_means = [float(np.mean(v)) for v in by_seed.values()]
            summary[m][x] = {"mean": mean, "ci95": [lo, hi], "sd_over_seeds": float(np.std(seed_means, ddof=1))
                             if len(seed_means) > 1 else 0.0, "per_seed": seed_means}
    # The unit-level (per-stage LIBERO) values agree with the per-task means: a check of the pipeline.
    for m in methods:
        for x in METRICS:
            a = float(np.mean([p[x] for p in per_unit[m]]))
            if abs(a - summary[m][x]["mean"]) > 1e-9:
                raise RuntimeError(f"{m} {x}: per-stage {a} and per-task {summary[m][x]['mean']} disagree")
    diffs = {}
    for b in BASELINES + ("MoIRA-oracle",):
        if b not in methods:
            continue
        diffs[b] = {}
        for x in METRICS:
            d = {k: [cells["MoIRA"][x][k][0] - cells[b][x][k][0]] for k in cells["MoIRA"][x]}
            lo, hi = cluster_bootstrap_ci(d, n_boot=n_boot)
            diffs[b][x] = {"mean": float(np.mean([v[0] for v in d.values()])), "ci95": [lo, hi]}
    final = _final_stage(succ, units, methods, n_boot)
    routing = _routing(units)
    compute = _compute(units, methods)
    acceptance = _acceptance(summary, diffs, compute, routing)
    curves = {m: _mean_matrix(units, m) for m in methods}
    return {"lifelong": summary, "per_unit": per_unit, "differences": diffs, "final_stage": final,
            "routing_summary": routing, "compute": compute, "acceptance": acceptance, "success_matrix": curves,
            "success_matrices": {m: [_unit_matrix(u, m) for u in units] for m in methods}}


def _final_episodes(succ: dict, u: dict, m: str) -> dict[tuple, float]:
    """(seed, order, task, episode) → success after the last stage (each family at the last stage's best)."""
    K = len(u["families"])
    b = u["best"][m][K - 1]
    out = {}
    for task, eps in _rows_of(succ, u, m, K - 1, b).items():
        for ep, v in eps.items():
            out[(u["seed"], u["order"], task, ep)] = v
    return out


def _final_stage(succ: dict, units: list[dict], methods: list[str], n_boot: int) -> dict:
    rate = {}
    final = {m: {} for m in methods}
    for u in units:
        for m in methods:
            final[m].update(_final_episodes(succ, u, m))
    for m in methods:
        cells: dict[tuple, list[float]] = {}
        for (s, o, t, _e), v in sorted(final[m].items(), key=lambda kv: str(kv[0])):
            cells.setdefault((s, (o, t)), []).append(v)
        lo, hi = cluster_bootstrap_ci(cells, n_boot=n_boot)
        rate[m] = {"mean": float(np.mean(list(final[m].values()))), "ci95": [lo, hi], "n": len(final[m])}
    tests = []
    for b in BASELINES:
        if b not in methods:
            continue
        keys = sorted(set(final["MoIRA"]) & set(final[b]), key=str)
        if len(keys) != len(final["MoIRA"]):
            raise RuntimeError(f"MoIRA and {b} did not run the same final-stage episodes")
        only_a = sum(1 for k in keys if final["MoIRA"][k] > final[b][k])
        only_b = sum(1 for k in keys if final[b][k] > final["MoIRA"][k])
        cells: dict[tuple, list[float]] = {}
        for k in keys:
            cells.setdefault((k[0], (k[1], k[2])), []).append(final["MoIRA"][k] - final[b][k])
        lo, hi = cluster_bootstrap_ci(cells, n_boot=n_boot)
        tests.append({"baseline": b, "moira": rate["MoIRA"]["mean"], "other": rate[b]["mean"],
                      "difference": float(np.mean([final["MoIRA"][k] - final[b][k] for k in keys])), "ci95": [lo, hi],
                      "only_moira": only_a, "only_baseline": only_b, "n": len(keys),
                      "p_mcnemar": mcnemar_exact_p(only_a, only_b)})
    for t, p in zip(tests, holm([t["p_mcnemar"] for t in tests]), strict=True):
        t["p_holm"] = p
    return {"success": rate, "tests": tests}


def _routing(units: list[dict]) -> dict:
    from moira.benchmarks.routing_eval import metrics

    per_stage = []
    lost_cells: dict[tuple, list[float]] = {}
    rif = []
    for u in units:
        rows = u["routing"]
        K = len(u["families"])
        for s in range(K):
            mine = [r for r in rows if r["stage"] == s]
            labels = [f"ll_{f}" for f in u["families"][: s + 1]]
            entry = {"seed": u["seed"], "order": u["order"], "stage": s}
            for kind in ("original", "rephrased", "all"):
                sel = [r for r in mine if kind == "all" or r["kind"] == kind]
                y = [r["expert"] for r in sel]
                p = [r["predicted"] if r["predicted"] in labels else labels[0] for r in sel]
                with warnings.catch_warnings():  # stage 1 has one expert: sklearn warns about a single label
                    warnings.simplefilter("ignore", UserWarning)
                    f1, acc, _, _ = metrics(y, p, labels)
                entry[kind] = {"macro_f1": f1, "accuracy": acc, "abstained": float(np.mean([r["abstained"] for r in sel])),
                               "correct": float(np.mean([r["correct"] for r in sel])), "n": len(sel)}
            per_stage.append(entry)
        own = {}
        fin = {}
        for r in rows:
            k = u["families"].index(r["family"])
            if k == K - 1:
                continue
            key = (r["instruction"], r["task"])
            if r["stage"] == k:
                own[key] = r["correct"]
            if r["stage"] == K - 1:
                fin[key] = r["correct"]
        res = routing_forgetting({str(k): v for k, v in own.items()}, {str(k): v for k, v in fin.items()})
        rif.append({"seed": u["seed"], "order": u["order"], **{k: v for k, v in res.items() if k != "instructions_lost"},
                    "instructions_lost": res["instructions_lost"]})
        for (text, task), v in own.items():
            lost_cells.setdefault((u["seed"], (u["order"], task)), []).append(float(v and not fin[(text, task)]))
    n = sum(r["n"] for r in rif)
    lost = sum(r["lost"] for r in rif)
    lo, hi = cluster_bootstrap_ci(lost_cells) if lost_cells else (float("nan"), float("nan"))
    return {"per_stage": per_stage, "forgetting": {"rate": lost / n if n else 0.0, "lost": lost, "n": n,
                                                   "ci95": [lo, hi], "per_unit": rif}}


def _compute(units: list[dict], methods: list[str]) -> dict:
    out = {}
    for m in methods:
        per = []
        for u in units:
            st = u["compute"][m]
            per.append({"steps": sum(s["steps"] for s in st), "samples": sum(s["samples"] + s.get("fisher_samples", 0) for s in st),
                        "cpu_s": sum(s["cpu_s"] for s in st), "wall_s": sum(s["wall_s"] for s in st),
                        "cumulative_samples": list(np.cumsum([s["samples"] + s.get("fisher_samples", 0) for s in st])),
                        "stage_steps": [s["steps"] for s in st], "stage_cpu_s": [s["cpu_s"] for s in st],
                        "stage_wall_s": [s["wall_s"] for s in st]})
        out[m] = {k: float(np.mean([p[k] for p in per])) for k in ("steps", "samples", "cpu_s", "wall_s")}
        out[m]["cumulative_samples"] = [float(x) for x in np.mean([p["cumulative_samples"] for p in per], axis=0)]
        out[m]["stage_steps"] = [float(x) for x in np.mean([p["stage_steps"] for p in per], axis=0)]
        out[m]["stage_cpu_s"] = [float(x) for x in np.mean([p["stage_cpu_s"] for p in per], axis=0)]
        out[m]["stage_wall_s"] = [float(x) for x in np.mean([p["stage_wall_s"] for p in per], axis=0)]
        out[m]["per_unit"] = per
    if "MoIRA" in out and "MTL" in out:
        r_s = [a["samples"] / b["samples"] for a, b in zip(out["MoIRA"]["per_unit"], out["MTL"]["per_unit"], strict=True)]
        r_c = [a["cpu_s"] / b["cpu_s"] for a, b in zip(out["MoIRA"]["per_unit"], out["MTL"]["per_unit"], strict=True)]
        out["moira_over_mtl"] = {"samples": float(np.mean(r_s)), "cpu_s": float(np.mean(r_c)),
                                 "cpu_s_range": [float(min(r_c)), float(max(r_c))]}
    return out


def _acceptance(summary: dict, diffs: dict, compute: dict, routing: dict) -> dict:
    nbt = summary["MoIRA"]["NBT"]
    auc_er, auc_mtl = diffs.get("ER", {}).get("AUC"), diffs.get("MTL", {}).get("AUC")
    # 1e-9: the figures are means of at most a few thousand values in [0, 1] (float64 error ~1e-13);
    # without it a difference of -1.7e-17 between equal AUCs would read as "missed".
    out = {"NBT<=0.02": {"value": nbt["mean"], "ci95": nbt["ci95"], "met": nbt["mean"] <= 0.02 + 1e-9}}
    if auc_er:
        out["AUC>=ER"] = {"difference": auc_er["mean"], "ci95": auc_er["ci95"], "met": auc_er["mean"] >= -1e-9}
    if auc_mtl:
        out["AUC within 0.05 of MTL"] = {"difference": auc_mtl["mean"], "ci95": auc_mtl["ci95"],
                                         "met": auc_mtl["mean"] >= -0.05 - 1e-9}
    if "moira_over_mtl" in compute:
        r = compute["moira_over_mtl"]
        out["compute<=1/2 MTL"] = {"samples_ratio": r["samples"], "cpu_ratio": r["cpu_s"], "met": r["samples"] <= 0.5}
    f = routing["forgetting"]
    out["routing forgetting<=2%"] = {"rate": f["rate"], "ci95": f["ci95"], "met": f["rate"] <= 0.02}
    return out


def _unit_matrix(u: dict, m: str) -> dict:
    """One unit's LIBERO success matrix for method ``m``: ``c[i][j] = c(i, j)`` (the stage's own family at
    its best checkpoint, earlier ones scored there; None above the diagonal), with the learning curves
    ``c(i, i, e)`` and the best checkpoints ``e*_i`` it was read at."""
    K = len(u["families"])
    c: list[list[float | None]] = [[None] * K for _ in range(K)]
    for i in range(K):
        c[i][i] = float(u["curves"][m][i][u["best"][m][i]])
    for key, v in u["after"][m].items():
        t, k = map(int, key.split(","))
        c[t][k] = float(v)
    return {"seed": u["seed"], "order": u["order"], "families": list(u["families"]), "c": c,
            "curves": [[float(x) for x in row] for row in u["curves"][m]], "best": [int(b) for b in u["best"][m]]}


def _mean_matrix(units: list[dict], m: str) -> list[list[float | None]]:
    """(K, K) success after stage i on the j-th arriving family, mean over units (None above the diagonal)."""
    K = len(units[0]["families"])
    acc = np.zeros((K, K))
    for u in units:
        for i in range(K):
            acc[i, i] += u["curves"][m][i][u["best"][m][i]]
        for key, v in u["after"][m].items():
            t, k = map(int, key.split(","))
            acc[t, k] += v
    acc /= len(units)
    return [[float(acc[i, j]) if j <= i else None for j in range(K)] for i in range(K)]


# -- report ---------------------------------------------------------------------------------------
def _ci(d: dict, pct: bool = False) -> str:
    f = (lambda x: f"{100 * x:.1f}") if pct else (lambda x: f"{x:.3f}")
    return f"{f(d['mean'])} [{f(d['ci95'][0])}, {f(d['ci95'][1])}]"


def write_report(results: dict, out: Path) -> None:
    """``results.json``, ``report.md``, ``success_matrix.png`` and ``nbt_compute.png`` in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, default=_json))
    _plot_matrices(results, out / "success_matrix.png")
    _plot_nbt_compute(results, out / "nbt_compute.png")
    (out / "report.md").write_text(render(results))


def _json(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


def render(r: dict) -> str:
    prof = r["config"]["profile"]
    tr = prof["train"]
    t = r.get("timing", {})
    cpu = t.get("cpu_s", {})
    L = [f"# Lifelong skills on Meta-World — profile `{prof['name']}`", ""]
    L.append(f"git `{r['git_revision'][:12]}` · seeds {list(prof['seeds'])} · orders "
             + " and ".join(" → ".join(o) for o in prof["orders"])
             + f" · {prof['tasks_per_family']} tasks per family, {prof['episodes']} start states per task and "
               f"checkpoint (evaluation seed {prof['eval_seed']}), step cap {prof['max_steps']} · "
               f"{tr['checkpoints']} checkpoints per stage (e = 0 the zero-shot one) · {tr['steps']} adapter steps per "
               f"stage (MTL: stage × {tr['steps']}), batch {tr['batch_size']}, LoRA rank {tr['lora_rank']} · "
               f"ER memory {tr['er_memories']} samples per earlier family, replay batch = current batch · "
               f"EWC λ {tr['ewc_lambda']:g}, γ {tr['ewc_gamma']} · calibration α {prof['alpha']}")
    if t:
        L.append("")
        L.append(f"Wall time {t.get('total_s', 0):.0f} s (recording {t.get('record_s', 0):.0f} s, units "
                 f"{t.get('units_s', 0):.0f} s over {r['config']['workers']} worker process(es)); CPU time "
                 f"{cpu.get('total', 0):.0f} s; 1-min load average {r['machine']['loadavg_start'][0]:.1f} at the start, "
                 f"{r['machine'].get('loadavg_end', [0])[0]:.1f} at the end, on {r['machine']['cpus']} cores.")
    if r.get("command"):
        L += ["", f"Command: `{r['command']}`"]
    L += ["", f"Backbone: {r['config']['backbone']}. Stage tasks: "
          + "; ".join(f"{f}: {', '.join(ts)}" for f, ts in r["config"]["tasks"].items()) + ".", ""]
    L += ["## Design", "",
          "- **Stages**: one skill family per stage, in two orders; every method trains LoRA adapters of the same rank "
          "on the same frozen backbone with the shipped recipe (AdamW, cosine schedule, text noise) and the same steps "
          "per stage; stage 1 is one shared training (a fresh adapter on one family is the same for every method).",
          "- **SeqL** continues one adapter; **ER** also draws a replay batch the size of the current one from a memory "
          f"of {tr['er_memories']} samples per earlier family (LIBERO's n_memories); **EWC** adds online EWC on the "
          f"adapter, λ {tr['ewc_lambda']:g}, γ {tr['ewc_gamma']} (λ chosen offline on training seed 0: "
          "`docs/lifelong/ewc-lambda.json`); **MTL** trains a fresh adapter on the union of the families so far with "
          f"stage × {tr['steps']} steps; **MoIRA** trains a fresh adapter per stage and adds it with "
          "`moira.experts.editing.add_expert` (its family's hand-written descriptions, its tasks' instructions as "
          f"examples, abstention recalibrated at α {prof['alpha']}); old adapters are never touched.",
          f"- **Checkpoints**: {tr['checkpoints']} per stage, the first before any update (LIBERO: 11). A method "
          "continues from, and earlier families are scored at, the stage's first best checkpoint. MoIRA's is chosen on "
          "the new adapter's own curve (the oracle row), the adapter its pool receives; its routed row is scored there.",
          "- **Rollouts** go through the episode engine (`ClosedLoop`); each distinct (task, instruction, weights, start "
          "state) is simulated once, so a family routed to its untouched expert reuses its rollout: MoIRA forgets only "
          "where routing changes. An abstained episode runs the bare backbone (the engine's fallback).",
          "- **NBT** as LIBERO's code computes it: the last stage contributes 0 and the sum is divided by K "
          "(multiply by K/(K-1) for the mean over the stages that have a later one).", ""]
    L += ["## FWT, NBT and AUC (LIBERO's definitions)", "",
          "Mean over units (seed × order) and tasks; brackets: 95% bootstrap over training seeds and, within a seed, "
          "its (order, task) cells. Higher is better for FWT and AUC, lower for NBT.", "",
          "| method | FWT | NBT | AUC | final-stage success % |", "|---|---|---|---|---|"]
    fs = r["final_stage"]["success"]
    for m, s in r["lifelong"].items():
        L.append(f"| {m} | {_ci(s['FWT'])} | {_ci(s['NBT'])} | {_ci(s['AUC'])} | {_ci(fs[m], pct=True)} |")
    L += ["", "MoIRA minus each method (paired: same units and tasks):", "", "| vs | ΔFWT | ΔNBT | ΔAUC |", "|---|---|---|---|"]
    for b, d in r["differences"].items():
        L.append(f"| {b} | {_ci(d['FWT'])} | {_ci(d['NBT'])} | {_ci(d['AUC'])} |")
    L += ["", "## Final stage: paired tests (same seed, order, task and start state)", "",
          "| MoIRA vs | MoIRA % | other % | difference (points) | only MoIRA / only other | McNemar p | Holm p |",
          "|---|---|---|---|---|---|---|"]
    for x in r["final_stage"]["tests"]:
        L.append(f"| {x['baseline']} | {100 * x['moira']:.1f} | {100 * x['other']:.1f} | {100 * x['difference']:+.1f} "
                 f"[{100 * x['ci95'][0]:+.1f}, {100 * x['ci95'][1]:+.1f}] | {x['only_moira']} / {x['only_baseline']} | "
                 f"{x['p_mcnemar']:.2g} | {x['p_holm']:.2g} |")
    rs = r["routing_summary"]
    L += ["", "## Routing over the growing pool (its default router, recalibrated each stage)", "",
          "Macro-F1 (of the router's top pick) / abstention after each stage, on every family so far (mean over units):", "",
          "| stage | originals F1 | originals abstained | rephrasings (test half) F1 | rephrasings abstained |",
          "|---|---|---|---|---|"]
    K = len(r["units"][0]["families"])
    for s in range(K):
        ps = [p for p in rs["per_stage"] if p["stage"] == s]
        L.append(f"| {s + 1} | {np.mean([p['original']['macro_f1'] for p in ps]):.3f} | "
                 f"{100 * np.mean([p['original']['abstained'] for p in ps]):.1f}% | "
                 f"{np.mean([p['rephrased']['macro_f1'] for p in ps]):.3f} | "
                 f"{100 * np.mean([p['rephrased']['abstained'] for p in ps]):.1f}% |")
    f = rs["forgetting"]
    L += ["", f"Routing-induced forgetting (old-family instructions routed to their expert at their own stage but "
          f"elsewhere or abstained after the last one): **{f['lost']} of {f['n']} = {100 * f['rate']:.1f}%** "
          f"[{100 * f['ci95'][0]:.1f}, {100 * f['ci95'][1]:.1f}]."]
    lost = sorted({x for p in f["per_unit"] for x in p["instructions_lost"]})
    if lost:
        L.append("Lost: " + "; ".join(lost[:12]) + (" …" if len(lost) > 12 else ""))
    c = r["compute"]
    L += ["", "## Training compute, cumulative over the stages (mean per unit)", "",
          "| method | steps | samples | CPU s | wall s | per stage (steps) | per stage (CPU s) | per stage (wall s) |",
          "|---|---|---|---|---|---|---|---|"]
    for m in r["lifelong"]:
        if m in c:
            L.append(f"| {m} | {c[m]['steps']:.0f} | {c[m]['samples']:.0f} | {c[m]['cpu_s']:.0f} | {c[m]['wall_s']:.0f} | "
                     f"{', '.join(f'{x:.0f}' for x in c[m]['stage_steps'])} | "
                     f"{', '.join(f'{x:.0f}' for x in c[m]['stage_cpu_s'])} | "
                     f"{', '.join(f'{x:.0f}' for x in c[m].get('stage_wall_s', []))} |")
    L += ["", "Stage 1 is one training shared by every method (counted for each). The backbone's pretraining on "
          "the first family (the same for every method) is not counted."]
    if "moira_over_mtl" in c:
        L.append("")
        L.append(f"MoIRA / MTL: {c['moira_over_mtl']['samples']:.2f} of the samples, {c['moira_over_mtl']['cpu_s']:.2f} "
                 f"of the CPU time. MoIRA's add_expert (copy, check, recalibrate, write) took "
                 f"{np.mean([s for u in r['units'] for s in u['add_expert_s']]):.1f} s per stage on average.")
    L += ["", "## Acceptance targets (MoIRA, this profile)", "", "| target | measured | met |", "|---|---|---|"]
    for k, v in r["acceptance"].items():
        shown = ", ".join(f"{a} {b:.3f}" if isinstance(b, float) else f"{a} [{b[0]:.3f}, {b[1]:.3f}]"
                          for a, b in v.items() if a != "met")
        L.append(f"| {k} | {shown} | {'yes' if v['met'] else 'no'} |")
    L += ["", "## Charts", "",
          "Success after each stage on each family in arrival order, mean over units, per method (as LIBERO draws it):",
          "", "![success matrices](success_matrix.png)", "",
          "NBT with its interval, and cumulative training samples per method:", "", "![NBT and compute](nbt_compute.png)",
          ""]
    return "\n".join(L)


def _plot_matrices(r: dict, path: Path) -> None:
    from moira.benchmarks.plotting import pyplot, save_figure

    plt = pyplot()
    ms = list(r["success_matrix"])
    fig, axes = plt.subplots(1, len(ms), figsize=(3.0 * len(ms), 3.2))
    for ax, m in zip(np.atleast_1d(axes), ms, strict=True):
        mat = np.array([[np.nan if v is None else v for v in row] for row in r["success_matrix"][m]], dtype=float)
        ax.imshow(mat, vmin=0, vmax=1, cmap="viridis")
        K = len(mat)
        for i in range(K):
            for j in range(i + 1):
                ax.text(j, i, f"{100 * mat[i, j]:.0f}", ha="center", va="center", color="w" if mat[i, j] < 0.6 else "k",
                        fontsize=8)
        ax.set_title(m, fontsize=10)
        ax.set_xticks(range(K), [f"T{j + 1}" for j in range(K)])
        ax.set_yticks(range(K), [f"after {i + 1}" for i in range(K)])
    fig.suptitle("success % on the j-th arriving family after stage i (mean over seeds and orders)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def _plot_nbt_compute(r: dict, path: Path) -> None:
    from moira.benchmarks.plotting import pyplot, save_figure

    plt = pyplot()
    ms = list(r["lifelong"])
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    nbt = [r["lifelong"][m]["NBT"] for m in ms]
    a.bar(ms, [x["mean"] for x in nbt], yerr=[[x["mean"] - x["ci95"][0] for x in nbt], [x["ci95"][1] - x["mean"] for x in nbt]],
          capsize=3, color="tab:red")
    a.axhline(0.02, ls="--", color="k", lw=0.8)
    a.set_ylabel("NBT (lower is better)")
    a.set_title("negative backward transfer, 95% CI", fontsize=10)
    a.tick_params(axis="x", rotation=30)
    for m in ms:
        if m in r["compute"]:
            cs = r["compute"][m]["cumulative_samples"]
            b.plot(range(1, len(cs) + 1), np.asarray(cs) / 1e6, marker="o", label=m)
    b.set_xlabel("stage")
    b.set_ylabel("cumulative training samples (M)")
    b.set_title("training compute over the stages", fontsize=10)
    b.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
