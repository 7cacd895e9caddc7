"""``moira bench server``: a real ``moira serve`` process under N concurrent loopback robots.

For each number of clients N, N websocket clients (asyncio, one process) run ``episodes`` episodes
of ``steps`` steps each, every client with its own instructions (so a batch mixes experts and every
new episode is routed; the instructions repeat over rounds, so with the route cache on (the
default, as in ``moira serve``) only an instruction's first episode runs the router, and every round
after the first, hence the median of 3 rounds, answers every episode start from the cache;
``route_cache=0`` routes every episode). Measured per N:

* server: p50 / p99 step latency (send → reply, at the client), steps per second over the phase
  (from the common start to the last client's last reply; the clients encode their frames before it
  and decode the replies after it, so the figure is the server's and not the load generator's)
  (median over ``rounds`` rounds that alternate over the client counts), and the server's mean batch
  size (from its ``/metrics``: requests over engine batches);
* direct: the same observations through the same kind of engine in this process, N episodes per
  ``engine.infer`` call (what a caller gets without the network), in the same run;
* cross-talk: every reply is checked against the action its own expert computes directly for its own
  observation (one-query engine episodes with that expert fixed) and against the expert routing picks;
  any mismatch counts;
* crashes: connection errors, error replies, or a server process that died;
* CPU: what the server process and the clients spent per step (``/proc``), which the machine's other
  load does not change the way it changes the wall-clock figures.

Targets: at 1 client the server's p50 is within 2 ms of the direct p50; 32 clients get at least 6x
the steps per second of 1 client; no cross-talk; no crash.
"""

from __future__ import annotations

import asyncio
import os
import platform
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from moira.errors import InputError
from moira.provenance import git_revision, load_average
from moira.types import OBS_PROMPT, OBS_STATE

__all__ = ["BenchConfig", "check_targets", "cross_talk", "markdown_table", "run_server_bench"]

Progress = Callable[[str], None]


@dataclass(frozen=True)
class BenchConfig:
    """What ``moira bench server`` runs."""

    # Numbers of concurrent clients, one phase each.
    clients: tuple[int, ...] = (1, 8, 32)
    # Steps (chunk requests) per episode: a Meta-World episode is 500 env steps, 125 chunks of 4 actions.
    steps: int = 125
    # Episodes per client; each takes the client's next instruction (a re-route on the server).
    episodes: int = 2
    pool: str = "metaworld"
    regime: str = "multi-lora"
    # The server's batch window (ms; 0: continuous batching, the default).
    batch_window_ms: float = 0.0
    # Rounds over all client counts (alternating); steps per second is the median over rounds.
    rounds: int = 3
    # The server's route cache (``moira serve --route-cache``; the in-process engine gets the same):
    # the instructions repeat over rounds, as a fleet's do, so rounds after the first hit it. 0: every
    # episode is routed from scratch.
    route_cache: int = 4096
    # Untimed steps before the phases (both paths), so lazy initialisation is not measured.
    warmup_steps: int = 30
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.clients or min(self.clients) < 1:
            raise InputError(f"clients must be positive whole numbers, got {self.clients}")
        if self.route_cache < 0:
            raise InputError(f"route_cache must be 0 (off) or a number of instructions, got {self.route_cache}")
        if self.steps < 1 or self.episodes < 1 or self.rounds < 1:
            raise InputError(f"steps, episodes and rounds must be at least 1, got {self.steps}, {self.episodes} "
                             f"and {self.rounds}")


# -- workload ----------------------------------------------------------------------------------------
def _instructions(pool: Any) -> list[tuple[str, str]]:
    """(instruction, labelled expert) over every example of the pool, experts interleaved."""
    per = [[(ex.instruction, e.id) for ex in e.examples] for e in pool]
    out: list[tuple[str, str]] = []
    for i in range(max((len(p) for p in per), default=0)):
        out += [p[i] for p in per if i < len(p)]
    if not out:
        raise InputError(f"pool {pool.name!r} has no example instructions to drive clients with")
    return out


def _states(cfg: BenchConfig, n: int, dim: int) -> np.ndarray:
    """(n clients, episodes, steps, dim) float32 observations, reproducible."""
    rng = np.random.default_rng([cfg.seed, n])
    return rng.uniform(-1, 1, size=(n, cfg.episodes, cfg.steps, dim)).astype(np.float32)


def _prompts(cfg: BenchConfig, n: int, texts: list[tuple[str, str]]) -> list[list[str]]:
    return [[texts[(c * cfg.episodes + k) % len(texts)][0] for k in range(cfg.episodes)] for c in range(n)]


def _run(coro: Any) -> Any:
    """Run the clients on uvloop where it is installed (as the server does), else on asyncio's loop."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(coro)
    return uvloop.run(coro)


def _pct(xs: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


# -- the two paths -----------------------------------------------------------------------------------
async def _client(port: int, c: int, states: np.ndarray, prompts: list[str], go: asyncio.Event,
                  ready: Callable[[], None]) -> tuple[list[dict[str, Any]], float]:
    from websockets.asyncio.client import connect

    from moira import wire

    # The load generator's own work stays out of the timed loop: frames are encoded before it and
    # replies decoded after it (every reply is still checked, below and in ``cross_talk``).
    frames = [[wire.packb({OBS_STATE: states[k, s], OBS_PROMPT: prompt}) for s in range(states.shape[1])]
              for k, prompt in enumerate(prompts)]
    raw_replies = []
    async with connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None) as ws:
        wire.unpackb(await ws.recv(), max_bytes=None)
        ready()
        await go.wait()
        for k, episode in enumerate(frames):
            for s, frame in enumerate(episode):
                t0 = time.perf_counter()
                await ws.send(frame)
                raw = await ws.recv()
                dt = (time.perf_counter() - t0) * 1e3
                if isinstance(raw, str):
                    raise RuntimeError(f"client {c}: the server answered {raw!r}")
                raw_replies.append((k, s, dt, raw))
        done = time.perf_counter()
    out = []
    for k, s, dt, raw in raw_replies:
        r = wire.unpackb(raw, max_bytes=None)
        out.append({"c": c, "k": k, "s": s, "ms": dt, "expert": r["expert"],
                    "actions": np.asarray(r["actions"]), "batch": r["server_timing"]["batch_size"]})
    return out, done


async def _server_phase(port: int, states: np.ndarray, prompts: list[list[str]]) -> tuple[list[dict[str, Any]], float, int]:
    n = states.shape[0]
    go = asyncio.Event()
    connected = 0

    def ready() -> None:
        nonlocal connected
        connected += 1
        if connected == n:
            go.set()

    tasks = [asyncio.create_task(_client(port, c, states[c], prompts[c], go, ready)) for c in range(n)]
    await go.wait()
    t0 = time.perf_counter()
    done = await asyncio.gather(*tasks, return_exceptions=True)
    t_last = t0
    rows, errors = [], 0
    for d in done:
        if isinstance(d, BaseException):
            errors += 1
        else:
            rows += d[0]
            t_last = max(t_last, d[1])
    # The phase ends with the last client's last reply (decoding afterwards is not timed).
    return rows, (t_last if not errors else time.perf_counter()) - t0, errors


def _direct_phase(engine: Any, states: np.ndarray, prompts: list[list[str]]) -> tuple[list[float], float]:
    n, episodes, steps, _ = states.shape
    lat = []
    ids = [f"direct-{c}" for c in range(n)]
    t_all = time.perf_counter()
    for k in range(episodes):
        for s in range(steps):
            reqs = {ids[c]: {OBS_STATE: states[c, k, s], OBS_PROMPT: prompts[c][k]} for c in range(n)}
            t0 = time.perf_counter()
            engine.infer(reqs)
            lat.append((time.perf_counter() - t0) * 1e3)
    wall = time.perf_counter() - t_all
    for e in ids:
        engine.end(e)
    return lat, wall


def _cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system) a process has used so far (Linux ``/proc``; None elsewhere)."""
    try:
        fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


_SCRAPED = ("moira_batch_size_sum", "moira_batch_size_count", "moira_route_cache_hits_total",
            "moira_route_cache_misses_total")


def _scrape(port: int) -> tuple[float, float, float, float]:
    """The server's counters: (sum of batch sizes, number of batches, route cache hits, misses)."""
    import httpx

    text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=10).text
    vals = []
    for key in _SCRAPED:
        m = re.search(rf"^{key} (\S+)$", text, re.M)
        vals.append(float(m.group(1)) if m else 0.0)
    return tuple(vals)  # type: ignore[return-value]


# Largest difference between a reply and its own expert's direct action that is still the same action.
# Batches of different sizes and compositions round differently (float32 matmuls, and MiniLM's
# padding when the prompt embeddings were first computed in another batch): ~1e-6. Another expert's
# or another robot's action differs by ~0.1.
_ATOL = 1e-3


def cross_talk(engine: Any, replies: list[dict[str, Any]]) -> tuple[int, float]:
    """Replies that differ from their own expert's direct action on their own observation, and the
    largest difference seen among the replies of the right expert.

    Args:
        engine: an engine over the server's pool (its router and backend give the reference).
        replies: each ``{"prompt", "state", "expert", "actions"}``: what a robot sent and got.
    """
    from moira.benchmarks.metaworld_eval import predict_chunks

    from moira.engine import Engine

    texts = sorted({r["prompt"] for r in replies})
    # The engine's decisions (routing plus its fallback rule), routed now: not read from its route
    # cache, which is the same code as the server's, so a wrong cached decision would agree with itself.
    fresh = Engine(engine.router, engine.backend, fallback=engine.fallback, validate=False)
    want = {p: d.expert_id for p, d in zip(texts, fresh.route(texts), strict=True)}
    bad, worst = 0, 0.0
    by_expert: dict[str, list[dict[str, Any]]] = {}
    for r in replies:
        if r["expert"] != want[r["prompt"]]:
            bad += 1
            continue
        by_expert.setdefault(r["expert"], []).append(r)
    for expert, rs in by_expert.items():
        for i in range(0, len(rs), 256):
            part = rs[i:i + 256]
            # Through the engine, as one-query episodes with the expert fixed (no routing, no server).
            ref = predict_chunks(engine, np.stack([r["state"] for r in part]), [r["prompt"] for r in part],
                                 [expert] * len(part))
            for r, a in zip(part, ref, strict=True):
                if r["actions"].shape != a.shape:
                    bad += 1
                    continue
                diff = float(np.max(np.abs(r["actions"] - a))) if a.size else 0.0
                worst = max(worst, diff)
                if diff > _ATOL:
                    bad += 1
    return bad, worst


# -- the benchmark -----------------------------------------------------------------------------------
def run_server_bench(cfg: BenchConfig, progress: Progress | None = None) -> dict[str, Any]:
    """Run every phase; one JSON-ready object (``config``, ``rows``, ``summary``, ``targets``, ...)."""
    import torch

    from moira.engine import Engine, backend_for_pool
    from moira.experts import load_pool
    from moira.routers import make_router
    from moira.server.process import ServerProcess

    say = progress or (lambda msg: None)
    t_start = time.perf_counter()
    load_start = load_average(2)
    pool = load_pool(cfg.pool)
    texts = _instructions(pool)
    args = ["--pool", cfg.pool, "--regime", cfg.regime, "--batch-window-ms", str(cfg.batch_window_ms),
            "--max-batch", str(max(max(cfg.clients), 1)), "--route-cache", str(cfg.route_cache)]
    say(f"starting moira serve {' '.join(args)}")
    with ServerProcess(args) as server:
        say(f"server on port {server.port}; loading the in-process engine")
        backend = backend_for_pool(pool, regime=cfg.regime, bare_expert=None)
        engine = Engine(make_router(None, pool), backend, route_cache=cfg.route_cache)
        dim = int(backend.observation_spec()[OBS_STATE]["shape"][0])
        # warm-up, untimed
        w = _states(BenchConfig(clients=(1,), steps=cfg.warmup_steps, episodes=1, seed=cfg.seed + 1), 1, dim)
        wp = [[texts[0][0]]]
        _direct_phase(engine, w, wp)
        _run(_server_phase(server.port, w, wp))
        acc: dict[int, dict[str, Any]] = {n: {"s_lat": [], "s_rate": [], "d_lat": [], "d_rate": [], "b_sum": 0.0,
                                              "b_n": 0.0, "hits": 0.0, "misses": 0.0, "xt": 0, "worst": 0.0, "errors": 0, "replies": 0,
                                              "server_cpu_s": 0.0, "client_cpu_s": 0.0}
                                          for n in cfg.clients}
        # Rounds alternate over the client counts, so load from elsewhere on the machine hits them alike;
        # steps per second is the median over rounds.
        for rnd in range(cfg.rounds):
            for n in cfg.clients:
                a = acc[n]
                states, prompts = _states(cfg, n, dim), _prompts(cfg, n, texts)
                say(f"round {rnd + 1}/{cfg.rounds}, {n} client(s): {cfg.episodes} episode(s) x {cfg.steps} steps each")
                d_lat, d_wall = _direct_phase(engine, states, prompts)
                b0 = _scrape(server.port)
                cpu0, mine0 = _cpu_s(server.proc.pid), time.process_time()
                s_rows, s_wall, errors = _run(_server_phase(server.port, states, prompts))
                cpu1, mine1 = _cpu_s(server.proc.pid), time.process_time()
                b1 = _scrape(server.port)
                if cpu0 is not None and cpu1 is not None:
                    a["server_cpu_s"] += cpu1 - cpu0
                a["client_cpu_s"] += mine1 - mine0
                total = n * cfg.episodes * cfg.steps
                for r in s_rows:
                    r["prompt"], r["state"] = prompts[r["c"]][r["k"]], states[r["c"], r["k"], r["s"]]
                xt, worst = cross_talk(engine, s_rows)
                a["s_lat"] += [r["ms"] for r in s_rows]
                a["s_rate"].append(len(s_rows) / s_wall if s_wall > 0 else 0.0)
                a["d_lat"] += d_lat
                a["d_rate"].append(total / d_wall)
                a["b_sum"] += b1[0] - b0[0]
                a["b_n"] += b1[1] - b0[1]
                a["hits"] += b1[2] - b0[2]
                a["misses"] += b1[3] - b0[3]
                a["xt"] += xt
                a["worst"] = max(a["worst"], worst)
                a["errors"] += errors + (total - len(s_rows) if not errors else 0)
                a["replies"] += len(s_rows)
                say(f"  server p50 {_pct(a['s_lat'][-len(s_rows):], 50) if s_rows else float('nan'):.2f} ms, "
                    f"{a['s_rate'][-1]:.0f} steps/s; direct p50 {_pct(d_lat, 50):.2f} ms, {a['d_rate'][-1]:.0f} steps/s; "
                    f"cross-talk {xt}")
        rows = []
        for n in cfg.clients:
            a = acc[n]
            rows.append({
                "clients": n,
                "steps": n * cfg.episodes * cfg.steps * cfg.rounds,
                "server": {
                    "p50_ms": _pct(a["s_lat"], 50) if a["s_lat"] else None,
                    "p99_ms": _pct(a["s_lat"], 99) if a["s_lat"] else None,
                    "steps_per_s": float(np.median(a["s_rate"])),
                    "steps_per_s_rounds": a["s_rate"],
                    "mean_batch_size": a["b_sum"] / a["b_n"] if a["b_n"] else None,
                    # Instructions the server answered from its route cache, and ones it routed.
                    "route_cache_hits": int(a["hits"]), "route_cache_misses": int(a["misses"]),
                    "replies": a["replies"],
                    # CPU the server process and the clients spent per step: what the machine's load
                    # does not change (wall-clock figures above swing with it).
                    "server_cpu_us_per_step": a["server_cpu_s"] / a["replies"] * 1e6 if a["replies"] else None,
                    "client_cpu_us_per_step": a["client_cpu_s"] / a["replies"] * 1e6 if a["replies"] else None,
                },
                "direct": {
                    "p50_ms": _pct(a["d_lat"], 50), "p99_ms": _pct(a["d_lat"], 99),
                    "steps_per_s": float(np.median(a["d_rate"])), "steps_per_s_rounds": a["d_rate"],
                },
                "cross_talk": a["xt"],
                "max_abs_diff_from_direct": a["worst"],
                "errors": a["errors"],
            })
        alive = server.alive
        banner = server.banner
    summary = summarise(rows, alive)
    return {
        "benchmark": "server",
        "config": asdict(cfg),
        "git_revision": git_revision(short=True),
        "environment": {
            "python": platform.python_version(), "platform": platform.platform(), "cpu_count": os.cpu_count(),
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "MOIRA_NUM_THREADS": os.environ.get("MOIRA_NUM_THREADS"),
            # The machine's 1/5/15-minute load averages: other work on it moves the wall-clock figures.
            "loadavg_start": load_start, "loadavg_end": load_average(2),
            "transport": "websocket on 127.0.0.1; clients: asyncio in the benchmark's process; server: its own process",
        },
        "server_banner": banner,
        "rows": rows,
        "summary": summary,
        "targets": check_targets(summary),
        "wall_s": time.perf_counter() - t_start,
    }


def summarise(rows: list[dict[str, Any]], server_alive: bool) -> dict[str, Any]:
    by = {r["clients"]: r for r in rows}
    one, many = by.get(1), by.get(max(by)) if by else None
    out: dict[str, Any] = {
        "cross_talk": sum(r["cross_talk"] for r in rows),
        "crashes": sum(r["errors"] for r in rows) + (0 if server_alive else 1),
        "server_alive": server_alive,
    }
    if one:
        out["one_client_server_p50_ms"] = one["server"]["p50_ms"]
        out["one_client_direct_p50_ms"] = one["direct"]["p50_ms"]
        out["one_client_overhead_ms"] = (one["server"]["p50_ms"] or 0) - one["direct"]["p50_ms"]
        out["one_client_server_cpu_us_per_step"] = one["server"].get("server_cpu_us_per_step")
    if one and many and many is not one and one["server"]["steps_per_s"]:
        out["max_clients"] = many["clients"]
        out["throughput_ratio"] = many["server"]["steps_per_s"] / one["server"]["steps_per_s"]
        out["max_clients_mean_batch_size"] = many["server"]["mean_batch_size"]
        out["max_clients_server_cpu_us_per_step"] = many["server"].get("server_cpu_us_per_step")
    return out


def check_targets(summary: dict[str, Any]) -> dict[str, Any]:
    """Each acceptance target with its value and whether it is met (None: not measured)."""

    def t(value: Any, goal: str, ok: bool | None) -> dict[str, Any]:
        return {"value": value, "target": goal, "met": ok if value is not None else None}

    ovh = summary.get("one_client_overhead_ms")
    ratio = summary.get("throughput_ratio")
    return {
        "one_client_overhead_ms": t(ovh, "<= 2 ms (server p50 - direct p50, 1 client)", ovh is not None and ovh <= 2.0),
        "throughput_ratio": t(ratio, f">= 6 (steps/s at {summary.get('max_clients', 32)} clients over 1)",
                              ratio is not None and ratio >= 6.0),
        "cross_talk": t(summary["cross_talk"], "0", summary["cross_talk"] == 0),
        "crashes": t(summary["crashes"], "0", summary["crashes"] == 0),
    }


def fmt(v: Any, nd: int = 2) -> str:
    """A figure for a Markdown table ("—" when not measured)."""
    return "—" if v is None else f"{v:.{nd}f}"


def targets_markdown(targets: dict[str, Any], nd: int = 2) -> list[str]:
    """The lines of a benchmark's target table (value, goal, met / missed / not measured)."""
    lines = ["| target | value | goal | met |", "|---|---:|---|---|"]
    for k, t in targets.items():
        mark = {True: "met", False: "**missed**", None: "not measured"}[t["met"]]
        v = t["value"]
        lines.append(f"| {k} | {fmt(v, nd) if isinstance(v, float) else v} | {t['target']} | {mark} |")
    return lines


def markdown_table(result: dict[str, Any]) -> str:
    """The rows and targets as Markdown (for the README)."""
    f = fmt
    lines = ["| clients | server p50 ms | server p99 ms | server steps/s | mean batch | server CPU µs/step | "
             "direct p50 ms | direct p99 ms | direct steps/s | cross-talk | errors |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in result["rows"]:
        s, d = r["server"], r["direct"]
        lines.append(f"| {r['clients']} | {f(s['p50_ms'])} | {f(s['p99_ms'])} | {f(s['steps_per_s'], 0)} | "
                     f"{f(s['mean_batch_size'], 1)} | {f(s.get('server_cpu_us_per_step'), 0)} | {f(d['p50_ms'])} | "
                     f"{f(d['p99_ms'])} | {f(d['steps_per_s'], 0)} | {r['cross_talk']} | {r['errors']} |")
    lines += ["", *targets_markdown(result["targets"])]
    return "\n".join(lines)
