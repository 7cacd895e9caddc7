"""``moira bench server --fleet``: a fleet as it really is, against a real ``moira serve`` process.

Robots that think: each executes its chunk (``chunk`` actions at ``rate_hz``, 160 ms for 8 at 50 Hz)
before asking again, with jittered think times and start times, never in lock-step; plus idle
connections, a robot that sends a new prompt at the length limit on every request, and robots on a
remote expert that answers after ``remote_delay_s`` or never. One server process serves the
scenarios in turn (the built-in Meta-World pool plus one remote expert, ``far``, served by a stub
openpi server in this process):

* ``alone`` — one thinking robot (``solo_factor`` times longer, for enough samples of its p99);
* ``idle`` — the same robot with ``idle`` connections open that never send (likewise);
* ``fleet`` — ``robots`` thinking robots;
* ``group`` — ``group`` thinking robots, the baseline of:
* ``group+big-prompts`` — the same robots and one sending a new prompt at the limit, back to back;
* ``group+slow-remote`` — the same robots and ``remote_robots`` on ``far``, which answers after
  ``remote_delay_s``;
* ``group+hung-remote`` — the same, ``far`` never answering (its robots fail at its deadline and
  retry on a new connection).

Per scenario: p50 / p99 / max latency (send → reply, at the robot) of the well-behaved robots, their
errors and cross-talk (every reply checked against its own expert's action computed through the
engine), and the offenders' own figures apart. Then the batch-invariant option's cost: steps/s of
``invariant_clients`` lock-step robots against a server with and without ``--batch-invariant``
(rounds alternating, median).

Targets (issue 18): ``idle`` p50 ≤ ``alone`` p50 + 0.5 ms; ``fleet`` p99 ≤ 3 × ``alone`` p99;
each ``group+X`` p99 ≤ 1.5 × ``group`` p99; no cross-talk; no error of a well-behaved robot.
"""

from __future__ import annotations

import asyncio
import os
import platform
import tempfile
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from moira.errors import InputError
from moira.provenance import git_revision, load_average
from moira.types import OBS_PROMPT, OBS_STATE

__all__ = ["FleetConfig", "markdown_table", "plot_latencies", "run_fleet_bench"]

Progress = Callable[[str], None]

#: The remote expert's id, and what its robots ask for.
REMOTE_ID = "far"
REMOTE_TASK = "water the plants in the greenhouse"


@dataclass(frozen=True)
class FleetConfig:
    """What ``moira bench server --fleet`` runs."""

    pool: str = "metaworld"
    regime: str = "multi-lora"
    # Thinking robots in the ``fleet`` scenario, and in the ``group`` the offenders join.
    robots: int = 32
    group: int = 8
    # Actions executed per chunk, at this control rate: a robot asks again chunk / rate_hz later.
    chunk: int = 8
    rate_hz: float = 50.0
    # Think times and start offsets vary by up to this fraction of the think time.
    jitter: float = 0.25
    # Seconds each scenario runs in all, split over ``rounds`` rounds that alternate over the
    # scenarios (so the machine's other load falls on them alike); figures pool the rounds.
    duration_s: float = 15.0
    rounds: int = 3
    # The one-robot scenarios (``alone``, ``idle``) run this many times longer: one robot makes ~6
    # requests a second, and their p99 is a denominator of the targets (15 s would give ~90 samples,
    # a p99 that is nearly the maximum).
    solo_factor: int = 4
    # Idle connections in the ``idle`` scenario.
    idle: int = 8
    # Robots on the remote expert, its reply delay in the slow scenario, and its deadline.
    remote_robots: int = 2
    remote_delay_s: float = 1.0
    remote_timeout_s: float = 2.0
    # The server's prompt limit: the big-prompt robot sends prompts of exactly this length.
    max_prompt_chars: int = 4096
    # Lock-step robots and steps per round of the batch-invariance cost phase (0 robots: skipped).
    invariant_clients: int = 32
    invariant_steps: int = 100
    invariant_rounds: int = 3
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("robots", "group", "chunk", "remote_robots", "max_prompt_chars", "invariant_steps", "invariant_rounds",
                     "rounds", "solo_factor"):
            if getattr(self, name) < 1:
                raise InputError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.rate_hz <= 0 or self.duration_s <= 0 or self.remote_delay_s < 0 or self.remote_timeout_s <= 0:
            raise InputError("rate_hz, duration_s and remote_timeout_s must be positive and remote_delay_s >= 0")
        if not 0 <= self.jitter < 1 or self.idle < 0 or self.invariant_clients < 0:
            raise InputError(f"jitter must be in [0, 1) and idle, invariant_clients >= 0, got {self.jitter}, "
                             f"{self.idle}, {self.invariant_clients}")

    @property
    def think_s(self) -> float:
        return self.chunk / self.rate_hz


# -- the pool -----------------------------------------------------------------------------------------
def fleet_pool_file(pool: Any, remote_url: str, timeout_s: float, folder: Path) -> Path:
    """``pool`` with absolute paths and one more expert, ``far``, served by the server at ``remote_url``;
    written as ``folder/pool.yaml``."""
    import yaml

    data = pool.to_dict()
    if pool.root is not None:
        bb = data.get("backbone") or {}
        if bb.get("path"):
            bb["path"] = str(pool.root / bb["path"])
        for e in data["experts"]:
            if e.get("adapter"):
                e["adapter"]["path"] = str(pool.root / e["adapter"]["path"])
    data["name"] = f"{pool.name}-fleet"
    data["experts"].append({
        "id": REMOTE_ID, "name": "Remote gardener",
        "descriptions": {"simple": "waters the plants in the greenhouse", "abstract": "tends living things"},
        "examples": [{"instruction": REMOTE_TASK, "task": "water-plants"}], "tasks": ["water-plants"],
        "policy": {"kind": "remote", "url": remote_url, "timeout_s": timeout_s},
    })
    path = folder / "pool.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


# -- robots -------------------------------------------------------------------------------------------
@dataclass
class _Log:
    rows: list[dict[str, Any]]
    errors: list[str]


async def _robot(port: int, prompt: str | Callable[[], str], cfg: FleetConfig, rng: np.random.Generator, stop_at: float,
                 log: _Log, think: bool = True, reconnect: bool = False) -> None:
    """Send observations until ``stop_at``: think between requests (or not), keep every reply."""
    from websockets.asyncio.client import connect

    from moira import wire

    await asyncio.sleep(rng.uniform(0, cfg.think_s))  # arrivals jittered, not in lock-step
    while time.perf_counter() < stop_at:
        try:
            async with connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None) as ws:
                wire.unpackb(await ws.recv(), max_bytes=None)
                while time.perf_counter() < stop_at:
                    text = prompt() if callable(prompt) else prompt
                    state = rng.uniform(-1, 1, size=39).astype(np.float32)
                    frame = wire.packb({OBS_STATE: state, OBS_PROMPT: text})
                    t0 = time.perf_counter()
                    await ws.send(frame)
                    raw = await ws.recv()
                    dt = (time.perf_counter() - t0) * 1e3
                    if isinstance(raw, str):
                        log.errors.append(raw[:200])
                        break  # the server closes after an error text: a new connection
                    log.rows.append({"ms": dt, "prompt": text, "state": state, "raw": raw})
                    if think:
                        await asyncio.sleep(cfg.think_s * (1 + rng.uniform(-cfg.jitter, cfg.jitter)))
        except Exception as err:  # noqa: BLE001 - counted, then (for offenders) a new connection
            log.errors.append(f"{type(err).__name__}: {err}"[:200])
        if not reconnect:
            return
        await asyncio.sleep(cfg.think_s)  # a robot whose request failed waits a chunk's time before it tries again


async def _idle(port: int, stop_at: float) -> None:
    from websockets.asyncio.client import connect

    async with connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None) as ws:
        await ws.recv()
        await asyncio.sleep(max(0.0, stop_at - time.perf_counter()))


def _big_prompt(limit: int) -> Callable[[], str]:
    base = "push the puck to the goal "

    def make() -> str:
        text = f"{base}{uuid.uuid4().hex} "
        words = "please carefully now " * (limit // 20 + 1)
        return (text + words)[:limit].rstrip() or base.strip()

    return make


async def _scenario(port: int, cfg: FleetConfig, well: list[str], logs: dict[str, _Log], idle: int = 0, big: bool = False,
                    remote: bool = False, seed: int = 0) -> None:
    solo = len(well) == 1 and not big and not remote
    stop_at = time.perf_counter() + cfg.duration_s / cfg.rounds * (cfg.solo_factor if solo else 1)
    tasks = [asyncio.create_task(_robot(port, p, cfg, np.random.default_rng([cfg.seed, seed, i]), stop_at, logs["well"]))
             for i, p in enumerate(well)]
    tasks += [asyncio.create_task(_idle(port, stop_at)) for _ in range(idle)]
    if big:
        tasks.append(asyncio.create_task(_robot(port, _big_prompt(cfg.max_prompt_chars), cfg,
                                                np.random.default_rng([cfg.seed, seed, 999]), stop_at, logs["offender"],
                                                think=False, reconnect=True)))
    if remote:
        tasks += [asyncio.create_task(_robot(port, REMOTE_TASK, cfg, np.random.default_rng([cfg.seed, seed, 500 + i]),
                                             stop_at, logs["offender"], reconnect=True))
                  for i in range(cfg.remote_robots)]
    await asyncio.gather(*tasks, return_exceptions=True)


def _stats(log: _Log) -> dict[str, Any]:
    ms = np.asarray([r["ms"] for r in log.rows]) if log.rows else np.zeros(0)
    return {"n": int(ms.size), "errors": len(log.errors), "error_examples": sorted(set(log.errors))[:3],
            "p50_ms": float(np.percentile(ms, 50)) if ms.size else None,
            "p99_ms": float(np.percentile(ms, 99)) if ms.size else None,
            "max_ms": float(ms.max()) if ms.size else None}


def _decoded(log: _Log) -> list[dict[str, Any]]:
    from moira import wire

    out = []
    for r in log.rows:
        reply = wire.unpackb(r["raw"], max_bytes=None)
        out.append({"prompt": r["prompt"], "state": r["state"], "expert": reply["expert"],
                    "actions": np.asarray(reply["actions"])})
    return out


# -- the batch-invariance cost ---------------------------------------------------------------------------
def _invariance_cost(cfg: FleetConfig, pool: Any, texts: list[str], say: Progress) -> dict[str, Any] | None:
    if not cfg.invariant_clients:
        return None
    from moira.benchmarks.server_bench import _run, _server_phase
    from moira.server.process import ServerProcess

    n = cfg.invariant_clients
    rng = np.random.default_rng([cfg.seed, 7])
    states = rng.uniform(-1, 1, size=(n, 1, cfg.invariant_steps, 39)).astype(np.float32)
    prompts = [[texts[c % len(texts)]] for c in range(n)]
    base = ["--pool", cfg.pool, "--regime", cfg.regime, "--max-batch", str(max(n, 1))]
    rates: dict[str, list[float]] = {"off": [], "on": []}
    with ServerProcess(base) as off, ServerProcess([*base, "--batch-invariant"]) as on:
        for srv in (off, on):  # warm-up, untimed
            _run(_server_phase(srv.port, states[:, :, :5], prompts))
        for rnd in range(cfg.invariant_rounds):
            for name, srv in (("off", off), ("on", on)):
                rows, wall, errors = _run(_server_phase(srv.port, states, prompts))
                rates[name].append(len(rows) / wall if wall > 0 and not errors else 0.0)
            say(f"  batch-invariance round {rnd + 1}/{cfg.invariant_rounds}: off {rates['off'][-1]:.0f} steps/s, "
                f"on {rates['on'][-1]:.0f} steps/s")
    off_rate, on_rate = float(np.median(rates["off"])), float(np.median(rates["on"]))
    return {"clients": n, "steps_per_round": n * cfg.invariant_steps, "steps_per_s_off": off_rate,
            "steps_per_s_on": on_rate, "rounds_off": rates["off"], "rounds_on": rates["on"],
            "on_over_off": on_rate / off_rate if off_rate else None}


# -- the benchmark ----------------------------------------------------------------------------------------
def run_fleet_bench(cfg: FleetConfig, progress: Progress | None = None, keep_latencies: bool = True) -> dict[str, Any]:
    """Every scenario against one ``moira serve`` process; one JSON-ready object."""
    import torch

    from moira.benchmarks.server_bench import _run, cross_talk
    from moira.engine import Engine, backend_for_pool
    from moira.experts import load_pool
    from moira.routers import make_router
    from moira.server.process import ServerProcess
    from moira.testing.remote import StubRemote

    say = progress or (lambda msg: None)
    t_start = time.perf_counter()
    load_start = load_average(2)
    base_pool = load_pool(cfg.pool)
    texts = [ex.instruction for e in base_pool for ex in e.examples]
    if len(texts) < cfg.robots:
        texts = (texts * (cfg.robots // max(len(texts), 1) + 1))
    if not texts:
        raise InputError(f"pool {base_pool.name!r} has no example instructions to drive robots with")
    rng = np.random.default_rng(cfg.seed)
    order = rng.permutation(len(texts))
    prompts = [texts[i] for i in order]
    probe_backend = backend_for_pool(base_pool, regime=cfg.regime, bare_expert=None)
    stub = StubRemote(horizon=probe_backend.horizon, action_dim=probe_backend.action_dim, delay_s=cfg.remote_delay_s)
    probe_backend.close()
    scenarios: dict[str, Any] = {}
    latencies: dict[str, list[float]] = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            pool_file = fleet_pool_file(base_pool, stub.url, cfg.remote_timeout_s, Path(tmp))
            pool = load_pool(str(pool_file))
            args = ["--pool", str(pool_file), "--regime", cfg.regime, "--max-prompt-chars", str(cfg.max_prompt_chars)]
            say(f"starting moira serve {' '.join(args)}")
            with ServerProcess(args) as server:
                engine = Engine(make_router(None, pool), backend_for_pool(pool, regime=cfg.regime, bare_expert=None))
                plan = [
                    ("alone", dict(well=prompts[:1])),
                    ("idle", dict(well=prompts[:1], idle=cfg.idle)),
                    ("fleet", dict(well=prompts[:cfg.robots])),
                    ("group", dict(well=prompts[:cfg.group])),
                    ("group+big-prompts", dict(well=prompts[:cfg.group], big=True)),
                    ("group+slow-remote", dict(well=prompts[:cfg.group], remote=True)),
                    ("group+hung-remote", dict(well=prompts[:cfg.group], remote=True)),
                ]
                # Warm-up, untimed: every robot's instruction routed once (the route cache then answers
                # episode starts, as for a fleet that repeats its instructions) and every adapter used.
                warm = FleetConfig(**{**asdict(cfg), "duration_s": 3.0, "rounds": 1})
                _run(_scenario(server.port, warm, prompts[:cfg.robots], {"well": _Log([], []), "offender": _Log([], [])}))
                logs = {name: {"well": _Log([], []), "offender": _Log([], [])} for name, _ in plan}
                for rnd in range(cfg.rounds):
                    for k, (name, kw) in enumerate(plan):
                        stub.delay_s = None if name == "group+hung-remote" else cfg.remote_delay_s
                        say(f"round {rnd + 1}/{cfg.rounds}: scenario {name} ({cfg.duration_s / cfg.rounds:g} s)")
                        _run(_scenario(server.port, cfg, logs=logs[name], seed=rnd * 100 + k, **kw))
                for name, kw in plan:
                    well, off = _stats(logs[name]["well"]), _stats(logs[name]["offender"])
                    rows = logs[name]["well"].rows
                    xt, worst = cross_talk(engine, _decoded(logs[name]["well"])) if rows else (0, 0.0)
                    well.update(cross_talk=xt, max_abs_diff_from_direct=worst)
                    scenarios[name] = {"well_behaved": well, "offenders": off, "robots": len(kw["well"]),
                                       "idle": kw.get("idle", 0)}
                    latencies[name] = [r["ms"] for r in rows]
                    say(f"{name}: well-behaved p50 {well['p50_ms'] or float('nan'):.2f} ms, p99 {well['p99_ms'] or float('nan'):.2f} ms, "
                        f"max {well['max_ms'] or float('nan'):.1f} ms, {well['n']} replies, {well['errors']} errors, "
                        f"cross-talk {xt}; offenders {off['n']} replies, {off['errors']} errors")
                engine.backend.close()
                alive, banner = server.alive, server.banner
            say("batch-invariance cost")
            invariance = _invariance_cost(cfg, base_pool, prompts, say)
    finally:
        stub.stop()
    summary = summarise(scenarios, alive)
    out = {
        "benchmark": "server-fleet",
        "config": asdict(cfg),
        "git_revision": git_revision(short=True),
        "environment": {
            "python": platform.python_version(), "platform": platform.platform(), "cpu_count": os.cpu_count(),
            "torch": torch.__version__, "MOIRA_NUM_THREADS": os.environ.get("MOIRA_NUM_THREADS"),
            "loadavg_start": load_start, "loadavg_end": load_average(2),
            "transport": "websocket on 127.0.0.1; robots: asyncio in the benchmark's process; server: its own process; "
                         "remote expert: a stub openpi server in the benchmark's process",
        },
        "server_banner": banner,
        "scenarios": scenarios,
        "batch_invariance": invariance,
        "summary": summary,
        "targets": check_targets(summary),
        "wall_s": time.perf_counter() - t_start,
    }
    if keep_latencies:
        out["latencies_ms"] = latencies
    return out


def summarise(scenarios: dict[str, Any], alive: bool) -> dict[str, Any]:
    def p(name: str, key: str) -> float | None:
        return (scenarios.get(name) or {}).get("well_behaved", {}).get(key)

    out: dict[str, Any] = {"server_alive": alive}
    if p("alone", "p50_ms") is not None and p("idle", "p50_ms") is not None:
        out["idle_p50_minus_alone_ms"] = p("idle", "p50_ms") - p("alone", "p50_ms")
    if p("alone", "p99_ms") and p("fleet", "p99_ms") is not None:
        out["fleet_p99_over_alone"] = p("fleet", "p99_ms") / p("alone", "p99_ms")
    for off in ("big-prompts", "slow-remote", "hung-remote"):
        if p("group", "p99_ms") and p(f"group+{off}", "p99_ms") is not None:
            out[f"{off}_p99_over_group"] = p(f"group+{off}", "p99_ms") / p("group", "p99_ms")
    out["cross_talk"] = sum(s["well_behaved"]["cross_talk"] for s in scenarios.values())
    out["well_behaved_errors"] = sum(s["well_behaved"]["errors"] for s in scenarios.values())
    return out


def check_targets(summary: dict[str, Any]) -> dict[str, Any]:
    def t(key: str, goal: str, ok: Callable[[float], bool]) -> dict[str, Any]:
        v = summary.get(key)
        return {"value": v, "target": goal, "met": None if v is None else bool(ok(v))}

    out = {
        "idle_p50_minus_alone_ms": t("idle_p50_minus_alone_ms", "<= 0.5 ms", lambda v: v <= 0.5),
        "fleet_p99_over_alone": t("fleet_p99_over_alone", "<= 3", lambda v: v <= 3.0),
    }
    for off in ("big-prompts", "slow-remote", "hung-remote"):
        out[f"{off}_p99_over_group"] = t(f"{off}_p99_over_group", "<= 1.5", lambda v: v <= 1.5)
    out["cross_talk"] = t("cross_talk", "0", lambda v: v == 0)
    out["well_behaved_errors"] = t("well_behaved_errors", "0", lambda v: v == 0)
    out["server_alive"] = {"value": summary["server_alive"], "target": "alive", "met": bool(summary["server_alive"])}
    return out


def markdown_table(result: dict[str, Any]) -> str:
    from moira.benchmarks.server_bench import fmt as f, targets_markdown

    lines = ["| scenario | robots | p50 ms | p99 ms | max ms | replies | errors | cross-talk | offenders: replies / errors |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for name, s in result["scenarios"].items():
        w, o = s["well_behaved"], s["offenders"]
        who = f"{s['robots']}" + (f" + {s['idle']} idle" if s["idle"] else "")
        lines.append(f"| {name} | {who} | {f(w['p50_ms'])} | {f(w['p99_ms'])} | {f(w['max_ms'], 1)} | {w['n']} | "
                     f"{w['errors']} | {w['cross_talk']} | {o['n']} / {o['errors']} |")
    inv = result.get("batch_invariance")
    if inv:
        lines += ["", f"batch-invariant: {inv['steps_per_s_on']:.0f} steps/s against {inv['steps_per_s_off']:.0f} "
                      f"({inv['clients']} lock-step robots; ratio {f(inv['on_over_off'])})"]
    lines += ["", *targets_markdown(result["targets"])]
    return "\n".join(lines)


def plot_latencies(result: dict[str, Any], path: str | Path) -> None:
    """The well-behaved robots' latency distribution per scenario (CDFs, log scale) as a PNG."""
    from moira.benchmarks.plotting import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.8))
    for name, ms in (result.get("latencies_ms") or {}).items():
        if not ms:
            continue
        x = np.sort(np.asarray(ms))
        ax.plot(x, np.arange(1, x.size + 1) / x.size, label=f"{name} (p99 {np.percentile(x, 99):.1f} ms)")
    ax.set_xscale("log")
    ax.set_xlabel("latency of a well-behaved robot's request, ms (send → reply)")
    ax.set_ylabel("share of requests")
    ax.set_title(f"moira serve under a fleet ({result['config']['pool']}, git {result['git_revision']})")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    save_figure(fig, path)
