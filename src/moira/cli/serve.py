"""``moira serve``: the policy server; ``moira bench server``: its latency and throughput under load.

Examples::

    moira serve --pool metaworld
    moira serve --pool metaworld --regime disk-swap --port 8001 --token s3cret
    moira serve --pool metaworld --host 0.0.0.0 --token "$MOIRA_TOKEN" --max-batch 32 --max-connections 64
    moira serve --pool metaworld --batch-invariant            # actions independent of the batch
    moira bench server --json > server-bench.json
    moira bench server --clients 1,8 --steps 20
    moira bench server --fleet --json --out server-fleet.json --plot fleet.png

Mount them with ``app.command("serve")(serve)`` and ``bench_app.command("server")(bench_server)``.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Annotated

import typer

from moira.cli.common import err_console, handle_errors, print_json, quiet_libraries


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@handle_errors
def serve(
    pool: Annotated[str, typer.Option("--pool", "-p", help="Built-in pool name or a pool.yaml path.")] = "metaworld",
    regime: Annotated[str, typer.Option(help="resident | disk-swap | multi-lora.")] = "multi-lora",
    host: Annotated[str, typer.Option(help="Interface to listen on (loopback unless told otherwise).")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port (0: a free one, printed).")] = 8000,
    token: Annotated[
        str | None, typer.Option(envvar="MOIRA_TOKEN", help="Require 'Authorization: Api-Key <token>' (env MOIRA_TOKEN).")
    ] = None,
    max_batch: Annotated[int, typer.Option(help="At most this many episodes per batch.")] = 64,
    batch_window_ms: Annotated[float, typer.Option(
        help="How long a batch's first request waits for others (ms). 0, the default: continuous batching, a "
             "batch is whatever is queued when the worker is free.")] = 0.0,
    max_frame_bytes: Annotated[int, typer.Option(help="Refuse websocket frames and HTTP bodies above this size.")] = 8 * 1024 * 1024,
    max_prompt_chars: Annotated[int, typer.Option(help="Refuse prompts longer than this, on every transport.")] = 4096,
    max_connections: Annotated[int, typer.Option(help="Refuse websocket connections beyond this many at once.")] = 256,
    max_episodes: Annotated[int, typer.Option(help="Refuse new episodes beyond this many live ones.")] = 4096,
    episode_timeout_s: Annotated[float, typer.Option(help="End episodes idle for this long (s).")] = 600.0,
    router: Annotated[str | None, typer.Option("--router", "-r", help="Router name (default: the pool's).")] = None,
    route_cache: Annotated[int, typer.Option(help="Keep the routing decisions of this many distinct instructions "
                                             "(a repeated instruction is not routed again; 0: route every time).")] = 4096,
    cache_mb: Annotated[float, typer.Option(help="The most memory each of the route cache, the instruction-embedding "
                                            "cache and the log of ended episodes may take (MiB).")] = 64.0,
    batch_invariant: Annotated[bool, typer.Option(help="Serve every request as a batch of one, so a robot's actions are "
                                                   "bitwise the same whoever else is in its batch (slower).")] = False,
    device: Annotated[str, typer.Option(help="cpu | cuda | cuda:N.")] = "cpu",
    log_level: Annotated[str, typer.Option(help="uvicorn log level.")] = "warning",
) -> None:
    """Serve a pool's routed experts: openpi websocket at /, HTTP under /v1, /healthz, /metrics."""
    from moira.engine import Engine, backend_for_pool
    from moira.errors import InputError
    from moira.experts import load_pool
    from moira.routers import make_router
    from moira.server.app import ServerConfig, bind, build_app
    from moira.server.app import serve as run

    if cache_mb <= 0:
        raise InputError(f"--cache-mb must be positive, got {cache_mb}")
    cfg = ServerConfig(max_batch=max_batch, batch_window_ms=batch_window_ms, token=token,
                       max_frame_bytes=max_frame_bytes, max_prompt_chars=max_prompt_chars,
                       max_connections=max_connections, max_episodes=max_episodes,
                       episode_timeout_s=episode_timeout_s, reap_every_s=min(10.0, episode_timeout_s / 2))
    quiet_libraries()
    sock = bind(host, port)  # fail on a busy port before loading anything
    p = load_pool(pool)
    cache_bytes = int(cache_mb * 1024 * 1024)
    # The pool's experts only (the bare backbone is no expert the router can choose); a bad adapter
    # file is refused here.
    backend = backend_for_pool(p, regime=regime, device=device, bare_expert=None, text_cache_bytes=cache_bytes)
    engine = Engine(make_router(router, p), backend, route_cache=route_cache, route_cache_bytes=cache_bytes,
                    records_bytes=cache_bytes, batch_invariant=batch_invariant)
    app = build_app(engine, cfg)
    h, bound = sock.getsockname()[:2]
    shown = f"[{h}]" if ":" in h else h
    print(f"moira serve: listening on ws://{shown}:{bound} (HTTP http://{shown}:{bound}/v1, docs /docs, metrics /metrics)",
          flush=True)
    print(f"moira serve: pool {p.name!r}, regime {regime}, router {engine.metadata()['router']} "
          f"(route cache {route_cache or 'off'}), "
          f"experts {', '.join(backend.expert_ids)}; actions ({backend.horizon}, {backend.action_dim})"
          + ("; batch-invariant" if batch_invariant else ""), flush=True)
    if not _loopback(h) and token is None:
        err_console.print(f"warning: listening on {h} without a token: anyone who can reach this port can drive the robots",
                          markup=False, highlight=False)
    try:
        run(app, sock, log_level=log_level)
    finally:
        backend.close()


@handle_errors
def bench_server(
    clients: Annotated[str, typer.Option(help="Comma-separated numbers of concurrent clients.")] = "1,8,32",
    steps: Annotated[int, typer.Option(help="Steps (chunk requests) per episode; 125 = one 500-step Meta-World episode of 4-action chunks.")] = 125,
    episodes: Annotated[int, typer.Option(help="Episodes per client (each a new instruction: a re-route).")] = 2,
    rounds: Annotated[int, typer.Option(help="Rounds over all client counts; steps/s is the median.")] = 3,
    pool: Annotated[str, typer.Option("--pool", "-p", help="Built-in pool name or a pool.yaml path.")] = "metaworld",
    regime: Annotated[str, typer.Option(help="resident | disk-swap | multi-lora.")] = "multi-lora",
    batch_window_ms: Annotated[float, typer.Option(help="The server's batch window (ms; 0: continuous batching).")] = 0.0,
    route_cache: Annotated[int, typer.Option(help="The server's route cache (0: every episode routed from scratch).")] = 4096,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object and nothing else on stdout.")] = False,
    out: Annotated[Path | None, typer.Option("--out", help="Also write the JSON result to this file.")] = None,
    fleet: Annotated[bool, typer.Option("--fleet", help="Thinking robots, idle connections, a big-prompt robot and a "
                                        "slow or hung remote expert, scenario by scenario (moira.benchmarks.server_fleet).")] = False,
    duration_s: Annotated[float, typer.Option(help="--fleet: seconds per scenario.")] = 15.0,
    robots: Annotated[int, typer.Option(help="--fleet: thinking robots in the fleet scenario.")] = 32,
    plot: Annotated[Path | None, typer.Option(help="--fleet: write the latency distributions to this PNG.")] = None,
) -> None:
    """N concurrent loopback clients against a real `moira serve`, beside the same steps in-process
    (with --fleet: a realistic fleet, scenario by scenario)."""
    from moira.errors import InputError

    if fleet:
        _bench_fleet(pool, regime, duration_s, robots, json_out, out, plot)
        return
    from moira.benchmarks.server_bench import BenchConfig, markdown_table, run_server_bench

    try:
        counts = tuple(int(x) for x in clients.split(",") if x.strip())
    except ValueError:
        raise InputError(f"--clients takes comma-separated whole numbers, got {clients!r}") from None
    cfg = BenchConfig(clients=counts, steps=steps, episodes=episodes, rounds=rounds, pool=pool, regime=regime,
                      batch_window_ms=batch_window_ms, route_cache=route_cache)
    quiet_libraries()
    result = run_server_bench(cfg, progress=lambda msg: err_console.print(msg, markup=False, highlight=False))
    if out is not None:
        import json

        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    if json_out:
        print_json(result)
        return
    typer.echo(markdown_table(result))


def _bench_fleet(pool: str, regime: str, duration_s: float, robots: int, json_out: bool, out: Path | None,
                 plot: Path | None) -> None:
    import json

    from moira.benchmarks.server_fleet import FleetConfig, markdown_table, plot_latencies, run_fleet_bench

    cfg = FleetConfig(pool=pool, regime=regime, duration_s=duration_s, robots=robots)
    quiet_libraries()
    result = run_fleet_bench(cfg, progress=lambda msg: err_console.print(msg, markup=False, highlight=False))
    if plot is not None:
        plot_latencies(result, plot)
        err_console.print(f"latency distributions → {plot}", markup=False, highlight=False)
    result.pop("latencies_ms", None)  # drawn, not stored: the JSON keeps the percentiles
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    if json_out:
        print_json(result)
        return
    typer.echo(markdown_table(result))
