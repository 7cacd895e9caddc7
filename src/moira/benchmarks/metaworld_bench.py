"""`moira bench metaworld`: the paper's experiment on Meta-World, end to end, in one self-describing run.

For each condition — ``original`` (trained tasks, the catalogue instruction), ``perturbed`` (trained
tasks, hand-written rephrasings) and ``held_out`` (tasks no adapter saw) — every method runs the same
seeded episodes:

* ``backbone``: the thin pretrained backbone, no adapter;
* ``joint``: the joint generalist adapter;
* ``oracle``: the specialist of the task's family, chosen by ground truth;
* ``moira/<router>``: the specialist the router picks from the instruction alone.

Success rates come with Wilson 95% intervals, and Fisher's exact test against ``joint``; routing
macro-F1 is measured on the same instructions; open-loop action MSE (GR1 protocol) runs on a
scripted demonstration set recorded on the evaluation configurations (never trained on). Output: ``results.json``, ``report.md`` and PNG charts.

Usage::

    from moira.benchmarks.metaworld_bench import run_bench
    results = run_bench("quick", out="runs/mw-quick")
"""

from __future__ import annotations

import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from moira.provenance import git_revision
from moira.benchmarks.metaworld_eval import ClosedLoop, EpisodeJob, predict_chunks
from moira.benchmarks.routing_eval import metrics
from moira.engine import BACKBONE_EXPERT, Engine, backend_for_pool
from moira.tasks.metaworld import families, held_out_tasks, task_by_id
from moira.benchmarks.stats import fisher_exact_p, wilson_interval
from moira.errors import InputError, UnknownNameError
from moira.experts import ExpertPool, load_pool

CONDITIONS = ("original", "perturbed", "held_out")


@dataclass(frozen=True)
class BenchProfile:
    """How big a run is."""

    name: str
    # Trained tasks evaluated per family (None: all of them).
    tasks_per_family: int | None
    # Episodes per task, method and condition.
    episodes: int
    # Step cap per episode (scripted experts need ~50-150 steps; 500 is Meta-World's cap).
    max_steps: int
    # Routers run closed-loop: (registered name, its config); every one is also scored for F1.
    routers: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...]
    # Demonstrations per task recorded (seed 1) for the open-loop MSE evaluation.
    offline_episodes: int
    # Execute this many actions of each chunk before re-planning.
    replan_every: int = 1
    # Evaluation seed (recording used 0; offline data uses 1).
    seed: int = 1000
    # Extra description kinds scored for routing F1 only (embedding router).
    f1_descriptions: tuple[str, ...] = ("simple", "abstract", "examples", "all")

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.max_steps < 1:
            raise InputError(f"profile {self.name!r}: episodes and max_steps must be >= 1")


_EMB = (("embedding", (("descriptions", "examples"),)), ("embedding", (("descriptions", "simple"),)))
# The LM routers: the prompt router's default, and the cascade (MiniLM over example instructions
# shortlists two specialists, the LM chooses between them over their simple descriptions).
_LM = (("prompt", ()), ("cascade", (("descriptions", "simple"), ("embedding_descriptions", "examples"), ("shortlist", 2))))
PROFILES: dict[str, BenchProfile] = {
    # CI: one trained and one held-out task per family, two episodes each; a few minutes on 2 cores.
    "smoke": BenchProfile("smoke", tasks_per_family=1, episodes=2, max_steps=150, routers=_EMB[:1], offline_episodes=1),
    # README numbers: every task, a handful of episodes.
    "quick": BenchProfile("quick", tasks_per_family=None, episodes=3, max_steps=150, routers=_EMB + _LM,
                          offline_episodes=2),
    # The paper-sized run: >= 50 episodes per task and method.
    "full": BenchProfile("full", tasks_per_family=None, episodes=50, max_steps=300,
                         routers=_EMB + _LM, offline_episodes=5),
}


def get_profile(name: str) -> BenchProfile:
    if name not in PROFILES:
        raise UnknownNameError("bench profile", name, PROFILES)
    return PROFILES[name]


def router_label(name: str, cfg: dict) -> str:
    return f"{name}/{cfg['descriptions']}" if "descriptions" in cfg else name


def specialists_pool(pool: ExpertPool) -> ExpertPool:
    """The pool the router chooses from: the specialists (the generalist is the fallback only)."""
    return pool.with_experts([e for e in pool if "generalist" not in e.tags], name=f"{pool.name}-specialists")


def generalist_id(pool: ExpertPool) -> str:
    ids = [e.id for e in pool if "generalist" in e.tags]
    if not ids:
        raise InputError(f"pool {pool.name!r} has no expert tagged 'generalist' (the joint baseline)")
    return ids[0]


@dataclass
class _Item:
    condition: str
    task: str
    family: str
    episode: int
    instruction: str


def build_items(pool: ExpertPool, profile: BenchProfile) -> list[_Item]:
    """The (condition, task, episode, instruction) grid every method is run on."""
    catalogue, fams, held = task_by_id(), families(), held_out_tasks()
    items: list[_Item] = []
    for fam, tasks in fams.items():
        trained = [t for t in tasks if t not in held[fam] and t in pool.task_owner]
        if profile.tasks_per_family is not None:
            trained = trained[: profile.tasks_per_family]
        for t in trained:
            info = catalogue[t]
            for k in range(profile.episodes):
                items.append(_Item("original", t, fam, k, info.instruction))
                items.append(_Item("perturbed", t, fam, k, info.perturbed[k % len(info.perturbed)]))
        for t in held[fam]:
            if t in pool.task_owner:
                for k in range(profile.episodes):
                    items.append(_Item("held_out", t, fam, k, catalogue[t].instruction))
    return items


def routing_scores(decisions: dict[str, str], items: list[_Item], truth: dict[str, str], labels: list[str]) -> dict:
    """Macro-F1 / accuracy per condition over the distinct instructions of ``items``.

    ``decisions`` maps an instruction to the router's own pick (``predicted_id``), scored by the
    same ``metrics`` as ``moira eval routing``.
    """
    out = {}
    for c in CONDITIONS:
        pairs = sorted({(i.instruction, i.task) for i in items if i.condition == c})
        if not pairs:
            continue
        y = [truth[t] for _, t in pairs]
        p = [decisions[s] for s, _ in pairs]
        macro, acc, _, _ = metrics(y, p, labels)
        out[c] = {"macro_f1": macro, "accuracy": acc, "n": len(pairs)}
    return out


def _agg(rows: list[dict], keys: tuple[str, ...]) -> dict[tuple, list[int]]:
    acc: dict[tuple, list[int]] = {}
    for r in rows:
        k = tuple(r[x] for x in keys)
        a = acc.setdefault(k, [0, 0])
        a[0] += r["successes"]
        a[1] += r["trials"]
    return acc


def _summaries(rows: list[dict], keys: tuple[str, ...], baseline: str = "joint") -> list[dict]:
    acc = _agg(rows, keys)
    out = []
    for k, (s, n) in acc.items():
        d = dict(zip(keys, k, strict=True))
        lo, hi = wilson_interval(s, n)
        base_key = tuple(baseline if x == "method" else d[x] for x in keys)
        bs, bn = acc.get(base_key, (0, 0))
        d.update(successes=s, trials=n, success_rate=s / n if n else 0.0, ci95=[lo, hi],
                 p_vs_joint=None if d["method"] == baseline else fisher_exact_p(s, n, bs, bn))
        out.append(d)
    return out


def run_bench(
    profile: str | BenchProfile = "smoke", out: str | Path | None = None, pool: str | ExpertPool = "metaworld",
    regime: str = "multi-lora", offline_dataset: str | Path | None = None, console: Any = None,
    progress: bool = True, encoder: Any = None,
) -> dict:
    """Run the benchmark and write ``results.json``, ``report.md`` and charts to ``out``.

    Args:
        profile: ``smoke`` | ``quick`` | ``full`` or a ``BenchProfile``.
        out: output folder (None: nothing written).
        pool: pool name or object (default: the shipped ``metaworld`` pool).
        regime: serving regime for the adapters.
        offline_dataset: a LeRobot dataset for open-loop MSE (default: record one, seed 1).
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from moira.routers.base import make_router

    import torch

    # One intra-op thread: batches are small and the machine is shared; more threads only spin.
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    prof = get_profile(profile) if isinstance(profile, str) else profile
    pool = load_pool(pool) if isinstance(pool, str) else pool
    console = console or Console(stderr=True)
    joint = generalist_id(pool)
    spool = specialists_pool(pool)
    items = build_items(pool, prof)
    truth = {i.task: pool.expert_for_task(i.task) for i in items}
    instructions = sorted({i.instruction for i in items})

    # -- routing ------------------------------------------------------------------------------
    timing: dict[str, float] = {}
    t0 = time.perf_counter()
    routing: dict[str, dict] = {}
    routed: dict[str, dict[str, str]] = {}
    routers: dict[str, Any] = {}
    router_latency: dict[str, float] = {}
    wanted = [(n, dict(c)) for n, c in prof.routers]
    scored = list(wanted) + [("embedding", {"descriptions": d}) for d in prof.f1_descriptions
                             if ("embedding", {"descriptions": d}) not in wanted]
    for name, cfg in scored:
        label = router_label(name, cfg)
        r = make_router(name, spool, **({"encoder": encoder} if encoder is not None and name == "embedding" else {}), **cfg)
        routers[label] = r
        decisions = r.route_batch(instructions)
        routed[label] = {s: d.predicted_id for s, d in zip(instructions, decisions, strict=True)}
        router_latency[label] = float(np.median([d.latency_ms for d in decisions]))
        routing[label] = routing_scores(routed[label], items, truth, spool.ids)
        routing[label]["latency_ms_p50"] = router_latency[label]
    timing["routing_s"] = time.perf_counter() - t0

    # -- closed loop: every method through the episode engine, over one shared backend -------------
    t0 = time.perf_counter()
    backend = backend_for_pool(pool, regime=regime, encoder=encoder)
    timing["load_s"] = time.perf_counter() - t0
    # Fixed methods start episodes with a given expert; each routed method has an engine of its own
    # router. All engines share the backend (one regime, one backbone) and take abstentions to the
    # joint generalist.
    engines: dict[str, Engine] = {}
    first = next(iter(routers.values()))
    fixed = Engine(first, backend, replan_every=prof.replan_every, fallback=joint)
    methods: dict[str, Any] = {"backbone": lambda i: BACKBONE_EXPERT, "joint": lambda i: joint,
                               "oracle": lambda i: truth[i.task]}
    for m in methods:
        engines[m] = fixed
    for name, cfg in wanted:
        label = router_label(name, cfg)
        methods[f"moira/{label}"] = lambda i: None  # the engine's router chooses
        engines[f"moira/{label}"] = Engine(routers[label], backend, replan_every=prof.replan_every, fallback=joint)
    loop = ClosedLoop(prof.seed, prof.max_steps)
    episodes: list[dict] = []
    per_task: dict[tuple, dict] = {}
    t0 = time.perf_counter()
    with Progress(TextColumn("[bold]rollouts[/]"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TimeRemainingColumn(), console=console, disable=not progress) as bar:
        job = bar.add_task("", total=len(items) * len(methods))
        for m, fn in methods.items():
            jobs = [EpisodeJob(i.task, i.instruction, fn(i), i.episode) for i in items]
            for i, res in zip(items, loop.run(engines[m], jobs, progress=bar, bar_job=job), strict=True):
                d = res.decision
                episodes.append({
                    "condition": i.condition, "method": m, "task": i.task, "family": i.family, "episode": i.episode,
                    "instruction": i.instruction, "expert": res.expert, "predicted": d["predicted_id"],
                    "router": d["router"], "confidence": d["confidence"], "abstained": d["abstained"],
                    "fallback": d["fallback"], "route_ms": d["latency_ms"], "scores": d["scores"],
                    "success": res.success, "steps": res.steps, "reused_rollout": res.reused,
                })
                row = per_task.setdefault((i.condition, m, i.task), {
                    "condition": i.condition, "method": m, "task": i.task, "family": i.family,
                    "successes": 0, "trials": 0, "steps": [], "experts": {}})
                row["successes"] += int(res.success)
                row["trials"] += 1
                row["steps"].append(res.steps)
                row["experts"][res.expert] = row["experts"].get(res.expert, 0) + 1
    timing["rollouts_s"] = time.perf_counter() - t0
    rows = []
    for row in per_task.values():
        lo, hi = wilson_interval(row["successes"], row["trials"])
        steps = row.pop("steps")
        row.update(success_rate=row["successes"] / row["trials"], ci95=[lo, hi], mean_steps=float(np.mean(steps)))
        rows.append(row)
    families_rows = _summaries(rows, ("condition", "method", "family"))
    overall_rows = _summaries(rows, ("condition", "method"))

    # -- offline (GR1 protocol) ---------------------------------------------------------------
    t0 = time.perf_counter()
    offline = run_offline(fixed, pool, prof, {m.removeprefix("moira/"): e for m, e in engines.items() if m.startswith("moira/")},
                          dataset=offline_dataset, out=out, joint=joint, items=items)
    timing["offline_s"] = time.perf_counter() - t0
    timing["total_s"] = time.perf_counter() - t_start

    results = {
        "benchmark": "metaworld",
        "config": {"profile": asdict(prof), "pool": pool.name, "pool_fingerprint": pool.fingerprint(),
                   "pool_source": pool.source, "regime": regime, "methods": list(methods),
                   "routing_pool": spool.ids, "joint": joint,
                   "note": "every method runs through the episode engine over one backend; identical (task, instruction, expert, episode) rollouts are simulated once and shared"},
        "git_revision": git_revision(),
        "machine": {"python": platform.python_version(), "platform": platform.platform()},
        "timing": timing,
        "episodes_simulated": loop.simulated_episodes,
        "episodes": episodes,
        "routing": routing,
        "rows": rows,
        "families": families_rows,
        "overall": overall_rows,
        "offline": offline,
    }
    results["targets"] = check_targets(results)
    if out is not None:
        from moira.benchmarks.metaworld_report import write_report

        write_report(results, Path(out))
    return results


def run_offline(engine: Engine, pool: ExpertPool, prof: BenchProfile, routed: dict[str, Engine],
                dataset: str | Path | None, out: str | Path | None, joint: str, items: list[_Item]) -> dict:
    """Open-loop MSE of backbone / joint / oracle / routed on a scripted demonstration set recorded on the evaluation configurations (never trained on)."""
    from moira.benchmarks.metaworld_offline import open_loop_mse
    from moira.data.lerobot import read_lerobot

    catalogue = task_by_id()
    tasks = sorted({i.task for i in items})
    if dataset is None:
        from moira.data.metaworld_record import RecordConfig, record_metaworld

        import tempfile

        folder = Path(out) / "offline_data" if out is not None else Path(tempfile.mkdtemp(prefix="moira-mw-offline-"))
        # Scripted demonstrations on the evaluation configurations: never seen in training.
        dataset, _ = record_metaworld(RecordConfig(out=folder, tasks=tuple(tasks), episodes_per_task=prof.offline_episodes,
                                                   seed=prof.seed, noise=0.0, max_steps=300), progress=False)
    data = read_lerobot(dataset)
    env_of = {t.instruction: t.id for t in catalogue.values()}
    routed_offline: dict[str, dict[str, str]] = {}
    texts = sorted(set(data.tasks.values()))
    for label, eng in routed.items():
        routed_offline[label] = {s: d.expert_id for s, d in zip(texts, eng.route(texts), strict=True)}
    methods = {"joint": lambda s: joint, "backbone": lambda s: BACKBONE_EXPERT,
               "oracle": lambda s: pool.expert_for_task(env_of[s])}
    for label, table in routed_offline.items():
        methods[f"moira/{label}"] = (lambda t: (lambda s: t[s]))(table)
    def predict(states: np.ndarray, prompts: list[str], experts: list[str]) -> np.ndarray:
        return predict_chunks(engine, states, prompts, experts)

    held = {t for ts in held_out_tasks().values() for t in ts}
    res = open_loop_mse(data, predict, methods, engine.backend.horizon, task_of=lambda s: env_of.get(s, s),
                        baseline="joint", split_of=lambda t: "held_out" if t in held else "trained")
    # "overall" is the trained tasks only; held-out tasks are summarised apart, never pooled with them.
    res["overall"] = res["splits"].get("trained", {})
    res["overall_held_out"] = res["splits"].get("held_out", {})
    fam_of = {t: f for f, ts in families().items() for t in ts}
    for row in res["rows"]:
        row["family"] = fam_of.get(row["task"], "?")
        row["held_out"] = row["task"] in held
    res["dataset"] = str(dataset)
    return res


def check_targets(results: dict) -> dict:
    """The issue's acceptance targets, evaluated on this run (reported, never enforced)."""
    fam = [r for r in results["families"] if r["condition"] == "original"]
    overall = {(r["condition"], r["method"]): r for r in results["overall"]}
    routed = [m for m in results["config"]["methods"] if m.startswith("moira/")]
    out = {}
    for m in routed:
        mine = {r["family"]: r for r in fam if r["method"] == m}
        joint = {r["family"]: r for r in fam if r["method"] == "joint"}
        ge = {f: mine[f]["success_rate"] >= joint[f]["success_rate"] for f in mine}
        sig = {f: mine[f]["success_rate"] > joint[f]["success_rate"] and (mine[f]["p_vs_joint"] or 1) < 0.05 for f in mine}
        o, orc = overall.get(("original", m)), overall.get(("original", "oracle"))
        p = overall.get(("perturbed", m))
        out[m] = {
            ">=joint_every_family": all(ge.values()), "families_ge_joint": ge,
            "significantly_better_somewhere": any(sig.values()), "significant_families": [f for f, v in sig.items() if v],
            "gap_to_oracle_points": None if not (o and orc) else 100 * (orc["success_rate"] - o["success_rate"]),
            "within_2_points_of_oracle": None if not (o and orc) else 100 * (orc["success_rate"] - o["success_rate"]) <= 2,
            "perturbed_drop_points": None if not (o and p) else 100 * (o["success_rate"] - p["success_rate"]),
            "perturbed_within_3_points": None if not (o and p) else 100 * (o["success_rate"] - p["success_rate"]) <= 3,
        }
    return out
