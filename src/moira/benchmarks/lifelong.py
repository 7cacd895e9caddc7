"""`moira bench lifelong`: Meta-World skill families arriving one per stage (LIBERO's lifelong protocol).

One *unit* is a (training seed, family order) pair. Its backbone is pretrained on the first stage's
family only (its demonstrations and state statistics), so every later stage's skill is new to
every method. Each stage then trains, for every method of ``moira.train.lifelong`` (SeqL, ER, EWC,
MTL, MoIRA), one adapter with ``checkpoints`` snapshots; stage 1 is the same training for all of
them (one shared adapter: a fresh adapter on one family, nothing to replay or protect yet).

Success is measured through the episode engine (``moira.engine.Engine`` driven by the Meta-World
``ClosedLoop``) on the same (task, start state) episodes for every method:

* ``c(i, i, e)``: each method's snapshot e on the stage's own family (its learning curve);
* the best snapshot ``e*_i`` (first maximum) is where the method stops (it continues from there)
  and where every earlier family is scored: ``c(i, j) = c(i, j, e*_i)`` (``lifelong_metrics``);
* **MoIRA** adds the stage's new adapter at ``e*`` (chosen on the new adapter's own curve: the
  oracle row) to a pool on disk with ``moira.experts.editing.add_expert`` (descriptions, example
  instructions, recalibrated abstention) and is scored through that pool's default router, loaded
  from disk like a user's pool; its curve routes the stage's instructions with the grown pool's
  router over each snapshot. Abstained episodes run the bare backbone (the engine's fallback).
  **MoIRA-oracle** runs the same adapters chosen by ground truth.

Rollouts are simulated once per distinct (task, instruction, weights, start state)
(``ClosedLoop``): the pool's old adapters never change, so an old family routed to its own expert
reuses its rollout, and MoIRA forgets only where routing changes. After every stage the pool's
default router is also scored (macro-F1, abstention) on every family so far: originals and the
test half of the rephrasings.

Units run in worker processes (spawn), one unit each; results do not depend on the worker count.
``moira.benchmarks.lifelong_report`` turns the results into statistics, ``report.md`` and charts.

Usage::

    from moira.benchmarks.lifelong import run_lifelong
    results = run_lifelong("smoke", out="runs/lifelong-smoke")
"""

from __future__ import annotations

import os
import platform
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from moira.errors import InputError, UnknownNameError
from moira.provenance import git_revision, load_average, sha256_file
from moira.train.lifelong import METHODS, LifelongTrainConfig

__all__ = ["EPISODE_COLUMNS", "LifelongProfile", "PROFILES", "get_profile", "run_lifelong", "stage_tasks"]

#: Per-episode record columns (``results["episodes"]``).
EPISODE_COLUMNS = ("seed", "order", "method", "stage", "checkpoint", "family", "task", "episode", "expert",
                   "abstained", "success", "steps")
#: The rows of the report: the methods and the oracle-routed MoIRA row.
ROWS = (*METHODS, "MoIRA-oracle")
#: The two family orders of the published profile: the catalogue's and its reverse.
ORDERS = (("articulate", "press", "grasp", "push"), ("push", "grasp", "press", "articulate"))


@dataclass(frozen=True)
class LifelongProfile:
    """How big a run is."""

    name: str
    # Training seeds; seed s also records its own demonstrations (recording seed s).
    seeds: tuple[int, ...]
    # Family orders, one unit per (seed, order).
    orders: tuple[tuple[str, ...], ...]
    # Tasks per family, spread evenly over the family's trained tasks in catalogue order.
    tasks_per_family: int
    # Demonstrations recorded per task (scripted expert, DART noise 0.1).
    demos: int
    # Start states per task, method and checkpoint (configurations of the evaluation seed).
    episodes: int
    # Step cap per episode (success within it).
    max_steps: int
    # The training recipe every method shares.
    train: LifelongTrainConfig = field(default_factory=LifelongTrainConfig)
    # Evaluation seed: start states never demonstrated (recording seeds are the training seeds).
    eval_seed: int = 2000
    # Calibration target of the MoIRA pool's abstention (split conformal needs >= 1/alpha - 1 texts;
    # stage 1's pool has 3 per task: its example with its task hidden, one dev rephrasing twice).
    alpha: float = 0.1
    # Worker processes (one unit each).
    workers: int = 2
    # Bootstrap replicates of the seed-and-task intervals.
    bootstrap: int = 2000
    # Environments stepped together in one engine batch. The environment pool keeps every instance it
    # made, per task (~22 MB each): with 128 a worker held ~500 of them (11 GB); 32 keeps it near 3 GB.
    batch: int = 32

    def __post_init__(self) -> None:
        from moira.tasks.metaworld import families

        fams = families()
        for order in self.orders:
            bad = [f for f in order if f not in fams]
            if bad or len(set(order)) != len(order) or len(order) < 2:
                raise InputError(f"profile {self.name!r}: an order is two or more distinct families of {sorted(fams)}, "
                                 f"got {list(order)}")
        if len({frozenset(o) for o in self.orders}) != 1:
            raise InputError(f"profile {self.name!r}: every order must hold the same families")
        for k in ("tasks_per_family", "demos", "episodes", "max_steps", "workers", "batch"):
            if getattr(self, k) < 1:
                raise InputError(f"profile {self.name!r}: {k} must be >= 1, got {getattr(self, k)}")
        if not self.seeds:
            raise InputError(f"profile {self.name!r}: needs at least one seed")


PROFILES: dict[str, LifelongProfile] = {
    # CI: two families, one task each, both orders, one seed, tiny training; checks the whole path
    # (recording, training, add_expert, engine rollouts, metrics, statistics, report) in minutes.
    "smoke": LifelongProfile("smoke", seeds=(0,), orders=(("articulate", "press"), ("press", "articulate")),
                             tasks_per_family=1, demos=4, episodes=3, max_steps=150, alpha=0.25, workers=2,
                             bootstrap=200, batch=32,
                             train=LifelongTrainConfig(steps=150, checkpoints=3, backbone_steps=200, batch_size=128,
                                                       er_memories=100, fisher_batches=2)),
    # The published profile: 3 seeds x 2 orders, 4 families x 4 tasks, 5 start states per task and
    # checkpoint, 5 checkpoints per stage, 500 steps per stage. Budget measured on one unit (seed 1,
    # catalogue order, one process on the loaded machine): 2,080 simulated episodes and about 610
    # CPU-s per unit (~400 of them rollouts, ~190 training); 6 units + recording ~3,750 CPU-s, so
    # ~31 min on 2 idle cores, more when the machine is shared.
    "standard": LifelongProfile("standard", seeds=(1, 2, 3), orders=ORDERS, tasks_per_family=4, demos=10, episodes=5,
                                max_steps=200),
}


def get_profile(name: str) -> LifelongProfile:
    if name not in PROFILES:
        raise UnknownNameError("lifelong profile", name, PROFILES)
    return PROFILES[name]


def stage_tasks(families_: tuple[str, ...] | list[str], per_family: int) -> dict[str, list[str]]:
    """Family → its stage tasks: ``per_family`` trained (not held-out) tasks spread evenly over the
    family's catalogue order (the rule of the Meta-World benchmark's evaluated tasks)."""
    from moira.tasks.metaworld import families, held_out_tasks

    held = {t for ts in held_out_tasks().values() for t in ts}
    out = {}
    for f in families_:
        ok = [t for t in families()[f] if t not in held]
        out[f] = ok if per_family >= len(ok) else [ok[(k * len(ok)) // per_family] for k in range(per_family)]
    return out


def _expert_id(family: str) -> str:
    return f"ll_{family}"


# -- one unit -------------------------------------------------------------------------------------
@dataclass
class _Unit:
    """What one (seed, order) unit needs while it runs."""

    prof: LifelongProfile
    seed: int
    order: tuple[str, ...]
    work: Path
    encoder: Any
    tasks: dict[str, list[str]]
    rows: list[tuple] = field(default_factory=list)


def _fixed_engine(pool: Any, backend: Any, encoder: Any) -> Any:
    """An engine for episodes started with a given expert (its router is never asked)."""
    from moira.engine import Engine
    from moira.routers import make_router

    return Engine(make_router("embedding", pool, descriptions="simple", encoder=encoder), backend, replan_every=1)


def _eval_pool(unit: _Unit, adapters: dict[str, Path], backbone: Path) -> Any:
    """An in-memory pool serving these adapter folders on the unit's backbone (for one backend)."""
    from moira.experts import ExpertPool

    experts = [{"id": eid, "name": eid, "descriptions": {"simple": eid, "abstract": eid},
                "adapter": {"path": str(path)}} for eid, path in adapters.items()]
    return ExpertPool.from_dict({"name": "lifelong-eval", "backbone": {
        "kind": "metaworld-mlp", "path": str(backbone), "config": asdict(unit.prof.train.model)}, "experts": experts},
        root=unit.work, source="<lifelong-eval>")


def _jobs(unit: _Unit, family: str, expert: str | None) -> list[Any]:
    from moira.benchmarks.metaworld_eval import EpisodeJob
    from moira.tasks.metaworld import task_by_id

    cat = task_by_id()
    return [EpisodeJob(t, cat[t].instruction, expert, k) for t in unit.tasks[family] for k in range(unit.prof.episodes)]


def _record(unit: _Unit, method: str, stage: int, ckpt: int, family: str, results: list[Any]) -> list[float]:
    for r in results:
        unit.rows.append((unit.seed, "-".join(unit.order), method, stage, ckpt, family, r.job.task, r.job.episode,
                          r.expert, bool(r.decision["abstained"]), bool(r.success), int(r.steps)))
    return [float(r.success) for r in results]


def _write_first_pool(unit: _Unit, folder: Path, backbone: Path, family: str, adapter: Path) -> Any:
    """The MoIRA pool of stage 1: the backbone and the first family's expert, calibrated."""
    import yaml

    from moira.experts import load_pool
    from moira.routers import make_router
    from moira.routers.calibration import calibration_records, write_calibration
    from moira.train.metaworld import ROUTING

    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(backbone, folder / "backbone.safetensors")
    shutil.copytree(adapter, folder / "adapters" / _expert_id(family))
    manifest = {
        "name": f"lifelong-s{unit.seed}-{'-'.join(unit.order)}",
        "description": "Meta-World skill families added one per stage (moira bench lifelong)",
        "backbone": {"kind": "metaworld-mlp", "path": "backbone.safetensors",
                     "sha256": sha256_file(folder / "backbone.safetensors"), "config": asdict(unit.prof.train.model)},
        "routing": dict(ROUTING), "calibration": [], "experts": [_expert_entry(unit, family)],
    }
    manifest["experts"][0]["adapter"] = {
        "path": f"adapters/{_expert_id(family)}", "format": "peft",
        "sha256": sha256_file(folder / "adapters" / _expert_id(family) / "adapter_model.safetensors")}
    (folder / "pool.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False, width=120))
    pool = load_pool(folder)
    write_calibration(folder, calibration_records(make_router(None, pool, calibrated=False, encoder=unit.encoder),
                                                  alpha=unit.prof.alpha))
    return load_pool(folder)


def _expert_entry(unit: _Unit, family: str) -> dict[str, Any]:
    from moira.tasks.metaworld import task_by_id
    from moira.train.metaworld import DESCRIPTIONS

    cat = task_by_id()
    d = DESCRIPTIONS[family]
    return {"id": _expert_id(family), "name": d["name"], "descriptions": {"simple": d["simple"], "abstract": d["abstract"]},
            "examples": [{"instruction": cat[t].instruction, "task": t} for t in unit.tasks[family]],
            "tasks": list(unit.tasks[family])}


def _routing_rows(unit: _Unit, pool: Any, stage: int, families_so_far: list[str]) -> list[dict]:
    """The pool's default router on every family so far: originals and test-half rephrasings."""
    from moira.routers import make_router
    from moira.tasks.metaworld import metaworld_tasks, task_by_id
    from moira.tasks.splits import rephrasings_by_task

    cat = task_by_id()
    test = rephrasings_by_task(metaworld_tasks(), "test")
    router = make_router(None, pool, encoder=unit.encoder)
    rows = []
    for f in families_so_far:
        for t in unit.tasks[f]:
            for kind, texts in (("original", [cat[t].instruction]), ("rephrased", list(test[t]))):
                for text in texts:
                    rows.append({"family": f, "task": t, "kind": kind, "instruction": text, "expert": _expert_id(f)})
    decisions = router.route_batch([r["instruction"] for r in rows])
    for r, d in zip(rows, decisions, strict=True):
        r.update(stage=stage, predicted=d.predicted_id, abstained=bool(d.abstained),
                 correct=bool(d.predicted_id == r["expert"] and not d.abstained))
    return rows


def run_unit(prof: LifelongProfile, seed: int, order: tuple[str, ...], work: Path, data: Path,
             encoder: Any = None) -> dict:
    """Train and evaluate every method over one family order for one seed; the unit's raw records."""
    import torch

    from moira.benchmarks.metaworld_eval import ClosedLoop
    from moira.engine import BACKBONE_EXPERT, Engine, backend_for_pool
    from moira.experts import ExpertPool, load_pool
    from moira.experts.editing import add_expert
    from moira.policies.metaworld_mlp import TextCache, save_backbone
    from moira.routers import make_router
    from moira.train.lifelong import Learner, memory, pretrain_backbone
    from moira.train.metaworld import demos_by_task, make_samples

    torch.set_num_threads(1)
    if encoder is None:
        from moira.encoders import default_encoder

        encoder = default_encoder()
    cfg = prof.train
    # Absolute: the evaluation pools hold these paths and resolve relative ones against their own root.
    unit = _Unit(prof, seed, tuple(order), Path(work).resolve(), encoder, stage_tasks(order, prof.tasks_per_family))
    if unit.work.exists():
        shutil.rmtree(unit.work)
    unit.work.mkdir(parents=True)
    demos = demos_by_task(data)
    text = TextCache(encoder)
    eps = {f: [e for t in unit.tasks[f] for e in demos[t]] for f in order}
    c0, w0 = time.process_time(), time.perf_counter()
    backbone = pretrain_backbone(eps[order[0]], cfg, text, seed)
    bb_path = unit.work / "backbone.safetensors"
    save_backbone(backbone, bb_path)
    compute: dict[str, list[dict]] = {m: [] for m in ROWS}
    backbone_cost = {"steps": cfg.backbone_steps, "samples": cfg.backbone_steps * cfg.batch_size,
                     "cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - w0}
    samples = {f: make_samples(eps[f], cfg.model.horizon, text) for f in order}
    loop = ClosedLoop(seed=prof.eval_seed, max_steps=prof.max_steps, batch=prof.batch)
    learners: dict[str, Learner] = {}
    curves: dict[str, list[list[float]]] = {m: [] for m in ROWS}        # [stage][e] family success
    after: dict[str, dict[tuple[int, int], float]] = {m: {} for m in ROWS}
    best: dict[str, list[int]] = {m: [] for m in ROWS}
    routing: list[dict] = []
    pool_dir = unit.work / "pool"
    pool = None
    add_s: list[float] = []
    E = cfg.checkpoints
    for i, fam in enumerate(order):
        ck = unit.work / "ckpt" / f"k{i}"
        dirs: dict[str, list[Path]] = {}
        stats: dict[str, Any] = {}
        trained = ["shared"] if i == 0 else list(METHODS)
        for m in trained:
            dirs[m] = [ck / m / f"e{e}" for e in range(E)]
            s_seed = seed * 1000 + i * 10 + METHODS.index(m) if m != "shared" else seed * 1000
            if m == "shared" or m in ("MTL", "MoIRA"):
                lr = Learner.fresh(backbone, cfg, s_seed)
                if m == "MTL":
                    union = [e for f in order[: i + 1] for e in eps[f]]
                    st = lr.train_stage(make_samples(union, cfg.model.horizon, text), cfg, s_seed, dirs[m],
                                        steps=cfg.steps * (i + 1))
                else:
                    st = lr.train_stage(samples[fam], cfg, s_seed, dirs[m])
            else:
                lr = learners[m]
                replay = None
                if m == "ER":
                    old = [e for f in order[:i] for e in eps[f]]
                    mem = make_samples(old, cfg.model.horizon, text)
                    bounds = np.cumsum([0] + [sum(len(e.actions) for e in eps[f]) for f in order[:i]])
                    replay = memory(mem, [np.arange(bounds[k], bounds[k + 1]) for k in range(i)], cfg.er_memories,
                                    s_seed)
                st = lr.train_stage(samples[fam], cfg, s_seed, dirs[m], replay=replay, ewc=(m == "EWC"))
            learners[m] = lr
            stats[m] = asdict(st)
        # -- the stage's learning curves, every method's snapshots in one backend ------------------
        ids = {(m, e): f"{m}.k{i}.e{e}" for m in trained for e in range(E)}
        adapters = {ids[m, e]: dirs[m][e] for m in trained for e in range(E)}
        if pool is not None:
            adapters.update({eid: pool.adapter_path(eid) for eid in pool.ids})
        epool = _eval_pool(unit, adapters, bb_path)
        backend = backend_for_pool(epool, encoder=encoder)
        fixed = _fixed_engine(epool, backend, encoder)
        # One run for every snapshot: the engine serves them as one mixed-expert batch.
        tagged = [((m, e), j) for m in trained for e in range(E) for j in _jobs(unit, fam, ids[m, e])]
        res = loop.run(fixed, [j for _, j in tagged])
        for m in trained:
            for e in range(E):
                mine = [r for (tag, _), r in zip(tagged, res, strict=True) if tag == (m, e)]
                # MoIRA's snapshots run here as the oracle row; its routed curve comes below.
                label = "MoIRA-oracle" if m == "MoIRA" else m
                rows = _record(unit, label, i, e, fam, mine)
                for row in ([label] if m != "shared" else list(ROWS)):
                    if e == 0:
                        curves[row].append([])
                    curves[row][i].append(float(np.mean(rows)))
        if i > 0:
            curves["MoIRA"].append([float("nan")] * E)
        if i == 0:
            stats = {m: stats["shared"] for m in METHODS}
            for m in METHODS:
                learners[m] = learners["shared"] if m == "SeqL" else learners["shared"].copy()
            ids.update({(m, e): ids["shared", e] for m in METHODS for e in range(E)})
            dirs.update({m: dirs["shared"] for m in METHODS})
        # -- best checkpoints; MoIRA grows its pool on disk ----------------------------------------
        for m in METHODS:
            b = int(np.argmax(curves["MoIRA-oracle" if m == "MoIRA" else m][i]))
            best[m].append(b)
            if m != "MoIRA":
                learners[m].restore(b)
        best["MoIRA-oracle"].append(best["MoIRA"][i])
        b = best["MoIRA"][i]
        t0 = time.perf_counter()
        if i == 0:
            pool = _write_first_pool(unit, pool_dir, bb_path, fam, dirs["MoIRA"][b])
        else:
            entry = _expert_entry(unit, fam)
            pool = add_expert(pool_dir, entry["id"], description=entry["descriptions"]["simple"],
                              abstract=entry["descriptions"]["abstract"], examples=entry["examples"],
                              adapter=dirs["MoIRA"][b], name=entry["name"], tasks=entry["tasks"],
                              alpha=prof.alpha,
                              router_factory=lambda p: make_router(None, p, calibrated=False, encoder=encoder)).pool
        add_s.append(time.perf_counter() - t0)
        new_id = _expert_id(fam)
        if sha256_file(pool.adapter_path(new_id) / "adapter_model.safetensors") != \
                sha256_file(dirs["MoIRA"][b] / "adapter_model.safetensors"):
            raise RuntimeError(f"{new_id}: the pool's adapter is not the snapshot it was added from")
        loop.alias(new_id, ids["MoIRA", b])
        # -- MoIRA's routed curve: the grown pool's router over each snapshot of the new adapter ---
        for e in range(E):
            data_e = pool.to_dict()
            for x in data_e["experts"]:
                if x["id"] == new_id:
                    x["id"], x["adapter"] = ids["MoIRA", e], {"path": str(dirs["MoIRA"][e])}
            variant = ExpertPool.from_dict(data_e, root=pool.root, source=f"{pool.source} (snapshot {e})")
            eng = Engine(make_router(None, variant, encoder=encoder), backend, replan_every=1, fallback=BACKBONE_EXPERT)
            res = loop.run(eng, _jobs(unit, fam, None))
            curves["MoIRA"][i][e] = float(np.mean(_record(unit, "MoIRA", i, e, fam, res)))
        # -- earlier families at the best checkpoints ----------------------------------------------
        dpool = load_pool(pool_dir)
        dback = backend_for_pool(dpool, encoder=encoder)
        routed = Engine(make_router(None, dpool, encoder=encoder), dback, replan_every=1, fallback=BACKBONE_EXPERT)
        dfixed = _fixed_engine(dpool, dback, encoder)
        earlier = list(enumerate(order[:i]))
        tagged = [((m, j), job) for m in ("SeqL", "ER", "EWC", "MTL") for j, old in earlier
                  for job in _jobs(unit, old, ids[m, best[m][i]])]
        runs = [(fixed, tagged),
                (routed, [(("MoIRA", j), job) for j, old in earlier for job in _jobs(unit, old, None)]),
                (dfixed, [(("MoIRA-oracle", j), job) for j, old in earlier for job in _jobs(unit, old, _expert_id(old))])]
        for eng, tj in runs:
            if not tj:
                continue
            res = loop.run(eng, [job for _, job in tj])
            for m in dict.fromkeys(tag[0] for tag, _ in tj):
                for j, old in earlier:
                    mine = [r for (tag, _), r in zip(tj, res, strict=True) if tag == (m, j)]
                    after[m][i, j] = float(np.mean(_record(unit, m, i, best[m][i], old, mine)))
        routing += _routing_rows(unit, dpool, i, list(order[: i + 1]))
        for m in METHODS:
            st = dict(stats[m])
            if m == "EWC":
                c, n = learners[m].end_stage_ewc(samples[fam], cfg, seed * 1000 + i)
                st["cpu_s"] += c
                st["fisher_samples"] = n
            st["shared_stage"] = i == 0
            compute[m].append(st)
        compute["MoIRA-oracle"].append(dict(compute["MoIRA"][-1]))
        backend.close()
        dback.close()
    shutil.rmtree(unit.work / "ckpt", ignore_errors=True)
    return {"seed": seed, "order": "-".join(order), "families": list(order), "tasks": unit.tasks,
            "curves": curves, "after": {m: {f"{t},{k}": v for (t, k), v in a.items()} for m, a in after.items()},
            "best": best, "rows": unit.rows, "routing": routing, "compute": compute, "backbone": backbone_cost,
            "add_expert_s": add_s, "simulated_episodes": loop.simulated_episodes, "sim_s": loop.sim_seconds,
            "pool_fingerprint": load_pool(pool_dir).fingerprint()}


def _unit_worker(args: tuple) -> tuple[int, dict, float]:
    k, prof, seed, order, work, data, revision = args
    done = _finished(Path(work), prof, revision)
    if done is not None:  # a resumed run: this unit finished before, on the same code
        return k, done, float(done.get("cpu_s", 0.0))
    c0 = time.process_time()
    res = run_unit(prof, seed, order, Path(work), Path(data))
    res["cpu_s"] = time.process_time() - c0
    _save_finished(Path(work), prof, revision, res)
    return k, res, res["cpu_s"]


def _finished(work: Path, prof: LifelongProfile, revision: str) -> dict | None:
    """A unit's saved result when it was run with this profile at this git revision (else None)."""
    import json

    path = work.with_name(work.name + ".result.json")
    if not path.is_file():
        return None
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    same = saved.get("git_revision") == revision and saved.get("profile") == json.loads(json.dumps(asdict(prof)))
    return saved["result"] if same and revision != "unknown" else None


def _save_finished(work: Path, prof: LifelongProfile, revision: str, res: dict) -> None:
    import json

    path = work.with_name(work.name + ".result.json")
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"git_revision": revision, "profile": asdict(prof), "result": res}, default=str))
    tmp.replace(path)


def _record_worker(args: tuple) -> tuple[int, str, float]:
    seed, folder, tasks, demos = args
    from moira.data.metaworld_record import RecordConfig, record_metaworld

    if (Path(folder) / "meta" / "info.json").is_file():  # recorded by an earlier (resumed) run: same seed, same data
        return seed, str(folder), 0.0
    c0 = time.process_time()
    path, _ = record_metaworld(RecordConfig(out=folder, tasks=tuple(tasks), episodes_per_task=demos, seed=seed),
                               progress=False)
    return seed, str(path), time.process_time() - c0


def run_lifelong(profile: str | LifelongProfile = "smoke", out: str | Path | None = None, workers: int | None = None,
                 console: Any = None, progress: bool = True, command: str | None = None, encoder: Any = None) -> dict:
    """Run the lifelong benchmark; write ``results.json``, ``report.md`` and PNGs to ``out`` (when given).

    Args:
        profile: ``smoke`` | ``standard`` or a ``LifelongProfile``.
        out: output folder (demonstrations and per-unit work folders go under ``out/work``).
        workers: worker processes instead of the profile's (an ``encoder`` object forces one).
        command: the command line recorded in the results.
        encoder: a text encoder object (tests); runs every unit in this process.
    """
    import tempfile

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from moira.benchmarks.lifelong_report import analyse, write_report

    t_start, c_start, load_start = time.perf_counter(), time.process_time(), load_average()
    revision = git_revision()
    prof = get_profile(profile) if isinstance(profile, str) else profile
    prof = replace(prof, workers=workers or prof.workers)
    n_workers = 1 if encoder is not None else prof.workers
    console = console or Console(stderr=True)
    root = Path(out).resolve() / "work" if out is not None else Path(tempfile.mkdtemp(prefix="moira-lifelong-"))
    root.mkdir(parents=True, exist_ok=True)
    tasks = stage_tasks(prof.orders[0], prof.tasks_per_family)
    all_tasks = [t for f in prof.orders[0] for t in tasks[f]]
    rec_args = [(s, str(root / f"data-s{s}"), all_tasks, prof.demos) for s in prof.seeds]
    units = [(k, prof, s, o, str(root / f"s{s}-{'-'.join(o)}"), str(root / f"data-s{s}"), revision)
             for k, (s, o) in enumerate((s, o) for s in prof.seeds for o in prof.orders)]
    results: dict[int, dict] = {}
    cpu = {"record": 0.0, "units": 0.0}
    timing: dict[str, float] = {}
    with Progress(TextColumn("[bold]lifelong[/] {task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console, disable=not progress) as bar:
        jr = bar.add_task("recording demonstrations (seeds)", total=len(rec_args))
        ju = bar.add_task("units (seed x order): train every method, roll out, add experts", total=len(units))
        t0 = time.perf_counter()
        if n_workers == 1:
            for a in rec_args:
                cpu["record"] += _record_worker(a)[2]
                bar.advance(jr)
            timing["record_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            for k, p, s, o, w, d, _rev in units:
                c0 = time.process_time()
                results[k] = run_unit(p, s, o, Path(w), Path(d), encoder=encoder)
                cpu["units"] += time.process_time() - c0
                bar.advance(ju)
        else:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(n_workers) as wp:
                for _s, _p, c in wp.imap_unordered(_record_worker, rec_args):
                    cpu["record"] += c
                    bar.advance(jr)
                timing["record_s"] = time.perf_counter() - t0
                t0 = time.perf_counter()
                for k, res, c in wp.imap_unordered(_unit_worker, units, chunksize=1):
                    results[k] = res
                    cpu["units"] += c
                    bar.advance(ju)
        timing["units_s"] = time.perf_counter() - t0
    unit_list = [results[k] for k in range(len(units))]
    rows = [list(r) for u in unit_list for r in u["rows"]]
    for u in unit_list:
        del u["rows"]
    res: dict[str, Any] = {
        "benchmark": "lifelong",
        "git_revision": revision,
        **({"command": command} if command else {}),
        "config": {"profile": asdict(prof), "tasks": tasks, "methods": list(ROWS), "workers": n_workers,
                   "backbone": "pretrained on the first stage's family only (its demonstrations and state statistics)",
                   "checkpoints_per_stage": prof.train.checkpoints,
                   "note": "rollouts are simulated once per distinct (task, instruction, weights, start state); "
                           "the MoIRA pool's old adapters never change, so their rollouts are reused"},
        "machine": {"python": platform.python_version(), "platform": platform.platform(), "cpus": os.cpu_count(),
                    "loadavg_start": load_start},
        "episodes": {"columns": list(EPISODE_COLUMNS), "rows": rows},
        "units": unit_list,
    }
    res.update(analyse(res))
    timing["total_s"] = time.perf_counter() - t_start
    main_cpu = time.process_time() - c_start
    # In one process the main process's CPU time already holds the recording and the units.
    timing["cpu_s"] = {"record": cpu["record"], "units": cpu["units"], "main": main_cpu,
                       "total": main_cpu if n_workers == 1 else cpu["record"] + cpu["units"] + main_cpu}
    res["timing"] = timing
    res["machine"]["loadavg_end"] = load_average()
    # The time target (standard profile, this 2-core machine); other work on the machine moves it.
    res["acceptance"]["wall<=60 min"] = {"wall_s": float(timing["total_s"]), "limit_s": 3600.0,
                                         "met": timing["total_s"] <= 3600.0}
    if out is not None:
        write_report(res, Path(out))
    return res
