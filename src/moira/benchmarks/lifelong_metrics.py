"""LIBERO's lifelong-learning metrics (Liu et al., NeurIPS 2023, arXiv 2306.03310, section 5.1).

With K tasks learnt in turn (here: skill families arriving one per stage) and checkpoints
e = 0 .. E-1 during each stage (e = 0: before the stage's first update, the zero-shot point):

* ``c(k, k, e)``: success on task k at checkpoint e of stage k (the learning curve);
* ``c(k, k) = max_e c(k, k, e)``, reached first at ``e*_k``; the agent is taken to stop learning
  task k there (LIBERO reloads that checkpoint before the next stage) and earlier tasks are scored
  at that checkpoint: ``c(k, j) = c(k, j, e*_k)`` for j < k;
* ``FWT_k = (1/E) sum_e c(k, k, e)`` with the curve held at its peak once the peak is reached
  (LIBERO's ``successes[idx_at_best_succ:] = successes[idx_at_best_succ]``);
  ``FWT = (1/K) sum_k FWT_k``;
* ``NBT_k = 1/(K-k) sum_{t>k} (c(k, k) - c(t, k))``; the last task has no later stage and
  contributes 0, and ``NBT = (1/K) sum_k NBT_k`` (LIBERO's code divides by K; lower is better);
* ``AUC_k = 1/(K-k+1) (FWT_k + sum_{t>k} c(t, k))``; ``AUC = (1/K) sum_k AUC_k``.

Stages are indexed from 0 here (k = 0 .. K-1, so ``K - k`` later-or-equal stages become ``K-k-1``
later ones). Everything is linear in the success values once the best checkpoints are fixed, so
per-task values (the rows of one family, with the family's ``e*``) average exactly to the family's.

Usage::

    best = [best_checkpoint(curve) for curve in curves]     # (K,) e*_k
    m = libero_metrics(curves, after)                      # curves (K, E), after (K, K): after[t, k] = c(t, k)
    m["FWT"], m["NBT"], m["AUC"], m["per_stage"]
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from moira.errors import InputError

__all__ = ["best_checkpoint", "from_checkpoints", "libero_metrics", "routing_forgetting"]


def best_checkpoint(curve: Sequence[float]) -> int:
    """``e*``: the first checkpoint at which the curve reaches its maximum (LIBERO keeps a new
    checkpoint only when it is strictly better than the best so far)."""
    c = np.asarray(curve, dtype=np.float64)
    if c.ndim != 1 or len(c) == 0:
        raise InputError(f"a learning curve is a non-empty 1-D sequence, got shape {c.shape}")
    return int(np.argmax(c))  # argmax returns the first maximum


def from_checkpoints(full: Sequence[Sequence[Sequence[float]]], best: Sequence[int] | None = None
                     ) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(curves, after, best) from ``full[t][k][e] = c(t, k, e)``, by LIBERO's rule: the curve of stage
    k is ``full[k][k]``, its best checkpoint ``e*_k`` the first maximum (or ``best[k]``), and an
    earlier task k < t is scored at stage t's best checkpoint, ``c(t, k) = c(t, k, e*_t)``.

    Entries the rule does not read may be NaN (never evaluated); one it reads may not.
    """
    f = np.asarray(full, dtype=np.float64)
    if f.ndim != 3 or f.shape[0] != f.shape[1]:
        raise InputError(f"full must be (K, K, E), got shape {f.shape}")
    K = f.shape[0]
    curves = np.stack([f[k, k] for k in range(K)])
    if np.isnan(curves).any():
        raise InputError("every checkpoint of every stage's own curve must be evaluated (NaN found)")
    stars = [best_checkpoint(c) for c in curves] if best is None else [int(b) for b in best]
    after = np.full((K, K), np.nan)
    for t in range(K):
        for k in range(t):
            after[t, k] = f[t, k, stars[t]]
            if np.isnan(after[t, k]):
                raise InputError(f"c({t}, {k}) at stage {t}'s best checkpoint {stars[t]} was not evaluated")
    return curves, after, stars


def libero_metrics(curves: Sequence[Sequence[float]], after: Sequence[Sequence[float]],
                   best: Sequence[int] | None = None) -> dict:
    """FWT, NBT and AUC (LIBERO's definitions, see the module docstring) and their per-stage terms.

    Args:
        curves: (K, E) ``c(k, k, e)``.
        after: (K, K) with ``after[t][k] = c(t, k)`` for t > k (scored at stage t's best
            checkpoint); the other entries are ignored.
        best: (K,) the checkpoint each stage is taken to stop at (default: ``best_checkpoint`` of
            each curve). A row of one task of a family passes its family's checkpoints.

    Returns:
        ``{"FWT", "NBT", "AUC", "c_kk", "best", "per_stage": [{"FWT", "NBT", "AUC"}, ...]}``.
    """
    cur = np.asarray(curves, dtype=np.float64)
    mat = np.asarray(after, dtype=np.float64)
    if cur.ndim != 2 or cur.shape[0] < 1 or cur.shape[1] < 1:
        raise InputError(f"curves must be (K, E) with K, E >= 1, got shape {cur.shape}")
    K, E = cur.shape
    if mat.shape != (K, K):
        raise InputError(f"after must be ({K}, {K}) for {K} stages, got shape {mat.shape}")
    stars = [best_checkpoint(c) for c in cur] if best is None else [int(b) for b in best]
    if len(stars) != K or any(not 0 <= b < E for b in stars):
        raise InputError(f"best must give one checkpoint in [0, {E}) per stage, got {list(best or [])}")
    per = []
    for k in range(K):
        held = cur[k].copy()
        held[stars[k]:] = cur[k, stars[k]]  # the agent stops learning at its peak
        fwt = float(held.mean())
        ckk = float(cur[k, stars[k]])
        later = mat[k + 1:, k]
        nbt = float(np.mean(ckk - later)) if len(later) else 0.0
        auc = float((fwt + later.sum()) / (len(later) + 1))
        per.append({"FWT": fwt, "NBT": nbt, "AUC": auc, "c_kk": ckk})
    return {"FWT": float(np.mean([p["FWT"] for p in per])), "NBT": float(np.mean([p["NBT"] for p in per])),
            "AUC": float(np.mean([p["AUC"] for p in per])), "c_kk": [p["c_kk"] for p in per], "best": stars,
            "per_stage": per}


def routing_forgetting(own_stage: dict[str, bool], final: dict[str, bool]) -> dict:
    """Routing-induced forgetting: old-family instructions the router sent to their expert at their own
    stage but sends elsewhere (another expert, or abstains) after the last stage, as a share of all
    old-family instructions; those it already missed at their own stage are not counted again.

    Args:
        own_stage: instruction → routed to its expert (and not abstained) right after its family's stage.
        final: instruction → the same after the last stage (same keys).
    """
    if set(own_stage) != set(final):
        raise InputError("own_stage and final must hold the same instructions")
    lost = sorted(x for x in own_stage if own_stage[x] and not final[x])
    n = len(own_stage)
    return {"n": n, "lost": len(lost), "rate": len(lost) / n if n else 0.0,
            "missed_at_own_stage": sum(1 for v in own_stage.values() if not v), "instructions_lost": lost}
