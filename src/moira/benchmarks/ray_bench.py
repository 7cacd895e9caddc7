"""``moira bench ray``: loopback robots against MoIRA on Ray Serve, beside the single-process server.

One local Ray cluster (in this process's machine; the robots are asyncio websocket clients in this
process, as in ``moira bench server``) serves the Meta-World pool with ``max_models_per_replica``
adapters per expert replica — fewer than the pool's experts, so one replica cannot hold them all —
first with 1 expert replica, then with 2. A single-process ``moira serve`` runs beside it, and the
rounds alternate between the two at each client count. Each robot asks for its own expert (robot
``c`` for expert ``c`` mod K), in lock-step episodes of ``steps`` chunk requests.

Per (server, expert replicas, clients): steps/s, p50 / p99 latency (send → reply), and, for Ray,
the share of requests that found their expert already loaded on the replica they reached (once
warm: counted after the warm-up) and the adapter loads per replica, from the ingress's ``/healthz``.

On one machine Ray is not expected to be faster: the figures say what the extra hop costs (target:
1-robot p50 ≤ single-process p50 + 5 ms) and what placement achieves (target: ≥ 95% of requests
reach a replica that holds their expert once warm, with 2 replicas that can hold every expert
between them).
"""

from __future__ import annotations

import os
import platform
import socket
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from moira.errors import InputError
from moira.provenance import git_revision, load_average

__all__ = ["RayBenchConfig", "markdown_table", "plot_latency", "run_ray_bench"]

Progress = Callable[[str], None]


@dataclass(frozen=True)
class RayBenchConfig:
    """What ``moira bench ray`` runs."""

    pool: str = "metaworld"
    regime: str = "multi-lora"
    # Numbers of concurrent robots, one phase each.
    clients: tuple[int, ...] = (1, 4, 8, 16)
    # Expert replicas, one part of the run each.
    replicas: tuple[int, ...] = (1, 2)
    # Adapters one replica holds (the pool has more experts than this).
    max_models_per_replica: int = 3
    # Chunk requests per robot per round, and rounds (alternating Ray and single-process).
    steps: int = 60
    rounds: int = 2
    # Untimed requests per robot before each part (adapters load, Serve learns where they are).
    warmup_steps: int = 10
    num_cpus: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.clients or min(self.clients) < 1 or not self.replicas or min(self.replicas) < 1:
            raise InputError(f"clients and replicas must be positive whole numbers, got {self.clients} and {self.replicas}")
        if self.steps < 1 or self.rounds < 1 or self.max_models_per_replica < 1:
            raise InputError("steps, rounds and max_models_per_replica must be at least 1")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _health(port: int) -> dict[str, Any]:
    import httpx

    return httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=30).json()


def _counts(health: dict[str, Any]) -> tuple[int, int, dict[str, dict[str, Any]]]:
    b = health.get("backend") or {}
    reps = b.get("replicas") or {}
    return sum(r["requests"] for r in reps.values()), sum(r["hits"] for r in reps.values()), reps


def run_ray_bench(cfg: RayBenchConfig, progress: Progress | None = None) -> dict[str, Any]:
    """Every part and phase; one JSON-ready object."""
    from moira.distributed.launch import require_ray

    require_ray()
    import ray
    from ray import serve

    from moira.benchmarks.server_bench import _pct, _run, _server_phase
    from moira.distributed.ray_app import build
    from moira.experts import load_pool
    from moira.server.process import ServerProcess

    say = progress or (lambda msg: None)
    t_start = time.perf_counter()
    load_start = load_average(2)
    pool = load_pool(cfg.pool)
    experts = [e for e in pool if e.adapter is not None and e.examples]
    texts = [e.examples[0].instruction for e in experts]
    if len(experts) <= cfg.max_models_per_replica:
        raise InputError(f"pool {pool.name!r} has {len(experts)} experts with examples: the benchmark needs more than "
                         f"max_models_per_replica ({cfg.max_models_per_replica}) so one replica cannot hold them all")
    rng = np.random.default_rng(cfg.seed)
    n_max = max(cfg.clients)
    states_all = rng.uniform(-1, 1, size=(n_max, 1, cfg.steps, 39)).astype(np.float32)
    warm_states = rng.uniform(-1, 1, size=(n_max, 1, cfg.warmup_steps, 39)).astype(np.float32)
    prompts_all = [[texts[c % len(texts)]] for c in range(n_max)]
    rows: list[dict[str, Any]] = []
    hops: list[dict[str, Any]] = []
    port = _free_port()
    env = {"MOIRA_NUM_THREADS": os.environ.get("MOIRA_NUM_THREADS", "1"), "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
    say(f"starting moira serve (single process) and a local Ray cluster ({cfg.num_cpus} CPUs)")
    with ServerProcess(["--pool", cfg.pool, "--regime", cfg.regime, "--max-batch", str(n_max)], env=env) as single:
        ray.init(num_cpus=cfg.num_cpus, include_dashboard=False, log_to_driver=False, configure_logging=False,
                 runtime_env={"env_vars": env})
        try:
            serve.start(http_options={"host": "127.0.0.1", "port": port})
            for n_rep in cfg.replicas:
                say(f"Ray Serve: {n_rep} expert replica(s), {cfg.max_models_per_replica} adapters each")
                app = build({"pool": cfg.pool, "regime": cfg.regime, "max_models_per_replica": cfg.max_models_per_replica,
                             "max_batch": n_max, "expert_timeout_s": 60},
                            ingress={"ray_actor_options": {"num_cpus": 0.25}},
                            experts={"num_replicas": n_rep, "ray_actor_options": {"num_cpus": 0.25}})
                serve.run(app, name="moira", route_prefix="/")
                # Warm both servers: every expert requested, adapters loaded, Serve told where they are.
                _run(_server_phase(port, warm_states, prompts_all))
                _run(_server_phase(single.port, warm_states, prompts_all))
                time.sleep(1.0)
                hops.append(_hop_phase(serve, experts[0].id, states_all[0, 0], texts[0], cfg.steps, n_rep))
                for n in cfg.clients:
                    acc: dict[str, dict[str, list[float]]] = {"ray": {"lat": [], "rate": []},
                                                              "single": {"lat": [], "rate": []}}
                    req0, hit0, reps0 = _counts(_health(port))
                    errors = 0
                    for rnd in range(cfg.rounds):
                        for target, p in (("ray", port), ("single", single.port)):
                            s_rows, wall, errs = _run(_server_phase(p, states_all[:n], prompts_all[:n]))
                            errors += errs
                            acc[target]["lat"] += [r["ms"] for r in s_rows]
                            acc[target]["rate"].append(len(s_rows) / wall if wall > 0 else 0.0)
                    req1, hit1, reps = _counts(_health(port))
                    for target in ("ray", "single"):
                        a = acc[target]
                        # A single-process row is the one measured beside this part's Ray rows (``beside``).
                        row = {"server": target, "expert_replicas": n_rep if target == "ray" else None,
                               "beside": n_rep, "clients": n,
                               "steps_per_s": float(np.median(a["rate"])), "steps_per_s_rounds": a["rate"],
                               "p50_ms": _pct(a["lat"], 50) if a["lat"] else None,
                               "p99_ms": _pct(a["lat"], 99) if a["lat"] else None, "replies": len(a["lat"])}
                        if target == "ray":
                            # Loads during this row's phase (the replicas report running totals).
                            row.update(hit_share=(hit1 - hit0) / (req1 - req0) if req1 > req0 else None,
                                       expert_requests=req1 - req0, errors=errors,
                                       replicas={k: {"loads": v["loads"] - reps0.get(k, {}).get("loads", 0),
                                                     "loads_total": v["loads"], "loaded": v["loaded"]}
                                                 for k, v in reps.items()})
                        rows.append(row)
                    r, s = rows[-2], rows[-1]
                    say(f"  {n} robot(s): Ray p50 {r['p50_ms']:.2f} ms, {r['steps_per_s']:.0f} steps/s, hit share "
                        f"{r['hit_share'] if r['hit_share'] is not None else float('nan'):.3f}; single-process p50 "
                        f"{s['p50_ms']:.2f} ms, {s['steps_per_s']:.0f} steps/s")
            serve.delete("moira")
        finally:
            serve.shutdown()
            ray.shutdown()
    summary = summarise(rows, cfg)
    return {
        "benchmark": "ray",
        "config": asdict(cfg),
        "git_revision": git_revision(short=True),
        "environment": {"python": platform.python_version(), "platform": platform.platform(),
                        "cpu_count": os.cpu_count(), "ray": ray.__version__,
                        "MOIRA_NUM_THREADS": os.environ.get("MOIRA_NUM_THREADS"),
                        "loadavg_start": load_start, "loadavg_end": load_average(2),
                        "transport": "websocket on 127.0.0.1; robots: asyncio in the benchmark's process; "
                                     "single-process server and Ray (proxy, ingress, replicas) in their own processes"},
        "rows": rows,
        "hops": hops,
        "summary": summary,
        "targets": check_targets(summary),
        "wall_s": time.perf_counter() - t_start,
    }


def _hop_phase(serve: Any, expert: str, states: np.ndarray, prompt: str, steps: int, n_rep: int) -> dict[str, Any]:
    """Where one robot's extra milliseconds go: the same requests sent from this process straight to
    the expert deployment's handle (no websocket, no proxy, no ingress), one at a time, as the
    ingress sends them. What the websocket path costs beyond this is the proxy and the ingress."""
    handle = serve.get_deployment_handle("ExpertReplica", app_name="moira").options(multiplexed_model_id=expert)
    lat = []
    for t in range(steps):
        obs = [{"observation/state": states[t], "prompt": prompt}]
        t0 = time.perf_counter()
        handle.infer.remote(obs).result(timeout_s=60)
        lat.append((time.perf_counter() - t0) * 1e3)
    return {"expert_replicas": n_rep, "expert": expert, "calls": steps, "handle_p50_ms": float(np.median(lat)),
            "handle_p99_ms": float(np.percentile(lat, 99))}


def summarise(rows: list[dict[str, Any]], cfg: RayBenchConfig) -> dict[str, Any]:
    by = {(r["server"], r["beside"], r["clients"]): r for r in rows}
    out: dict[str, Any] = {}
    one = min(cfg.clients)
    for n_rep in cfg.replicas:  # each Ray part against the single-process rows measured beside it
        ray_row, single = by.get(("ray", n_rep, one)), by.get(("single", n_rep, one))
        if ray_row and single and ray_row["p50_ms"] is not None and single["p50_ms"] is not None:
            out[f"ray{n_rep}_one_robot_p50_over_single_ms"] = ray_row["p50_ms"] - single["p50_ms"]
    # Placement's target holds where the replicas can hold every expert between them (the most replicas).
    shares = [r["hit_share"] for r in rows if r["server"] == "ray" and r["expert_replicas"] == max(cfg.replicas)
              and r["hit_share"] is not None]
    out["experts_per_replica_capacity"] = {n: n * cfg.max_models_per_replica for n in cfg.replicas}
    if shares:
        out["hit_share_most_replicas_min"] = min(shares)
    out["errors"] = sum(r.get("errors", 0) for r in rows)
    return out


def check_targets(summary: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in summary.items():
        if k.endswith("_one_robot_p50_over_single_ms"):
            out[k] = {"value": v, "target": "<= 5 ms", "met": v <= 5.0}
    v = summary.get("hit_share_most_replicas_min")
    out["hit_share"] = {"value": v, "target": ">= 0.95 (the most replicas, every client count, once warm)",
                        "met": None if v is None else v >= 0.95}
    out["errors"] = {"value": summary["errors"], "target": "0", "met": summary["errors"] == 0}
    return out


def markdown_table(result: dict[str, Any]) -> str:
    from moira.benchmarks.server_bench import fmt as f, targets_markdown

    lines = ["| server | expert replicas | robots | p50 ms | p99 ms | steps/s | hit share | adapter loads per replica (this phase) |",
             "|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in result["rows"]:
        loads = ", ".join(str(v["loads"]) for v in (r.get("replicas") or {}).values()) or "—"
        lines.append(f"| {r['server'] if r['server'] == 'ray' else 'single (beside ' + str(r['beside']) + ')'} | "
                     f"{r['expert_replicas'] or '—'} | {r['clients']} | {f(r['p50_ms'])} | "
                     f"{f(r['p99_ms'])} | {f(r['steps_per_s'], 0)} | {f(r.get('hit_share'), 3)} | {loads} |")
    if result.get("hops"):
        lines += ["", "| expert replicas | one robot straight to the expert handle: p50 / p99 ms |", "|---:|---|"]
        lines += [f"| {h['expert_replicas']} | {h['handle_p50_ms']:.2f} / {h['handle_p99_ms']:.2f} |" for h in result["hops"]]
    lines += ["", *targets_markdown(result["targets"], nd=3)]
    return "\n".join(lines)


def plot_latency(result: dict[str, Any], path: Any) -> None:
    """p50 and p99 latency against the number of robots, per server, as a PNG."""
    from moira.benchmarks.plotting import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    series: dict[str, list[dict[str, Any]]] = {}
    for r in result["rows"]:  # every single-process series beside the Ray part it was measured with
        label = (f"single process (beside {r['beside']} replica(s))" if r["server"] == "single"
                 else f"Ray, {r['expert_replicas']} expert replica(s)")
        series.setdefault(label, []).append(r)
    for label, rs in series.items():
        rs = sorted(rs, key=lambda r: r["clients"])
        xs = [r["clients"] for r in rs]
        line, = ax.plot(xs, [r["p50_ms"] for r in rs], marker="o", label=f"{label}: p50")
        ax.plot(xs, [r["p99_ms"] for r in rs], marker="x", linestyle="--", color=line.get_color(), label=f"{label}: p99")
    ax.set_xlabel("robots (lock-step, each on its own expert)")
    ax.set_ylabel("latency per chunk request, ms")
    ax.set_yscale("log")
    ax.set_title(f"MoIRA on Ray Serve vs one process ({result['config']['pool']}, git {result['git_revision']})")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
