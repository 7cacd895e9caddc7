"""The serving benchmark's plot and Markdown tables, made from its result object."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from moira.benchmarks.serving_measure import REGIMES
from moira.benchmarks.plotting import pyplot, save_figure

# The paper's quoted switch times, drawn on the plot for comparison.
QUOTED_MS = {"disk swap (quoted)": 10_000.0, "multi-LoRA (quoted)": 20.0}
COLORS = {"resident": "tab:red", "disk-swap": "tab:blue", "multi-lora": "tab:green"}


def plot_memory_vs_switch(result: dict[str, Any], path: str | Path) -> Path:
    """The paper's Figure 3, measured: resident memory (x) against switch cost (y), per regime.

    Solid: ``activate()`` p50 alone. Dashed, hollow markers: switch to the first action (activate a
    different expert, then its first inference) p50. Gray band: a warm step of the same batch.
    """
    plt = pyplot()
    import matplotlib.ticker

    backbones = result["config"]["backbones"]
    fig, axes = plt.subplots(1, len(backbones), figsize=(6.6 * len(backbones), 5.0), squeeze=False)
    for ax, bb in zip(axes[0], backbones, strict=True):
        rows = [r for r in result["rows"] if r["backbone"] == bb and r.get("kind") == "regime"]
        for reg in REGIMES:
            mine = [r for r in rows if r["regime"] == reg and r["measured"]]
            pts = sorted((r["resident_bytes"] / 1e6, r["switch_p50_ms"], r["k"]) for r in mine if r.get("switch_p50_ms"))
            if pts:
                xs, ys, _ = zip(*pts, strict=True)
                ax.plot(xs, ys, "o-", color=COLORS[reg], label=f"{reg}: activate()")
                # One label per memory value: disk-swap holds the same bytes at every K.
                labels: dict[float, list[int]] = {}
                for x, _, k in pts:
                    labels.setdefault(round(x, 1), []).append(k)
                for x, y, k in pts:
                    ks = labels.pop(round(x, 1), None)
                    if ks:
                        text = f"K={ks[0]}" if len(ks) == 1 else f"K={','.join(map(str, sorted(ks)))}"
                        ax.annotate(text, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
            first = sorted((r["resident_bytes"] / 1e6, r["first_action_p50_ms"]) for r in mine if r.get("first_action_p50_ms"))
            if first:
                fx, fy = zip(*first, strict=True)
                ax.plot(fx, fy, "o--", color=COLORS[reg], mfc="white", label=f"{reg}: switch → first action")
            if reg == "disk-swap":
                hits = sorted((r["resident_bytes"] / 1e6, r["lru_hit_p50_ms"]) for r in mine if r.get("lru_hit_p50_ms"))
                if hits:
                    hx, hy = zip(*hits, strict=True)
                    ax.plot(hx, hy, "s:", color=COLORS[reg], alpha=0.5, label="disk-swap: activate(), LRU hit")
        warm = [r["warm_step_p50_ms"] for r in rows if r.get("warm_step_p50_ms")]
        if warm:
            lo, hi = min(warm), max(warm)
            ax.axhspan(lo / 1.03, hi * 1.03, color="gray", alpha=0.2, lw=0)
            ax.annotate(f"warm step, batch {rows[0].get('first_action_batch') or 1} ({np.median(warm):.3g} ms)",
                        (0.99, hi * 1.05), xycoords=("axes fraction", "data"), fontsize=7, ha="right", va="bottom")  # fmt: skip
        analytic = [(r["resident_bytes"] / 1e6, r["k"]) for r in rows if r["regime"] == "resident" and not r["measured"]]
        for x, k in analytic:
            ax.axvline(x, color=COLORS["resident"], ls=":", lw=0.8)
            ax.annotate(f"resident K={k}\n(not built)", (x, 0.5), fontsize=7, color=COLORS["resident"], rotation=90,
                        xycoords=("data", "axes fraction"), va="center", ha="right")  # fmt: skip
        raw = [r["read_p50_ms"] for r in result["rows"] if r["backbone"] == bb and r.get("kind") == "raw_read"]
        if raw:
            ax.axhline(float(np.median(raw)), color="gray", ls="--", lw=0.8, label="raw read of the adapter file (floor)")
        for label, ms in QUOTED_MS.items():
            ax.axhline(ms, color="black", ls=":", lw=0.8)
            ax.annotate(label, (0.01, ms), xycoords=("axes fraction", "data"), fontsize=7, va="bottom")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("resident memory (MB)")
        ax.set_ylabel("p50 (ms)")
        src = rows[0].get("adapters", "") if rows else ""
        ax.set_title(f"{bb} ({result['environment']['device']})\n{src}", fontsize=9)
        ax.grid(True, which="both", alpha=0.2)
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    # One legend for all panels, below them: inside an axes it hides the points.
    handles: dict[str, Any] = {}
    for ax in axes[0]:
        for h, label in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(label, h)
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=4, fontsize=7.5, frameon=False)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    return save_figure(fig, path, dpi=130)


def _f(v: Any, nd: int = 3) -> str:
    return "—" if v is None else f"{v:.{nd}f}"


def markdown_table(result: dict[str, Any]) -> str:
    """The rows as a Markdown table (for the README), then the targets met or missed."""
    lines = [
        "| backbone | regime | K | resident MB | activate p50 ms | switch → first action p50 ms (/ warm step) | note |",
        "|---|---|---:|---:|---:|---:|---|",
    ]
    for r in result["rows"]:
        if r.get("kind") != "regime":
            continue
        note = r.get("note") or ""
        if r.get("over_raw_read") is not None:
            note = f"{r['over_raw_read']:.2f}x raw read ({r['raw_read_p50_ms']:.3f} ms); LRU hit {_f(r.get('lru_hit_p50_ms'))} ms"
        first = "—"
        if r.get("first_action_p50_ms") is not None:
            first = f"{r['first_action_p50_ms']:.3f} ({r['first_action_over_step']:.3f}x)"
        lines.append(
            f"| {r['backbone']} | {r['regime']} | {r['k']} | {r['resident_bytes'] / 1e6:.1f} | {_f(r['switch_p50_ms'], 4)} | "
            f"{first} | {note} |"
        )
    for r in result["rows"]:
        if r.get("kind") == "step_over_merged":
            lines.append(
                f"| {r['backbone']} | multi-lora step vs merged copy | {r['k']} | | | | batch {r['batch']}: "
                f"{r['multi_lora_step_ms']:.3f} ms vs {r['merged_step_ms']:.3f} ms = {r['ratio']:.3f}x |"
            )
        if r.get("kind") == "mixed_batch":
            lines.append(
                f"| {r['backbone']} | multi-lora mixed batch | {r['k']} | | | | {r['experts']} experts, batch {r['batch']}: "
                f"{r['mixed_samples_per_s']:.0f}/s vs one expert {r['single_samples_per_s']:.0f}/s = {r['ratio']:.2f}x |"
            )
        if r.get("kind") == "flatness":
            lines.append(
                f"| {r['backbone']} | multi-lora switch flatness | 2 vs {r['k_large']} | | {_f(r['switch_p50_ms_small'], 4)} vs "
                f"{_f(r['switch_p50_ms_large'], 4)} | | K={r['k_large']} / K=2 = {r['ratio']:.2f} (alternating rounds) |"
            )
    lines += ["", targets_table(result)]
    return "\n".join(lines)


def targets_table(result: dict[str, Any]) -> str:
    """The targets as a Markdown table: value, goal, met or missed."""
    lines = ["| target | measured | goal | |", "|---|---:|---|---|"]
    for name, t in result["targets"].items():
        mark = {True: "met", False: "**missed**", None: "not measured"}[t["met"]]
        lines.append(f"| `{name}` | {_f(t['value'], 3)} | {t['target']} | {mark} |")
    return "\n".join(lines)
