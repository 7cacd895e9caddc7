"""results.json → report.md (tables shaped like the paper's Tables 2, 4, 5 and 7) and PNG charts."""

from __future__ import annotations

import json
from pathlib import Path

FAMILY_ORDER = ("articulate", "press", "grasp", "push")


def _pct(r: dict | None) -> str:
    if not r:
        return "–"
    lo, hi = r["ci95"]
    return f"{100 * r['success_rate']:.1f} [{100 * lo:.0f}, {100 * hi:.0f}]"


def _p(r: dict | None) -> str:
    if not r or r.get("p_vs_joint") is None:
        return ""
    p = r["p_vs_joint"]
    return f" (p={p:.3f}{'*' if p < 0.05 else ''})"


def _methods(results: dict) -> list[str]:
    return list(results["config"]["methods"])


def render_markdown(results: dict) -> str:
    """The report as Markdown."""
    prof = results["config"]["profile"]
    methods = _methods(results)
    fam = {(r["condition"], r["method"], r["family"]): r for r in results["families"]}
    overall = {(r["condition"], r["method"]): r for r in results["overall"]}
    fams = [f for f in FAMILY_ORDER if any(k[2] == f for k in fam)] + sorted({k[2] for k in fam} - set(FAMILY_ORDER))
    lines = [
        f"# MoIRA on Meta-World — profile `{prof['name']}`", "",
        f"git `{results['git_revision'][:12]}` · pool `{results['config']['pool']}` ({results['config']['pool_fingerprint']}) · "
        f"regime `{results['config']['regime']}` · {prof['episodes']} episodes per task, method and condition · "
        f"step cap {prof['max_steps']} · re-plan every {prof['replan_every']} step(s) · eval seed {prof['seed']} · "
        f"{results['episodes_simulated']} episodes simulated in {results['timing']['rollouts_s']:.0f} s "
        f"(total {results['timing']['total_s']:.0f} s).", "",
        "Success rates in %, Wilson 95% interval in brackets; p: Fisher's exact test against the joint generalist "
        "(* p < 0.05).", "",
        "## Routing (shape of Table 2): macro-F1 over the specialists", "",
        "| router | original | perturbed | held-out | p50 latency (ms) |", "|---|---|---|---|---|",
    ]
    for label, r in results["routing"].items():
        cells = [f"{r[c]['macro_f1']:.2f}" if c in r else "–" for c in ("original", "perturbed", "held_out")]
        lines.append(f"| {label} | {' | '.join(cells)} | {r.get('latency_ms_p50', float('nan')):.1f} |")
    lines += ["", "## Closed-loop success per family, trained tasks (shape of Table 4)", "",
              "| family | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for f in fams:
        lines.append(f"| {f} | " + " | ".join(_pct(fam.get(("original", m, f))) + _p(fam.get(("original", m, f))) for m in methods) + " |")
    lines.append("| **all** | " + " | ".join(_pct(overall.get(("original", m))) + _p(overall.get(("original", m))) for m in methods) + " |")
    lines += ["", "## Held-out tasks (shape of Table 5): success, and open-loop MSE", "",
              "| task | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    rows = {(r["condition"], r["method"], r["task"]): r for r in results["rows"]}
    held = sorted({r["task"] for r in results["rows"] if r["condition"] == "held_out"})
    for t in held:
        lines.append(f"| {t} | " + " | ".join(_pct(rows.get(("held_out", m, t))) for m in methods) + " |")
    lines.append("| **all held-out** | " + " | ".join(_pct(overall.get(("held_out", m))) + _p(overall.get(("held_out", m))) for m in methods) + " |")
    off = results.get("offline") or {}
    if off:
        om = list(off["episode_mse"])
        orow = {(r["task"], r["method"]): r for r in off["rows"]}
        lines += ["", f"Open-loop action MSE on held-out tasks (GR1 protocol, H={off['horizon']}; lower is better; p: Welch vs joint):", "",
                  "| task | " + " | ".join(om) + " |", "|---|" + "---|" * len(om)]
        for t in held:
            if any((t, m) in orow for m in om):
                lines.append(f"| {t} | " + " | ".join(
                    f"{orow[(t, m)]['mse']:.4f}" + (f" (p={orow[(t, m)]['p_vs_baseline']:.3f})" if orow[(t, m)]['p_vs_baseline'] is not None else "")
                    if (t, m) in orow else "–" for m in om) + " |")
    lines += ["", "## Original vs perturbed instructions (shape of Table 7)", "",
              "| method | original | perturbed | drop (points) |", "|---|---|---|---|"]
    for m in methods:
        o, p = overall.get(("original", m)), overall.get(("perturbed", m))
        drop = f"{100 * (o['success_rate'] - p['success_rate']):+.1f}" if o and p else "–"
        lines.append(f"| {m} | {_pct(o)} | {_pct(p)}{_p(p)} | {drop} |")
    if off:
        fam_mse: dict[tuple[str, str], list[float]] = {}
        for r in off["rows"]:
            if not r["held_out"]:
                fam_mse.setdefault((r["family"], r["method"]), []).append(r["mse"])
        om = list(off["episode_mse"])
        lines += ["", f"## Open-loop action MSE per family, trained tasks (GR1 protocol, H={off['horizon']}; "
                  "mean over tasks; overall p: Welch vs joint over episodes)", "",
                  "| family | " + " | ".join(om) + " |", "|---|" + "---|" * len(om)]
        for f in fams:
            lines.append(f"| {f} | " + " | ".join(f"{sum(v) / len(v):.4f}" if (v := fam_mse.get((f, m))) else "–" for m in om) + " |")
        if off["overall"]:  # trained tasks only: held-out tasks are summarised apart
            lines.append("| **all trained (episodes)** | " + " | ".join(
                f"{off['overall'][m]['mse']:.4f}" + (f" (p={off['overall'][m]['p_vs_baseline']:.3g})" if off['overall'][m]['p_vs_baseline'] is not None else "")
                for m in om) + " |")
    lines += ["", "## Targets (issue 3)", ""]
    def num(x: float | None) -> str:
        return "–" if x is None else f"{x:.1f}"

    for m, t in results.get("targets", {}).items():
        lines.append(f"- `{m}`: ≥ joint on every family: **{t['>=joint_every_family']}** {t['families_ge_joint']}; "
                     f"significantly better (p<0.05) somewhere: **{t['significantly_better_somewhere']}** {t['significant_families']}; "
                     f"gap to oracle: {num(t['gap_to_oracle_points'])} points (≤ 2: **{t['within_2_points_of_oracle']}**); "
                     f"perturbed drop: {num(t['perturbed_drop_points'])} points (≤ 3: **{t['perturbed_within_3_points']}**).")
    lines += ["", "Charts: `figure7_success.png` (success per family and condition), `offline_mse.png`.", ""]
    return "\n".join(lines)


def plot_success(results: dict, path: Path) -> None:
    """Grouped bars (Figure 7 shape): success per family for each method, one panel per condition."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    methods = _methods(results)
    fam = {(r["condition"], r["method"], r["family"]): r for r in results["families"]}
    conds = [c for c in ("original", "perturbed", "held_out") if any(k[0] == c for k in fam)]
    fig, axes = plt.subplots(1, len(conds), figsize=(5.2 * len(conds), 3.8), squeeze=False)
    for ax, c in zip(axes[0], conds, strict=True):
        fams = [f for f in FAMILY_ORDER if any(k[0] == c and k[2] == f for k in fam)]
        x = np.arange(len(fams))
        w = 0.8 / len(methods)
        for j, m in enumerate(methods):
            rs = [fam.get((c, m, f)) for f in fams]
            y = [100 * r["success_rate"] if r else 0 for r in rs]
            err = np.clip(np.array([[100 * (r["success_rate"] - r["ci95"][0]), 100 * (r["ci95"][1] - r["success_rate"])] if r else [0, 0] for r in rs]).T, 0, None)
            ax.bar(x + (j - (len(methods) - 1) / 2) * w, y, w, yerr=err, capsize=2, label=m)
        ax.set_xticks(x, fams)
        ax.set_ylim(0, 105)
        ax.set_title(c.replace("_", "-"))
        ax.set_ylabel("success (%)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(methods), fontsize=8, frameon=False)
    fig.suptitle(f"MoIRA on Meta-World ({results['config']['profile']['name']}): success rate, Wilson 95% CI")
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_offline(results: dict, path: Path) -> None:
    """Bars of open-loop MSE per family and method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    off = results.get("offline")
    if not off:
        return
    om = list(off["episode_mse"])
    groups: dict[tuple[str, str], list[float]] = {}
    for r in off["rows"]:
        g = "held-out" if r["held_out"] else r["family"]
        groups.setdefault((g, r["method"]), []).append(r["mse"])
    cats = [f for f in (*FAMILY_ORDER, "held-out") if any(k[0] == f for k in groups)]
    fig, ax = plt.subplots(figsize=(7, 3.6))
    x = np.arange(len(cats))
    w = 0.8 / len(om)
    for j, m in enumerate(om):
        ax.bar(x + (j - (len(om) - 1) / 2) * w, [np.mean(groups.get((c, m), [0])) for c in cats], w, label=m)
    ax.set_xticks(x, cats)
    ax.set_ylabel("open-loop action MSE")
    ax.legend(fontsize=7)
    ax.set_title("Open-loop MSE (GR1 protocol), lower is better")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(results: dict, out: Path) -> None:
    """Write results.json, report.md and the PNG charts into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2, default=float))
    (out / "report.md").write_text(render_markdown(results))
    plot_success(results, out / "figure7_success.png")
    plot_offline(results, out / "offline_mse.png")
