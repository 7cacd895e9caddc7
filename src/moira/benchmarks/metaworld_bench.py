"""`moira bench metaworld`: the paper's experiment on Meta-World, end to end, in one self-describing run.

Every training seed is a pool folder (the shipped seed-0 pool, or one written by `moira train
metaworld --seed N --held-out fold:N --baselines compute,params`). For each pool and condition —
``original`` (trained tasks, the catalogue instruction), ``perturbed`` (trained tasks, hand-written
rephrasings), ``held_out`` (the pool's held-out tasks) and ``held_out_perturbed`` (their rephrasings)
— every method runs the same seeded (task, start state) episodes. The rephrased conditions use the
test half of the rephrasings (``moira.tasks.splits``); the dev half is for tuning:

* ``backbone``: the thin pretrained backbone, no adapter;
* ``joint``: the joint generalist adapter (as many steps as *one* specialist);
* ``joint-compute``: a joint adapter with as many steps as the specialists together (when trained);
* ``joint-params``: a joint adapter with as many LoRA parameters as the specialists together;
* ``oracle``: the specialist of the task's family, chosen by ground truth (the routing ceiling);
* ``moira/<router>``: the specialist the router picks from the instruction alone; ``-loo`` routers
  route with the task's own example instructions hidden (otherwise routing the original
  instruction over the examples is a lookup of the same string).

The design is paired, so the statistics are paired (``metaworld_analysis``): exact McNemar and a
task-stratified Cochran-Mantel-Haenszel test, Holm's correction across families, bootstrap intervals
over training seeds and tasks, every figure as mean ± sd over seeds. Episodes run in worker
processes, one (pool, task) unit at a time, each unit batched the same way whatever the number of
workers, so results do not depend on it. Open-loop action MSE (GR1 protocol) runs on scripted
demonstrations recorded on the evaluation configurations (never trained on). Output:
``results.json``, ``report.md`` and PNG charts.

Usage::

    from moira.benchmarks.metaworld_bench import run_bench
    results = run_bench("standard", out="runs/mw-standard")
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from moira.benchmarks.metaworld_eval import ClosedLoop, EpisodeJob, LeaveTaskOut, predict_chunks
from moira.benchmarks.routing_eval import metrics
from moira.engine import BACKBONE_EXPERT, Engine, backend_for_pool
from moira.errors import InputError, UnknownNameError
from moira.experts import ExpertPool, load_pool
from moira.provenance import git_revision, load_average
from moira.tasks.metaworld import families, metaworld_tasks, task_by_id
from moira.tasks.splits import PARTS, rephrasings_by_task

CONDITIONS = ("original", "perturbed", "held_out", "held_out_perturbed")
TRAINED_CONDITIONS = ("original", "perturbed")
HELD_CONDITIONS = ("held_out", "held_out_perturbed")
# Method name → the expert-id suffix of a joint baseline (train.metaworld.BASELINE_IDS).
BASELINE_METHODS = {"joint-compute": "mw_generalist_compute", "joint-params": "mw_generalist_params"}

RouterSpec = tuple[str, tuple[tuple[str, Any], ...]]


@dataclass(frozen=True)
class BenchProfile:
    """How big a run is."""

    name: str
    # Trained tasks evaluated per family (None: all of them), spread over the family's catalogue
    # order; with several pools only tasks trained in every pool are eligible.
    tasks_per_family: int | None
    # Episodes (start states) per task, method and condition.
    episodes: int
    # Step cap per episode (500 is Meta-World's own).
    max_steps: int
    # Routers run closed-loop: (registered name, its config); ("leave_one_out", True) in the config
    # hides each task's own examples. Every one is also scored for F1.
    routers: tuple[RouterSpec, ...]
    # Demonstrations per task recorded on the evaluation seed for the open-loop MSE evaluation.
    offline_episodes: int
    # Execute this many actions of each chunk before re-planning.
    replan_every: int = 1
    # Evaluation seed: start states are configurations of this seed (recording seeds are 0-3).
    seed: int = 1000
    # Extra description kinds scored for routing F1 only (embedding router).
    f1_descriptions: tuple[str, ...] = ("simple", "abstract", "examples", "all")
    # One pool per training seed: a built-in pool name or a folder (relative to the working directory).
    pools: tuple[str, ...] = ("metaworld",)
    # Success is also reported within this many steps (the earlier profiles' cap).
    success_within: int = 150
    # Worker processes for the rollouts (each builds its own backend); results do not depend on it.
    workers: int = 2
    # Methods run in some conditions only: (method, its conditions); the others run in all. The
    # bare backbone is the floor, not a compared method; the parameter-matched joint is a control
    # of the main comparison, not of robustness to rephrasing.
    method_conditions: tuple[tuple[str, tuple[str, ...]], ...] = ()
    # Bootstrap replicates for the seed-and-task cluster intervals.
    bootstrap: int = 2000
    # Which half of the rephrasings the rephrased conditions use (``moira.tasks.splits``: dev, test
    # or all). Reports use the test half; the dev half is for tuning (the text-noise selection,
    # ``metaworld_noise``), so no published figure rests on strings a choice was made on.
    rephrasings: str = "test"
    # Methods run (empty: every method of the pool and every router); the text-noise selection
    # runs only the joint adapter and the oracle specialists.
    methods: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.max_steps < 1 or self.workers < 1:
            raise InputError(f"profile {self.name!r}: episodes, max_steps and workers must be >= 1")
        if self.rephrasings not in PARTS:
            raise InputError(f"profile {self.name!r}: rephrasings must be one of {list(PARTS)}, got {self.rephrasings!r}")
        if not self.pools:
            raise InputError(f"profile {self.name!r}: needs at least one pool")


def _loo(name: str, **cfg: Any) -> RouterSpec:
    return (name, tuple(sorted({**cfg, "leave_one_out": True}.items())))


_EX_LOO = _loo("embedding", descriptions="examples")
_SIMPLE = ("embedding", (("descriptions", "simple"),))
_ALL_LOO = _loo("embedding", descriptions="all")
# The LM routers: the prompt router's default, and the cascade (MiniLM over example instructions,
# leave-one-out, shortlists two specialists; the LM chooses between them over their simple descriptions).
_LM = (("prompt", ()), _loo("cascade", descriptions="simple", embedding_descriptions="examples", shortlist=2))
# Pools of training seeds 1-3 (own recording seed, rotated held-out fold, compute- and
# parameter-matched joint adapters), trained once by `scripts/train_metaworld_seeds.sh`.
SEED_POOLS = tuple(f"runs/pools/metaworld-s{s}" for s in (1, 2, 3))
PROFILES: dict[str, BenchProfile] = {
    # CI: the shipped pool, one trained and one held-out task per family, two episodes each, the
    # same code path as `standard` (worker processes, paired statistics); a few minutes on 2 cores.
    "smoke": BenchProfile("smoke", tasks_per_family=1, episodes=2, max_steps=500, routers=(_EX_LOO, _SIMPLE),
                          offline_episodes=1, bootstrap=200),
    # The published profile (README): 3 training seeds, 8 trained + 12 held-out tasks (rotated
    # folds), 20 start states each, 500-step cap, evaluation seed 2000, the test half of the
    # rephrasings (training seed 0, evaluation seed 1000 and the dev half were used to choose the
    # text noise: `metaworld_noise`). Evaluation only: the pools are trained beforehand.
    # Budget (measured ~580 env steps per CPU-second with the policy; ~250 steps per trained-task
    # episode, ~400 per held-out one at the 500 cap): ~7,000 distinct rollouts, ~2.1 M steps,
    # ~30 min on 2 uncontended cores.
    "standard": BenchProfile("standard", tasks_per_family=2, episodes=20, max_steps=500,
                             routers=(_EX_LOO, _SIMPLE, _ALL_LOO), offline_episodes=10, seed=2000, pools=SEED_POOLS,
                             method_conditions=(("backbone", ("original", "held_out")),
                                                ("joint-params", ("original", "held_out")))),
    # The earlier README profile: every task of the shipped pool, a handful of episodes.
    "quick": BenchProfile("quick", tasks_per_family=None, episodes=3, max_steps=500, routers=(_EX_LOO, _SIMPLE) + _LM,
                          offline_episodes=2),
    # Paper-sized: every task trained in all three seeds (38), 100 start states per task (past
    # Meta-World's 50 per seed), the LM routers too. Estimated ~120k rollouts, ~32 M env steps:
    # ~8-9 hours on 2 uncontended cores (not run here).
    "full": BenchProfile("full", tasks_per_family=None, episodes=100, max_steps=500,
                         routers=(_EX_LOO, _SIMPLE, _ALL_LOO) + _LM, offline_episodes=10, seed=2000, pools=SEED_POOLS),
}


def get_profile(name: str) -> BenchProfile:
    if name not in PROFILES:
        raise UnknownNameError("bench profile", name, PROFILES)
    return PROFILES[name]


def router_label(name: str, cfg: dict) -> str:
    base = f"{name}/{cfg['descriptions']}" if "descriptions" in cfg else name
    return base + ("-loo" if cfg.get("leave_one_out") else "")


def specialists_pool(pool: ExpertPool) -> ExpertPool:
    """The pool the router chooses from: the specialists (generalists are the fallback or baselines)."""
    return pool.with_experts([e for e in pool if "generalist" not in e.tags], name=f"{pool.name}-specialists")


def generalist_id(pool: ExpertPool) -> str:
    """The joint generalist (the one with the specialists' budget, not a matched baseline)."""
    ids = [e.id for e in pool if "generalist" in e.tags and "baseline" not in e.tags]
    if not ids:
        raise InputError(f"pool {pool.name!r} has no expert tagged 'generalist' (the joint baseline)")
    return ids[0]


def fixed_methods(pool: ExpertPool) -> dict[str, str | None]:
    """Method → the expert it serves (None: the oracle, chosen per task)."""
    out: dict[str, str | None] = {"backbone": BACKBONE_EXPERT, "joint": generalist_id(pool)}
    for m, eid in BASELINE_METHODS.items():
        if eid in pool:
            out[m] = eid
    out["oracle"] = None
    return out


def held_out_of(pool: ExpertPool) -> list[str]:
    """The pool's held-out tasks (listed by the specialists), in catalogue order."""
    held = {t for e in pool for t in e.held_out_tasks}
    return [t for ts in families().values() for t in ts if t in held]


def trained_of(pool: ExpertPool) -> set[str]:
    return {t for e in specialists_pool(pool) for t in e.tasks}


def eval_tasks(pools: list[ExpertPool], profile: BenchProfile) -> dict[str, list[str]]:
    """Family → the trained tasks evaluated: trained in every pool, spread evenly over the family."""
    common = set.intersection(*(trained_of(p) for p in pools))
    out = {}
    for fam, ts in families().items():
        ok = [t for t in ts if t in common]
        n = profile.tasks_per_family
        out[fam] = ok if n is None or n >= len(ok) else [ok[(k * len(ok)) // n] for k in range(n)]
    return out


@dataclass
class _Item:
    condition: str
    task: str
    family: str
    episode: int
    instruction: str


def build_items(pool: ExpertPool, profile: BenchProfile, trained: dict[str, list[str]] | None = None) -> list[_Item]:
    """The (condition, task, episode, instruction) grid every method runs on, for one pool.

    The rephrased conditions use the profile's half of the rephrasings (``rephrasings``: the test
    half in every published profile; with two rephrasings per task that is one per task). They
    cycle over episodes: episode ``k`` of a perturbed condition has the same start state as
    episode ``k`` of the original one (a paired drop).
    """
    catalogue = task_by_id()
    reph = rephrasings_by_task(metaworld_tasks(), profile.rephrasings)
    empty = sorted(t for t, r in reph.items() if not r)
    if empty:
        raise InputError(f"profile {profile.name!r}: no {profile.rephrasings} rephrasing of {empty}")
    fam_of = {t: f for f, ts in families().items() for t in ts}
    trained = trained if trained is not None else eval_tasks([pool], profile)
    items: list[_Item] = []
    for fam, ts in trained.items():
        for t in ts:
            info = catalogue[t]
            for k in range(profile.episodes):
                items.append(_Item("original", t, fam, k, info.instruction))
                items.append(_Item("perturbed", t, fam, k, reph[t][k % len(reph[t])]))
    for t in held_out_of(pool):
        info = catalogue[t]
        for k in range(profile.episodes):
            items.append(_Item("held_out", t, fam_of[t], k, info.instruction))
            items.append(_Item("held_out_perturbed", t, fam_of[t], k, reph[t][k % len(reph[t])]))
    return items


def instruction_tasks() -> dict[str, str]:
    """Every catalogue instruction and rephrasing → its task (for leave-one-out routing)."""
    out: dict[str, str] = {}
    for t in task_by_id().values():
        for s in (t.instruction, *t.perturbed):
            if out.setdefault(s, t.id) != t.id:
                raise InputError(f"instruction {s!r} belongs to two tasks ({out[s]}, {t.id})")
    return out


def make_routers(pool: ExpertPool, specs: list[tuple[str, dict]], encoder: Any = None) -> dict[str, Any]:
    """Label → router over the pool's specialists (leave-one-out ones wrapped in ``LeaveTaskOut``)."""
    from moira.routers.base import make_router

    spool = specialists_pool(pool)
    task_of = instruction_tasks()
    out = {}
    for name, cfg in specs:
        kw = {k: v for k, v in cfg.items() if k != "leave_one_out"}
        if encoder is not None and name in ("embedding", "cascade"):
            kw["encoder"] = encoder
        r = make_router(name, spool, **kw)
        out[router_label(name, cfg)] = LeaveTaskOut(r, task_of) if cfg.get("leave_one_out") else r
    return out


def routing_scores(decisions: dict[str, str], items: list[_Item], truth: dict[str, str], labels: list[str]) -> dict:
    """Macro-F1 / accuracy per condition over the distinct instructions of ``items``."""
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


# -- rollouts: one (pool, task) unit at a time, in this process or a worker ------------------------
EPISODE_COLUMNS = ("seed", "condition", "method", "task", "family", "episode", "expert", "abstained",
                   "success", "steps", "reused")
_CONTEXTS: dict[tuple, Any] = {}


@dataclass
class _Context:
    pool: ExpertPool
    engines: dict[str, Engine]
    experts: dict[str, str | None]


def _context(pool_ref: str, regime: str, prof: BenchProfile, encoder: Any = None) -> _Context:
    """This process's engines for one pool (built once per process: backend, routers, engines)."""
    key = (pool_ref, regime, prof.routers, prof.replan_every, id(encoder))
    if key not in _CONTEXTS:
        import torch

        torch.set_num_threads(1)
        if encoder is None:
            from moira.encoders import default_encoder

            encoder = default_encoder()
        pool = load_pool(pool_ref)
        joint = generalist_id(pool)
        backend = backend_for_pool(pool, regime=regime, encoder=encoder)
        routers = make_routers(pool, [(n, dict(c)) for n, c in prof.routers], encoder=encoder)
        fixed = Engine(next(iter(routers.values())), backend, replan_every=prof.replan_every, fallback=joint)
        experts = fixed_methods(pool)
        engines = {m: fixed for m in experts}
        for label, r in routers.items():
            experts[f"moira/{label}"] = None
            engines[f"moira/{label}"] = Engine(r, backend, replan_every=prof.replan_every, fallback=joint)
        _CONTEXTS[key] = _Context(pool, engines, experts)
    return _CONTEXTS[key]


def run_unit(pool_ref: str, seed_label: str, regime: str, prof: BenchProfile, items: list[_Item],
             encoder: Any = None) -> list[tuple]:
    """Every method on the episodes of one (pool, task): rows of ``EPISODE_COLUMNS``.

    A fresh ``ClosedLoop`` per unit and one batch per (method, unit): the unit's results are the
    same whichever process runs it and whatever ran before.
    """
    ctx = _context(pool_ref, regime, prof, encoder)
    loop = ClosedLoop(prof.seed, prof.max_steps, batch=max(1, len(items)))
    out = []
    for m, expert in ctx.experts.items():
        if prof.methods and m not in prof.methods:
            continue
        only = dict(prof.method_conditions).get(m)
        mine = [i for i in items if only is None or i.condition in only]
        if not mine:
            continue
        jobs = [EpisodeJob(i.task, i.instruction, ctx.pool.expert_for_task(i.task) if m == "oracle" else expert, i.episode)
                for i in mine]
        for i, res in zip(mine, loop.run(ctx.engines[m], jobs), strict=True):
            out.append((seed_label, i.condition, m, i.task, i.family, i.episode, res.expert,
                        bool(res.decision["abstained"]), bool(res.success), int(res.steps), bool(res.reused)))
    return out


def _unit_worker(args: tuple) -> tuple[int, list[tuple], float]:
    k, pool_ref, seed_label, regime, prof, items = args
    t0 = time.process_time()
    rows = run_unit(pool_ref, seed_label, regime, prof, items)
    return k, rows, time.process_time() - t0


def _record_worker(args: tuple) -> tuple[str, float]:
    folder, tasks, episodes, seed = args
    from moira.data.metaworld_record import RecordConfig, record_metaworld

    t0 = time.process_time()
    path, _ = record_metaworld(RecordConfig(out=folder, tasks=tuple(tasks), episodes_per_task=episodes, seed=seed,
                                            noise=0.0, max_steps=500), progress=False)
    return str(path), time.process_time() - t0


def run_bench(
    profile: str | BenchProfile = "smoke", out: str | Path | None = None, pool: str | ExpertPool | None = None,
    regime: str = "multi-lora", offline_dataset: str | Path | None = None, console: Any = None,
    progress: bool = True, encoder: Any = None, pools: list[str] | None = None, workers: int | None = None,
    command: str | None = None,
) -> dict:
    """Run the benchmark and write ``results.json``, ``report.md`` and charts to ``out``.

    Args:
        profile: ``smoke`` | ``standard`` | ``quick`` | ``full`` or a ``BenchProfile``.
        out: output folder (None: nothing written).
        pool: one pool name or folder instead of the profile's pools.
        regime: serving regime for the adapters.
        offline_dataset: a LeRobot dataset for open-loop MSE (default: record one on the evaluation seed).
        encoder: a text encoder object (tests); forces one process (objects do not cross processes).
        pools: pool names or folders, one per training seed, instead of the profile's.
        workers: worker processes instead of the profile's.
        command: the command line to record in the results and the report (the CLI passes its own).
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from moira.benchmarks.metaworld_analysis import analyse

    import torch

    # One intra-op thread per process: batches are small and the machine is shared.
    torch.set_num_threads(1)
    t_start, load_start = time.perf_counter(), load_average()
    # The revision the run starts from (others may commit while a long run goes on).
    revision = git_revision()
    prof = get_profile(profile) if isinstance(profile, str) else profile
    if isinstance(pool, ExpertPool):
        raise InputError("run_bench takes pool names or folders (worker processes load them), not pool objects")
    refs = list(pools) if pools else ([pool] if pool else list(prof.pools))
    prof = replace(prof, pools=tuple(str(r) for r in refs), workers=workers or prof.workers)
    n_workers = 1 if encoder is not None else prof.workers
    console = console or Console(stderr=True)
    loaded = [load_pool(r) for r in refs]
    labels = [f"s{_train_seed(p)}" for p in loaded]
    if len(set(labels)) != len(labels):
        labels = [f"{lab}#{k}" for k, lab in enumerate(labels)]
    trained = eval_tasks(loaded, prof)
    per_pool_items = [build_items(p, prof, trained) for p in loaded]

    # -- routing F1, per training seed (examples differ with the fold) -----------------------------
    timing: dict[str, float] = {}
    t0 = time.perf_counter()
    wanted = [(n, dict(c)) for n, c in prof.routers]
    scored = list(wanted) + [("embedding", {"descriptions": d}) for d in prof.f1_descriptions
                             if ("embedding", {"descriptions": d}) not in wanted]
    if encoder is None:
        from moira.encoders import default_encoder

        f1_encoder = default_encoder()
    else:
        f1_encoder = encoder
    routing: dict[str, dict[str, dict]] = {}
    for lab, p, items in zip(labels, loaded, per_pool_items, strict=True):
        truth = {i.task: p.expert_for_task(i.task) for i in items}
        texts = sorted({i.instruction for i in items})
        for label, r in make_routers(p, scored, encoder=f1_encoder).items():
            decisions = r.route_batch(texts)
            res = routing_scores({s: d.predicted_id for s, d in zip(texts, decisions, strict=True)}, items, truth,
                                 specialists_pool(p).ids)
            res["latency_ms_p50"] = float(np.median([d.latency_ms for d in decisions]))
            routing.setdefault(label, {})[lab] = res
    timing["routing_s"] = time.perf_counter() - t0

    # -- closed loop: (pool, task) units over worker processes -------------------------------------
    units = []
    for ref, lab, items in zip(refs, labels, per_pool_items, strict=True):
        by_task: dict[str, list[_Item]] = {}
        for i in items:
            by_task.setdefault(i.task, []).append(i)
        for t, its in by_task.items():
            units.append((str(ref), lab, its))
    # Held-out units first (more failures run to the cap): the slowest units start early.
    order = sorted(range(len(units)), key=lambda k: (units[k][2][0].condition not in HELD_CONDITIONS, k))
    all_tasks = sorted({t for ts in trained.values() for t in ts} | {t for p in loaded for t in held_out_of(p)})
    rows_by_unit: dict[int, list[tuple]] = {}
    cpu_s = 0.0
    t0 = time.perf_counter()
    offline_path: str | None = str(offline_dataset) if offline_dataset is not None else None
    record_args = None
    if offline_path is None:
        import tempfile

        folder = Path(out) / "offline_data" if out is not None else Path(tempfile.mkdtemp(prefix="moira-mw-offline-"))
        record_args = (str(folder), all_tasks, prof.offline_episodes, prof.seed)
    total = sum(len(u[2]) for u in units)
    with Progress(TextColumn("[bold]rollouts[/] (episode grid items)"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console, disable=not progress) as bar:
        job = bar.add_task("", total=total)
        if n_workers == 1:
            if record_args is not None:
                offline_path, c = _record_worker(record_args)
                cpu_s += c
            for k in order:
                ref, lab, its = units[k]
                c0 = time.process_time()
                rows_by_unit[k] = run_unit(ref, lab, regime, prof, its, encoder=encoder)
                cpu_s += time.process_time() - c0
                bar.advance(job, len(its))
        else:
            import multiprocessing as mp

            # spawn: each worker imports torch afresh (forking a process with torch threads can hang).
            with mp.get_context("spawn").Pool(n_workers) as workers_pool:
                rec = workers_pool.apply_async(_record_worker, (record_args,)) if record_args is not None else None
                args = [(k, units[k][0], units[k][1], regime, prof, units[k][2]) for k in order]
                for k, rows, c in workers_pool.imap_unordered(_unit_worker, args, chunksize=1):
                    rows_by_unit[k] = rows
                    cpu_s += c
                    bar.advance(job, len(units[k][2]))
                if rec is not None:
                    offline_path, c = rec.get()
                    cpu_s += c
    timing["rollouts_s"] = time.perf_counter() - t0
    timing["rollouts_cpu_s"] = cpu_s
    episodes = [r for k in range(len(units)) for r in rows_by_unit[k]]

    # -- offline (GR1 protocol), per training seed -------------------------------------------------
    t0 = time.perf_counter()
    offline = run_offline(refs, labels, loaded, prof, regime, offline_path, trained, encoder)  # type: ignore[arg-type]
    timing["offline_s"] = time.perf_counter() - t0

    methods = list(dict.fromkeys(r[2] for r in episodes))
    budget = sample_budget(loaded, labels, methods, trained)
    results: dict[str, Any] = {
        "benchmark": "metaworld",
        "config": {"profile": asdict(prof), "pools": [str(r) for r in refs], "seeds": labels,
                   "pool_fingerprints": {lab: p.fingerprint() for lab, p in zip(labels, loaded, strict=True)},
                   "held_out": {lab: held_out_of(p) for lab, p in zip(labels, loaded, strict=True)},
                   "trained_tasks": trained, "regime": regime, "methods": methods, "workers": n_workers,
                   "note": "every method runs through the episode engine; identical (task, instruction, expert, "
                           "episode) rollouts are simulated once per (pool, task) unit and shared"},
        "git_revision": revision,
        **({"command": command} if command else {}),
        "machine": {"python": platform.python_version(), "platform": platform.platform(), "cpus": os.cpu_count(),
                    "loadavg_start": load_start},
        "timing": timing,
        "episodes_simulated": sum(1 for r in episodes if not r[-1]),
        "episodes": {"columns": list(EPISODE_COLUMNS), "rows": [list(r) for r in episodes]},
        "routing": routing,
        "budget": budget,
        "offline": offline,
    }
    results.update(analyse(results))
    results["machine"]["loadavg_end"] = load_average()
    timing["total_s"] = time.perf_counter() - t_start
    if out is not None:
        from moira.benchmarks.metaworld_report import write_report

        write_report(results, Path(out))
    return results


def _train_seed(pool: ExpertPool) -> int:
    return int((pool.manifest.meta or {}).get("train_config", {}).get("seed", 0))


def sample_budget(pools: list[ExpertPool], labels: list[str], methods: list[str], trained: dict[str, list[str]]) -> dict:
    """Per method: adapter steps, LoRA rank and parameters, and training samples per evaluated task.

    Samples are the expected draws from a task's demonstrations (steps x batch x the task's share
    of the adapter's frames), as training recorded them; pools trained before that record fall
    back to steps x batch / tasks.
    """
    tasks = [t for ts in trained.values() for t in ts]
    out: dict[str, dict] = {}
    for m in methods:
        per_seed = []
        for p in pools:
            cfg = (p.manifest.meta or {}).get("train_config", {})
            batch = int(cfg.get("batch_size", 256))
            bb = (p.manifest.meta or {}).get("backbone_samples_per_task") or {}
            bb_steps = int(cfg.get("backbone_steps", 0))
            n_bb = len((p.manifest.meta or {}).get("backbone_tasks", [])) or 1
            rows = []
            for t in tasks:
                eid = (p.expert_for_task(t) if m == "oracle" or m.startswith("moira/") else
                       None if m == "backbone" else fixed_methods(p)[m])
                b_samples = float(bb.get(t, bb_steps * batch / n_bb))
                if eid is None:
                    rows.append((0, 0, 0.0, b_samples))
                    continue
                e = p[eid]
                meta = e.meta or {}
                ts = list(e.tasks) or list(meta.get("trained_tasks", []))
                spt = (meta.get("samples_per_task") or {}).get(t, int(meta.get("steps", 0)) * batch / max(1, len(ts)))
                rows.append((int(meta.get("steps", 0)), _lora_params(p, eid), float(spt), b_samples))
            per_seed.append(rows)
        arr = np.asarray(per_seed, dtype=np.float64)  # (seeds, tasks, 4)
        routed = m == "oracle" or m.startswith("moira/")
        out[m] = {"adapter_steps": float(arr[..., 0].mean()), "lora_params": float(arr[..., 1].mean()),
                  "adapter_samples_per_task": float(arr[..., 2].mean()), "backbone_samples_per_task": float(arr[..., 3].mean()),
                  "note": "one specialist per episode; the pool holds one per family" if routed else ""}
    return out


def _lora_params(pool: ExpertPool, expert_id: str) -> int:
    path = pool.adapter_path(expert_id)
    if path is None:
        return 0
    from safetensors import safe_open

    with safe_open(str(path / "adapter_model.safetensors"), framework="np") as f:
        return int(sum(int(np.prod(f.get_slice(k).get_shape())) for k in f.keys()))


def run_offline(refs: list[str], labels: list[str], pools: list[ExpertPool], prof: BenchProfile, regime: str,
                dataset: str, trained: dict[str, list[str]], encoder: Any = None) -> dict:
    """Open-loop MSE of every method per training seed on a scripted demonstration set recorded on the
    evaluation configurations (never trained on): per-episode values, trained and held-out tasks apart."""
    from moira.benchmarks.metaworld_offline import episode_mse
    from moira.data.lerobot import read_lerobot

    data = read_lerobot(dataset)
    env_of = instruction_tasks()
    eps = [(env_of.get(ep.task, ep.task), ep) for ep in data.episodes()]
    trained_set = {t for ts in trained.values() for t in ts}
    rows = []  # (seed, split, method, task, index, mse)
    horizon = None
    for ref, lab, p in zip(refs, labels, pools, strict=True):
        ctx = _context(str(ref), regime, prof, encoder)
        fixed = ctx.engines["backbone"]
        horizon = fixed.backend.horizon
        held = set(held_out_of(p))
        mine = [(t, ep) for t, ep in eps if t in held or t in trained_set]
        texts = sorted({ep.task for _, ep in mine})
        table: dict[str, dict[str, str]] = {}
        for m, e in ctx.experts.items():
            if m.startswith("moira/"):
                table[m] = {s: d.expert_id for s, d in zip(texts, ctx.engines[m].route(texts), strict=True)}
        count: dict[str, int] = {}
        for t, ep in mine:
            k = count.get(t, 0)
            count[t] = k + 1
            split = "held_out" if t in held else "trained"
            for m, e in ctx.experts.items():
                expert = table[m][ep.task] if m in table else p.expert_for_task(t) if m == "oracle" else e
                mse = episode_mse(ep, lambda s, pr, ex: predict_chunks(fixed, s, pr, ex), expert, horizon)
                rows.append((lab, split, m, t, k, mse))
    return {"horizon": horizon, "dataset": str(dataset), "columns": ["seed", "split", "method", "task", "episode", "mse"],
            "rows": [list(r) for r in rows]}
