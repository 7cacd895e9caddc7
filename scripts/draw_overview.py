"""Draw docs/overview.png, the README's picture of MoIRA: python scripts/draw_overview.py"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

OUT = Path(__file__).resolve().parents[1] / "docs" / "overview.png"

BOXES = {
    # name: (x, y, w, h, text, colour)
    "instr": (0.2, 3.0, 2.2, 1.0, '"put the mug\nin the sink"', "#f2f2f2"),
    "router": (3.2, 3.0, 2.6, 1.0, "router\nMiniLM · SmolLM2 · cascade", "#dbe9f6"),
    "pool": (3.2, 5.0, 2.6, 1.1, "pool.yaml\ndescriptions · examples\ncalibration · fallback", "#fdf0d5"),
    "decision": (6.6, 3.0, 2.6, 1.0, "route decision\nexpert · scores · abstained", "#dbe9f6"),
    "regime": (6.6, 1.0, 2.6, 1.1, "serving regime\nresident · disk-swap\nmulti-LoRA", "#e2f0d9"),
    "expert": (3.2, 1.0, 2.6, 1.1, "expert policy\nLoRA adapter on a shared\nbackbone · LeRobot · remote", "#e2f0d9"),
    "robot": (0.2, 1.0, 2.2, 1.1, "robot / simulator\nobservation → actions", "#f2f2f2"),
}
ARROWS = [("instr", "router", ""), ("pool", "router", "texts only"), ("router", "decision", ""),
          ("decision", "regime", "activate"), ("regime", "expert", ""), ("expert", "robot", "action chunk"),
          ("robot", "expert", "observation")]


def _centre(name):
    x, y, w, h, *_ = BOXES[name]
    return x + w / 2, y + h / 2


def _edge(name, towards):
    """The middle of the side of box ``name`` that faces box ``towards``."""
    x, y, w, h, *_ = BOXES[name]
    (cx, cy), (tx, ty) = _centre(name), _centre(towards)
    if abs(tx - cx) > abs(ty - cy):
        return (x + w if tx > cx else x), cy
    return cx, (y + h if ty > cy else y)


def main() -> None:
    fig, ax = plt.subplots(figsize=(9.6, 4.6), dpi=120)
    for name, (x, y, w, h, text, colour) in BOXES.items():
        ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.05", fc=colour, ec="#555555", lw=1.0))
        ax.text(x + w / 2, y + h / 2, text, ha="center", va="center", fontsize=9)
    for a, b, label in ARROWS:
        (x0, y0), (x1, y1) = _edge(a, b), _edge(b, a)
        if {a, b} == {"robot", "expert"}:  # two arrows between the same boxes: one above the other
            dy = 0.22 if a == "robot" else -0.22
            y0, y1 = y0 + dy, y1 + dy
        ax.add_patch(FancyArrowPatch((x0, y0), (x1, y1), arrowstyle="-|>", mutation_scale=14, color="#333333",
                                     shrinkA=3, shrinkB=3, lw=1.1))
        if label:
            horizontal = abs(x1 - x0) > abs(y1 - y0)
            below = (a, b) == ("expert", "robot")
            ax.text((x0 + x1) / 2 + (0 if horizontal else 0.1),
                    (y0 + y1) / 2 + ((-0.1 if below else 0.1) if horizontal else 0), label, fontsize=8,
                    color="#333333", style="italic", ha="center" if horizontal else "left",
                    va=("top" if below else "bottom") if horizontal else "center")
    ax.text(9.35, 3.5, "no expert fits:\nthe fallback, or refused", fontsize=8, va="center", color="#9c2f2f")
    ax.set_xlim(0, 11)
    ax.set_ylim(0.6, 6.4)
    ax.axis("off")
    ax.set_title("MoIRA: a zero-shot text router picks the specialist; the serving layer makes it active",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(OUT)
    print(OUT)


if __name__ == "__main__":
    main()
