"""results.json → report.md (tables shaped like the paper's Tables 2, 4, 5 and 7, with paired tests) and PNG charts."""

from __future__ import annotations

import json
from pathlib import Path

from moira.benchmarks.metaworld_analysis import FAMILY_ORDER
from moira.benchmarks.plotting import pyplot, save_figure

COND_NAMES = {"original": "original", "perturbed": "perturbed", "held_out": "held-out",
              "held_out_perturbed": "held-out, rephrased"}


def _pct(r: dict | None, ci: bool = False) -> str:
    if not r or r.get("mean") is None:
        return "–"
    s = f"{100 * r['mean']:.1f} ± {100 * r['sd']:.1f}"
    if ci:
        lo, hi = r["ci95"]
        s += f" [{100 * lo:.0f}, {100 * hi:.0f}]"
    return s


def _p(p: float | None) -> str:
    if p is None:
        return "–"
    if p <= 0:  # a chi-square tail below the smallest double: not a p-value of exactly 0
        return "<1e-300*"
    return (f"{p:.3f}" if p >= 0.001 else f"{p:.1e}") + ("*" if p < 0.05 else "")


def _rephrasing_note(part: str) -> str:
    if part == "all":
        return ("Rephrased conditions: every hand-written rephrasing of each task (no dev / test split; "
                "results made before the split was applied).")
    other = "dev" if part == "test" else "test"
    return (f"Rephrased conditions: the **{part} half** of the hand-written rephrasings only (`moira.tasks.splits`: "
            f"one of each task's two); the {other} half is "
            + ("kept for tuning: the text noise was chosen on it (`docs/metaworld/noise-selection.json`)."
               if part == "test" else "the one reports use."))


def _methods(results: dict) -> list[str]:
    return list(results["config"]["methods"])


def render_markdown(results: dict) -> str:
    """The report as Markdown."""
    cfg, prof, t = results["config"], results["config"]["profile"], results["timing"]
    methods = _methods(results)
    succ = {(r["condition"], r["method"], r["family"]): r for r in results["success"]}
    comp = {(r["comparator"], r["condition"], r["method"], r["family"]): r for r in results["comparisons"]}
    fams = [f for f in FAMILY_ORDER if any(k[2] == f for k in succ)]
    seeds = cfg["seeds"]
    la, lb = results["machine"].get("loadavg_start", [0])[0], results["machine"].get("loadavg_end", [0])[0]
    lines = [
        f"# MoIRA on Meta-World — profile `{prof['name']}`", "",
        f"git `{results['git_revision'][:12]}` · training seeds {', '.join(seeds)} (pools {', '.join(f'`{p}`' for p in cfg['pools'])}) · "
        f"regime `{cfg['regime']}` · {prof['episodes']} start states per task, method and condition (evaluation seed "
        f"{prof['seed']}) · step cap {prof['max_steps']} (success within {prof['success_within']} also given) · "
        f"{results['episodes_simulated']} episodes simulated in {t['rollouts_s']:.0f} s wall over {cfg['workers']} worker "
        f"process(es) ({t.get('rollouts_cpu_s', 0):.0f} s CPU); total {t['total_s']:.0f} s; 1-min load average "
        f"{la:.1f} at the start, {lb:.1f} at the end, on {results['machine'].get('cpus')} cores.", "",
        *([f"Command: `{results['command']}`" + (f" · {results['note']}" if results.get("note") else ""), ""]
          if results.get("command") else []),
        f"Trained tasks evaluated (the same in every seed): "
        + "; ".join(f"{f}: {', '.join(ts)}" for f, ts in cfg["trained_tasks"].items()) + ".",
        "Held-out tasks (one fold per seed, retrained): "
        + "; ".join(f"{s}: {', '.join(ts)}" for s, ts in cfg["held_out"].items()) + ".", "",
        _rephrasing_note(prof.get("rephrasings", "all")), "",
        "Every figure is the mean ± sd over training seeds of the per-seed success rate (%); brackets: 95% "
        "percentile bootstrap over training seeds and tasks. Tests are paired (every method runs the same "
        "(seed, task, start state) episodes): exact McNemar on discordant pairs pooled over seeds, CMH "
        "stratified by (seed, task), Holm's correction across the four families (* p < 0.05).", "",
        "## Methods and their training budget", "",
        "| method | adapter steps | LoRA parameters | adapter samples per task | backbone samples per task | note |",
        "|---|---|---|---|---|---|",
    ]
    for m in methods:
        b = results["budget"].get(m, {})
        lines.append(f"| {m} | {b.get('adapter_steps', 0):.0f} | {b.get('lora_params', 0):,.0f} | "
                     f"{b.get('adapter_samples_per_task', 0):,.0f} | {b.get('backbone_samples_per_task', 0):,.0f} | {b.get('note', '')} |")
    lines += ["", "Samples per task: expected training draws from a task's demonstrations (steps × batch × the task's "
              "share of the adapter's frames), averaged over the evaluated trained tasks.", "",
              "## Routing (shape of Table 2): macro-F1 over the specialists, mean ± sd over seeds", "",
              "| router | closed loop | original | perturbed | held-out | held-out, rephrased | p50 latency (ms) |",
              "|---|---|---|---|---|---|---|"]
    import numpy as np

    for label, per in results["routing"].items():
        cells = []
        for c in COND_NAMES:
            v = [r[c]["macro_f1"] for r in per.values() if c in r]
            cells.append(f"{np.mean(v):.2f} ± {np.std(v, ddof=1) if len(v) > 1 else 0:.2f}" if v else "–")
        lat = np.median([r.get("latency_ms_p50", np.nan) for r in per.values()])
        lines.append(f"| {label} | {'yes' if f'moira/{label}' in methods else 'F1 only'} | {' | '.join(cells)} | {lat:.1f} |")
    lines += ["", "`-loo`: each instruction routed with its own task's example instructions hidden. Without that, "
              "`embedding/examples` and `embedding/all` route an original instruction by finding the same string among "
              "the examples (a lookup, F1 1.00), which is why they are not closed-loop rows here.", ""]

    def success_table(cond: str, title: str) -> None:
        nonlocal lines
        lines += [f"## {title}", "", "| family | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
        for f in fams:
            lines.append(f"| {f} | " + " | ".join(_pct(succ.get((cond, m, f))) for m in methods) + " |")
        lines.append("| **all** | " + " | ".join(_pct(succ.get((cond, m, "all")), ci=True) for m in methods) + " |")
        lines.append("")

    success_table("original", "Closed-loop success per family, trained tasks, original instructions (shape of Table 4)")
    comparators = list(dict.fromkeys(r["comparator"] for r in results["comparisons"]))
    for ref in comparators[:1]:
        lines += [f"### Paired tests against `{ref}` (trained tasks, original instructions)", "",
                  "Difference = method − comparator in points (mean ± sd over seeds [bootstrap 95%]); only A / only B: "
                  "discordant episode pairs; Holm: across the four families.", "",
                  "| method | family | difference (points) | only A / only B | McNemar p | Holm p | CMH p | CMH Holm p |",
                  "|---|---|---|---|---|---|---|---|"]
        for m in methods:
            for f in ["all", *fams]:
                r = comp.get((ref, "original", m, f))
                if not r:
                    continue
                lo, hi = r["ci95"]
                lines.append(f"| {m} | {f} | {100 * r['diff']:+.1f} ± {100 * r['diff_sd']:.1f} [{100 * lo:+.0f}, {100 * hi:+.0f}] | "
                             f"{r['a_only']} / {r['b_only']} | {_p(r['p_mcnemar'])} | {_p(r.get('p_holm'))} | "
                             f"{_p(r['p_cmh'])} | {_p(r.get('p_cmh_holm'))} |")
        lines.append("")
    if len(comparators) > 1:
        lines += ["### Against the other joint adapters (trained tasks, original instructions)", "",
                  "| method | " + " | ".join(f"vs `{ref}`: difference [95%] · McNemar p · families better / worse after Holm"
                                             for ref in comparators[1:]) + " |",
                  "|---|" + "---|" * (len(comparators) - 1)]
        for m in methods:
            cells = []
            for ref in comparators[1:]:
                r = comp.get((ref, "original", m, "all"))
                if not r:
                    cells.append("–")
                    continue
                fr = [comp[(ref, "original", m, f)] for f in fams if (ref, "original", m, f) in comp]
                up = [x["family"] for x in fr if x["diff"] > 0 and x.get("p_holm", 1) < 0.05]
                down = [x["family"] for x in fr if x["diff"] < 0 and x.get("p_holm", 1) < 0.05]
                lo, hi = r["ci95"]
                cells.append(f"{100 * r['diff']:+.1f} [{100 * lo:+.0f}, {100 * hi:+.0f}] · {_p(r['p_mcnemar'])} · "
                             f"{', '.join(up) or 'none'} / {', '.join(down) or 'none'}")
            if any(c != "–" for c in cells):
                lines.append(f"| {m} | " + " | ".join(cells) + " |")
        lines.append("")
    success_table("perturbed", "Closed-loop success per family, trained tasks, rephrased instructions")
    lines += ["## Held-out tasks (shape of Table 5)", "",
              "| condition | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for c in ("held_out", "held_out_perturbed"):
        lines.append(f"| {COND_NAMES[c]} | " + " | ".join(_pct(succ.get((c, m, "all")), ci=True) for m in methods) + " |")
    if comparators:
        ref = comparators[0]
        lines += ["", f"Paired against `{ref}` on held-out tasks (all held-out tasks of all seeds):", "",
                  "| method | condition | difference (points) | only A / only B | McNemar p | CMH p |", "|---|---|---|---|---|---|"]
        for m in methods:
            for c in ("held_out", "held_out_perturbed"):
                r = comp.get((ref, c, m, "all"))
                if r:
                    lo, hi = r["ci95"]
                    lines.append(f"| {m} | {COND_NAMES[c]} | {100 * r['diff']:+.1f} ± {100 * r['diff_sd']:.1f} [{100 * lo:+.0f}, {100 * hi:+.0f}] | "
                                 f"{r['a_only']} / {r['b_only']} | {_p(r['p_mcnemar'])} | {_p(r['p_cmh'])} |")
    lines += ["", "## Original vs rephrased instructions (shape of Table 7): the paired drop", "",
              "| method | tasks | original | rephrased | drop (points) | only original / only rephrased | McNemar p |",
              "|---|---|---|---|---|---|---|"]
    for r in results["drops"]:
        pc = "held_out_perturbed" if r["condition"] == "held_out" else "perturbed"
        lo, hi = r["ci95"]
        lines.append(f"| {r['method']} | {'held-out' if r['condition'] == 'held_out' else 'trained'} | "
                     f"{_pct(succ.get((r['condition'], r['method'], 'all')))} | {_pct(succ.get((pc, r['method'], 'all')))} | "
                     f"{100 * r['diff']:+.1f} [{100 * lo:+.0f}, {100 * hi:+.0f}] | {r['a_only']} / {r['b_only']} | {_p(r['p_mcnemar'])} |")
    lines += ["", f"## Success within {prof['success_within']} steps vs within {prof['max_steps']} (all tasks of each condition)", "",
              "| method | " + " | ".join(f"{COND_NAMES[c]} ≤{prof['success_within']} / ≤{prof['max_steps']}" for c in COND_NAMES) + " |",
              "|---|" + "---|" * len(COND_NAMES)]
    for m in methods:
        cells = []
        for c in COND_NAMES:
            r = succ.get((c, m, "all"))
            cells.append(f"{100 * r['within']['mean']:.1f} / {100 * r['mean']:.1f}" if r else "–")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    mse = results.get("mse") or {}
    if mse:
        off = results.get("offline") or {}
        summ = {(r["split"], r["method"]): r for r in mse["summary"]}
        mm = list(dict.fromkeys(r["method"] for r in mse["summary"]))
        lines += ["", f"## Open-loop action MSE (GR1 protocol, H={off.get('horizon')}; lower is better; mean ± sd over seeds)", "",
                  "| split | " + " | ".join(mm) + " |", "|---|" + "---|" * len(mm)]
        for split in ("trained", "held_out"):
            if any(k[0] == split for k in summ):
                cells = []
                for m in mm:
                    r = summ.get((split, m))
                    cells.append(f"{r['mean']:.4f} ± {r['sd']:.4f}" if r else "–")
                n = next((summ[(split, m)] for m in mm if (split, m) in summ), {})
                lines.append(f"| {split.replace('_', '-')} ({n.get('tasks', 0)} tasks, {n.get('episodes', 0)} episodes) | " + " | ".join(cells) + " |")
        if mse["paired"]:
            ref = mse["paired"][0]["comparator"]
            lines += ["", f"Paired against `{ref}` (per-episode MSE difference, Wilcoxon signed-rank; bootstrap over seeds and tasks):", "",
                      "| split | method | difference | Wilcoxon p |", "|---|---|---|---|"]
            for r in mse["paired"]:
                if r["comparator"] == ref:
                    lo, hi = r["ci95"]
                    lines.append(f"| {r['split'].replace('_', '-')} | {r['method']} | {r['diff']:+.4f} [{lo:+.4f}, {hi:+.4f}] | {_p(r['p_wilcoxon'])} |")
    un = results.get("uninformative_tasks") or {}
    lines += ["", "## Tasks every method solves, or none does (listed apart)", ""]
    for c, rows in un.items():
        zero = [r["task"] for r in rows if r["rate"] == 0.0]
        full = [r["task"] for r in rows if r["rate"] == 1.0]
        lines.append(f"- {COND_NAMES[c]}: 0% for every method and seed: {', '.join(zero) or 'none'}; "
                     f"100% for every method and seed: {', '.join(full) or 'none'}.")
    lines += ["", "## Findings", ""]
    for m, f in (results.get("findings") or {}).items():
        lines.append(f"- {f['text']}")
        for g in f.get("others", []):
            lines.append(f"  - {g['text']}")
    lines += ["", "Charts: `figure7_success.png` (success per family and condition, mean ± sd over seeds), `offline_mse.png`.", ""]
    return "\n".join(lines)


def plot_success(results: dict, path: Path) -> None:
    """Grouped bars (Figure 7 shape): success per family for each method, one panel per condition."""
    plt = pyplot()
    import numpy as np

    methods = _methods(results)
    succ = {(r["condition"], r["method"], r["family"]): r for r in results["success"]}
    conds = [c for c in COND_NAMES if any(k[0] == c for k in succ)]
    fig, axes = plt.subplots(1, len(conds), figsize=(4.6 * len(conds), 3.8), squeeze=False)
    for ax, c in zip(axes[0], conds, strict=True):
        cats = [f for f in (*FAMILY_ORDER, "all") if any(k[0] == c and k[2] == f for k in succ)]
        if c.startswith("held_out"):
            cats = ["all"]
        x = np.arange(len(cats))
        w = 0.8 / len(methods)
        for j, m in enumerate(methods):
            rs = [succ.get((c, m, f)) for f in cats]
            ax.bar(x + (j - (len(methods) - 1) / 2) * w, [100 * r["mean"] if r else 0 for r in rs], w,
                   yerr=[100 * r["sd"] if r else 0 for r in rs], capsize=2, label=m)
        ax.set_xticks(x, cats)
        ax.set_ylim(0, 105)
        ax.set_title(COND_NAMES[c])
        ax.set_ylabel("success (%)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(methods), 5), fontsize=8, frameon=False)
    fig.suptitle(f"MoIRA on Meta-World ({results['config']['profile']['name']}): success, mean ± sd over training seeds")
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    save_figure(fig, path, dpi=110)


def plot_offline(results: dict, path: Path) -> None:
    """Bars of open-loop MSE per split and method (mean ± sd over seeds)."""
    plt = pyplot()
    import numpy as np

    mse = results.get("mse") or {}
    if not mse:
        return
    summ = {(r["split"], r["method"]): r for r in mse["summary"]}
    mm = list(dict.fromkeys(r["method"] for r in mse["summary"]))
    cats = [s for s in ("trained", "held_out") if any(k[0] == s for k in summ)]
    fig, ax = plt.subplots(figsize=(7, 3.6))
    x = np.arange(len(cats))
    w = 0.8 / len(mm)
    for j, m in enumerate(mm):
        rs = [summ.get((c, m)) for c in cats]
        ax.bar(x + (j - (len(mm) - 1) / 2) * w, [r["mean"] if r else 0 for r in rs], w,
               yerr=[r["sd"] if r else 0 for r in rs], capsize=2, label=m)
    ax.set_xticks(x, [c.replace("_", "-") for c in cats])
    ax.set_ylabel("open-loop action MSE")
    ax.legend(fontsize=7)
    ax.set_title("Open-loop MSE (GR1 protocol), lower is better")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def write_report(results: dict, out: Path) -> None:
    """Write results.json, report.md and the PNG charts into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, default=float, separators=(",", ":")))
    (out / "report.md").write_text(render_markdown(results))
    plot_success(results, out / "figure7_success.png")
    plot_offline(results, out / "offline_mse.png")
