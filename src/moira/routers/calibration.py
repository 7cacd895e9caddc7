"""Calibrated abstention: score thresholds that aim at "at most a fraction alpha of in-scope
instructions abstain" (a target, not a guarantee: see below), computed from the pool's own in-scope texts.

Why the best expert's absolute score and not the softmax confidence: a softmax over experts is
confident about the least bad choice ("make me a sandwich" → ``mw_grasp`` at 0.51), while the best
raw similarity (or, for the channel LM, the best log-likelihood ratio against an expert-free prompt)
says whether any expert fits at all.

Split-conformal rule (Vovk et al.; Angelopoulos & Bates, 2021, "A Gentle Introduction to Conformal
Prediction"): with in-scope calibration scores s_1 ≤ … ≤ s_n and k = ⌊α (n + 1)⌋, the threshold is
s_k. For a new in-scope instruction exchangeable with the calibration texts, P(score < s_k) ≤ α.
With n < 1/α − 1 there is no such k: calibration refuses, naming how many texts it needs.

**By style** (Mondrian, i.e. group-conditional, conformal prediction: Vovk, Gammerman & Shafer,
2005, "Algorithmic Learning in a Random World", §4.5): besides the pooled rule over the rows below
(group "pooled": what the threshold was before issue 22), each style of request *routed normally*
(``moira.tasks.STYLES``: the catalogue's dev rephrasings are "plain", the blind set's dev rows their
own style) is a group with its own threshold, and the pool's threshold is the lowest of them, so
that a spoken or mistyped request for a trained task, which scores lower than a plain one, is not
the one that abstains (with the pooled rule alone a quarter of the blind set's noisy dev requests
abstained). Rows routed with their task hidden stay in the pooled group only: a group of them would
set the threshold by the rarest unseen-task request and let chores through. A group of fewer than
1/α − 1 rows has no k at α: it contributes its lowest score (k = 1, a promise of 1/(n + 1) for that
group rather than α).

The texts below are not such a sample, so here α is a target, not a guarantee: they mix three kinds
of row, and each dev rephrasing of a task with examples appears twice (routed normally and with its
task hidden, the second score usually the lower), so the rows are exchangeable neither with each
other nor with any one new request. The threshold is the rule's rank over the pooled scores; the
in-scope abstention it gives is measured, per kind of request (README, ``docs/results/``), and can
be above α for rephrasings of tasks no example shows (10% on the LIBERO test halves).

The in-scope texts (``in_scope_texts``):

- every example instruction of every expert, routed with **its own task hidden** (leave-one-task-out,
  so the text is not compared with itself, and unseen tasks of an expert's family are represented);
- the **dev half** of the pool's catalogue rephrasings (``moira.tasks.splits``), routed normally,
  and those of them whose task has examples once more with that task hidden (a rephrased request
  for a task no example shows is in scope too: without these rows a fifth of such requests
  abstained on the LIBERO dev half, and about a tenth with them, out-of-scope abstention unchanged;
  in-sample, since those dev requests are the rows added: the test half is the held-out check);
- the **dev half of the blind set** (``routing-dev``, ``moira.tasks.blind``) where it covers the
  pool's tasks, routed normally, in their style groups only (not in the pooled group, which stays
  the rule before issue 22); their copies with the task hidden are not added;
  the test halves are never read here.

``write_calibration`` puts the records into the manifest's ``calibration:`` list, keeping the rest
of the file (comments included) as it is.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from moira.errors import InputError
from moira.experts import ExpertPool

__all__ = ["CALIBRATION_COMMENT", "POOLED", "calibrate_router", "calibration_records", "calibration_warning",
           "conformal_threshold", "in_scope_texts", "min_texts", "render_calibration", "style_threshold",
           "write_calibration"]

#: The comment written above a manifest's ``calibration:`` block.
CALIBRATION_COMMENT = ("# Calibrated abstention (`moira calibrate`): abstain when the best expert's score is below "
                       "score_threshold.")


def min_texts(alpha: float) -> int:
    """How many in-scope texts a finite threshold at ``alpha`` needs: ⌈1/alpha − 1⌉ (19 at 0.05)."""
    n = max(1, math.ceil(1.0 / alpha - 1.0 - 1e-9))
    while math.floor(alpha * (n + 1)) < 1:  # float rounding of 1/alpha: the rule below decides
        n += 1
    return n


def calibration_warning(pool: ExpertPool, router: Any) -> str | None:
    """One line saying that ``router`` cannot abstain on ``pool`` for want of a calibration, and the
    command that fixes it; None when the router has a score threshold (calibrated or given).

    Without one a router sends every instruction, "make me a sandwich" included, to some expert. The
    CLI prints this on stderr before routing (``moira route``, ``moira eval routing``); a server
    should print it at start-up and report it on its health endpoint.
    """
    if getattr(router, "score_threshold", None) is not None:
        return None
    from moira.experts.pool import pool_ref

    flag = getattr(router, "registry_name", None)
    default = pool.manifest.routing
    cmd = f"moira calibrate --pool {pool_ref(pool)}"
    if flag and flag != default.router:
        cmd += f" --router {flag}"
    desc = getattr(router, "descriptions", None)
    if desc and not (flag == default.router and desc == default.descriptions):
        cmd += f" --descriptions {desc}"
    model = getattr(router, "model_name", "")
    return (f"pool {pool.name!r} has no calibration for router {router.name}" + (f" ({model})" if model else "")
            + f": it never abstains, so an out-of-scope request still goes to an expert; run `{cmd}` "
            f"(it needs at least {min_texts(0.05)} in-scope texts at alpha 0.05: example instructions with a task, "
            "or rephrasings)")


def conformal_threshold(scores: Sequence[float], alpha: float) -> float:
    """The split-conformal lower threshold: the ⌊alpha (n + 1)⌋-th smallest score.

    Raises:
        InputError: alpha outside (0, 1), or too few scores for any finite threshold at this alpha.
    """
    if not 0.0 < alpha < 1.0:
        raise InputError(f"alpha must be in (0, 1), got {alpha}")
    s = np.sort(np.asarray(scores, dtype=np.float64))
    k = math.floor(alpha * (len(s) + 1))
    if k < 1:
        need = min_texts(alpha)
        raise InputError(
            f"calibration at alpha={alpha} needs at least {need} in-scope texts, the pool gives {len(s)}: "
            "add example instructions or rephrasings, or raise --alpha"
        )
    return float(s[k - 1])


def style_threshold(scores: Sequence[float], groups: Sequence[Sequence[str]], alpha: float
                    ) -> tuple[float, dict[str, float]]:
    """(the lowest group threshold, group → its threshold): the conformal rule within each group's
    rows, k = max(1, ⌊alpha (n + 1)⌋) (module docstring, "By style"); a row may be in several groups."""
    if len(scores) != len(groups):
        raise InputError(f"{len(scores)} scores for {len(groups)} rows of groups")
    if not 0.0 < alpha < 1.0:
        raise InputError(f"alpha must be in (0, 1), got {alpha}")
    if not len(scores):
        raise InputError("no in-scope scores to calibrate on")
    by: dict[str, list[float]] = {}
    for x, gs in zip(scores, groups, strict=True):
        for g in gs:
            by.setdefault(g, []).append(float(x))
    out = {}
    for st, vals in by.items():
        v = np.sort(np.asarray(vals))
        out[st] = float(v[max(1, math.floor(alpha * (len(v) + 1))) - 1])
    return min(out.values()), out


#: The group of the rows the pooled rule (before issue 22) is computed over.
POOLED = "pooled"


def in_scope_texts(pool: ExpertPool, rephrasings: bool = True, styles: bool = True
                   ) -> tuple[list[tuple[str, str | None]], list[str], list[tuple[str, ...]]]:
    """((instruction, task to hide) pairs, source labels, each row's groups) of the pool's in-scope
    calibration texts: ``POOLED`` for every row but the blind set's, and the style of every row
    routed normally (module docstring); without ``styles``, the pooled rule's rows alone (no blind set)."""
    rows: list[tuple[str, str | None]] = [(x.instruction, x.task) for e in pool for x in e.examples if x.task]
    sources = [f"{len(rows)} example instructions, each with its own task hidden"] if rows else []
    groups: list[tuple[str, ...]] = [(POOLED,)] * len(rows)
    if rephrasings:
        from moira.errors import TaskSetError
        from moira.tasks import default_task_set, load_task_set
        from moira.tasks.splits import split_items

        try:
            name = default_task_set(pool)
            dev = split_items(load_task_set(name, pool, perturbed=True), "dev")
        except TaskSetError:
            dev = []
        if dev:
            rows += [(it.instruction, None) for it in dev]
            sources.append(f"{len(dev)} {name} rephrasings (dev half)")
            shown = {x.task for e in pool for x in e.examples if x.task}
            hidden = [(it.instruction, it.task) for it in dev if it.task in shown]
            if hidden:
                rows += hidden
                sources.append(f"{len(hidden)} of them again with their own task hidden")
            groups += [(POOLED, it.style or "plain") for it in dev] + [(POOLED,)] * len(hidden)
        from moira.tasks.blind import BLIND_SET

        try:
            blind = split_items(load_task_set(BLIND_SET, pool), "dev") if styles else []
        except TaskSetError:
            blind = []
        if blind:
            rows += [(it.instruction, None) for it in blind]
            groups += [(str(it.style),) for it in blind]
            counts = {st: sum(it.style == st for it in blind) for st in dict.fromkeys(str(it.style) for it in blind)}
            sources.append(f"{len(blind)} {BLIND_SET} rows (dev half: "
                           + ", ".join(f"{n} {st}" for st, n in counts.items()) + ")")
    if not rows:
        raise InputError(f"pool {pool.name!r} has no in-scope texts to calibrate on (no examples with a task, "
                         "no catalogue rephrasings)")
    return rows, sources, groups


def best_scores(router: Any, rows: Sequence[tuple[str, str | None]]) -> np.ndarray:
    """(n,) the best expert's native score of each (instruction, hidden task) row."""
    scores, _, _, _ = router.score_batch([r[0] for r in rows], [r[1] for r in rows])
    return np.max(np.asarray(scores, dtype=np.float64), axis=1)


def calibrate_router(router: Any, alpha: float = 0.05, rephrasings: bool = True) -> dict[str, Any]:
    """The calibration record (``moira.experts.manifest.Calibration`` fields) of one router: the
    lowest of the per-style thresholds (module docstring); ``sources`` lists each style's."""
    pooled_only = router.pool.manifest.routing.calibration_groups == "pooled"
    rows, sources, groups = in_scope_texts(router.pool, rephrasings=rephrasings, styles=not pooled_only)
    s = best_scores(router, rows)
    conformal_threshold(s[[POOLED in g for g in groups]], alpha)  # refuses a pool with too few texts for alpha
    if pooled_only:  # the pool's routing says so (RoutingDefaults.calibration_groups)
        groups = [(POOLED,) if POOLED in g else () for g in groups]
    thr, by_group = style_threshold(s, groups, alpha)
    counts = {g: sum(g in gs for gs in groups) for g in by_group}
    sources = [*sources, "thresholds by group: " + ", ".join(f"{g} {t:.4f} (n {counts[g]})" for g, t in by_group.items())]
    return {"router": router.name, "model": router.model_name, "score_threshold": round(thr - 5e-5, 4),
            "alpha": alpha, "n": len(s), "sources": sources}


def calibration_records(router: Any, alpha: float = 0.05, rephrasings: bool = True) -> list[dict[str, Any]]:
    """The records ``moira calibrate`` writes for one router: its own, and a cascade's embedding stage's.

    A cascade's scores are its embedding stage's, so the stage gets its record too, and that record
    (keyed by the stage's name, which names every score option) is the one the cascade abstains on;
    the cascade's own record documents the run.
    """
    records = [calibrate_router(router, alpha=alpha, rephrasings=rephrasings)]
    stage = getattr(router, "embedding", None)
    if stage is not None:
        records.append(calibrate_router(stage, alpha=alpha, rephrasings=rephrasings))
    return records


def render_calibration(records: Sequence[dict[str, Any]]) -> str:
    """The manifest text of a ``calibration:`` block (comment line first), as ``yaml.safe_dump`` of
    the whole manifest writes it (so ``moira train metaworld`` can write the same bytes)."""
    import yaml

    body = yaml.safe_dump({"calibration": list(records)}, sort_keys=False, width=120)
    return f"{CALIBRATION_COMMENT}\n{body}"


_TOP_KEY = re.compile(r"^[A-Za-z_][\w-]*:")


def write_calibration(path: str | Path, records: Sequence[dict[str, Any]]) -> Path:
    """Replace the ``calibration:`` block of the manifest at ``path`` (or insert one before
    ``experts:``), merging by router name and model: records of other routers are kept."""
    from moira.experts import ExpertPool

    path = Path(path)
    if path.is_dir():
        path = path / "pool.yaml"
    old = ExpertPool.from_file(path).manifest.calibration
    new_keys = {(r["router"], r["model"]) for r in records}
    merged = [r.model_dump() for r in old if (r.router, r.model) not in new_keys] + list(records)
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("calibration:"):
            if out and out[-1].startswith(CALIBRATION_COMMENT[:20]):
                out.pop()
            i += 1
            while i < len(lines) and not _TOP_KEY.match(lines[i]) and not lines[i].startswith("#"):
                i += 1
            continue
        out.append(line)
        i += 1
    text = "".join(out)
    at = text.find("\nexperts:")
    if at < 0:
        raise InputError(f"{path}: no top-level 'experts:' to put the calibration block before")
    text = text[: at + 1] + render_calibration(merged) + text[at + 1:]
    tmp = path.with_suffix(".yaml.tmp")
    tmp.write_text(text, encoding="utf-8")
    try:
        ExpertPool.from_file(tmp)  # never leave an invalid manifest behind
    except Exception:
        tmp.unlink(missing_ok=True)  # nor a half-written temporary beside it
        raise
    tmp.replace(path)
    return path
