"""Offline evaluation, GR1 protocol: open-loop action MSE on a LeRobot dataset.

As in GR00T's ``eval_policy.py``: the ground truth is the dataset's action at every step; every H
steps the policy is queried on the dataset's observation and its H-step chunk is used without
re-planning; ``mse = mean((gt - pred) ** 2)`` over steps × action dimensions, in the dataset's
units, one value per episode, then averaged per task. Methods are compared with Welch's t-test over
episode MSEs. Any LeRobot dataset with a task column works: the task string is the instruction.

Usage::

    rows = open_loop_mse(read_lerobot("data/mw_eval"), predict, methods={"joint": ..., "oracle": ...})
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

from moira.benchmarks.stats import welch_t_p
from moira.data.lerobot import Episode, LeRobotData

# predict(states (B, S), prompts, experts) -> (B, H, A)
Predict = Callable[[np.ndarray, Sequence[str], Sequence[str]], np.ndarray]


def episode_mse(ep: Episode, predict: Predict, expert: str, horizon: int) -> float:
    """Open-loop MSE of one episode: one query every ``horizon`` steps, chunks used as they come."""
    T = len(ep.actions)
    starts = np.arange(0, T, horizon)
    chunks = predict(ep.states[starts], [ep.task] * len(starts), [expert] * len(starts))  # (Q, H, A)
    pred = chunks.reshape(-1, chunks.shape[-1])[:T] if chunks.shape[1] == horizon else None
    if pred is None:
        raise ValueError(f"predict returned chunks of length {chunks.shape[1]}, expected {horizon}")
    return float(np.mean((ep.actions - pred) ** 2))


def open_loop_mse(
    data: LeRobotData, predict: Predict, methods: Mapping[str, Callable[[str], str]], horizon: int,
    task_of: Callable[[str], str] = lambda s: s, baseline: str | None = None,
    split_of: Callable[[str], str] | None = None,
) -> dict:
    """Per-task and overall open-loop MSE of every method, with Welch's t-test against ``baseline``.

    Args:
        data: the dataset.
        predict: batched chunk prediction for (states, prompts, experts).
        methods: method name → a function from the instruction to the expert id it runs.
        horizon: chunk length H (queries every H steps).
        task_of: instruction → task id for grouping (default: the instruction itself).
        baseline: the method the others are tested against (default: the first).
        split_of: task id → split name ("trained", "held_out"); when given, ``splits`` holds the
            overall figures of each split separately (never pool trained and held-out tasks).
    """
    names = list(methods)
    base = baseline or names[0]
    per: dict[str, dict[str, list[float]]] = {m: {} for m in names}
    for ep in data.episodes():
        task = task_of(ep.task)
        for m in names:
            per[m].setdefault(task, []).append(episode_mse(ep, predict, methods[m](ep.task), horizon))
    tasks = sorted(per[base])
    rows = []
    for task in tasks:
        for m in names:
            v = per[m][task]
            rows.append({"task": task, "method": m, "mse": float(np.mean(v)), "std": float(np.std(v)),
                         "episodes": len(v), "p_vs_baseline": None if m == base else welch_t_p(v, per[base][task])})
    def summary(ts: list[str]) -> dict:
        out = {}
        for m in names:
            v = [x for t in ts for x in per[m][t]]
            out[m] = {"mse": float(np.mean(v)), "episodes": len(v),
                      "p_vs_baseline": None if m == base else welch_t_p(v, [x for t in ts for x in per[base][t]])}
        return out

    res = {"baseline": base, "horizon": horizon, "rows": rows, "overall": summary(tasks),
           "episode_mse": {m: {t: per[m][t] for t in tasks} for m in names}}
    if split_of is not None:
        by: dict[str, list[str]] = {}
        for t in tasks:
            by.setdefault(split_of(t), []).append(t)
        res["splits"] = {k: summary(v) for k, v in by.items()}
    return res
