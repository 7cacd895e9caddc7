"""``moira serve``: the policy server; ``moira bench server``: its latency and throughput under load.

Examples::

    moira serve --pool metaworld
    moira serve --pool metaworld --regime disk-swap --port 8001 --token s3cret
    moira serve --pool metaworld --host 0.0.0.0 --token "$MOIRA_TOKEN" --max-batch 32 --max-connections 64
    moira serve --pool metaworld --batch-invariant            # actions independent of the batch
    moira serve --ray --config deploy/ray/serve.yaml          # Ray Serve: ingress + multiplexed expert replicas
    kill -HUP <pid>    # or POST /v1/pool/reload: serve the pool's manifest as it is now (new experts, no restart)
    moira bench server --json > server-bench.json
    moira bench server --clients 1,8 --steps 20
    moira bench server --fleet --json --out server-fleet.json --plot fleet.png
    moira bench ray --json --out ray-bench.json --plot ray.png

Mount them with ``app.command("serve")(serve)``, ``bench_app.command("server")(bench_server)`` and
``bench_app.command("ray")(bench_ray)``.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Callable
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
    ray: Annotated[bool, typer.Option("--ray", help="Serve on Ray Serve: an ingress speaking this same protocol and "
                                      "expert replicas holding a bounded set of adapters each (pip install 'moira[ray]').")] = False,
    address: Annotated[str | None, typer.Option(help="--ray: an existing cluster's address (default: start a local one).")] = None,
    config: Annotated[Path | None, typer.Option(help="--ray: a Ray Serve config file (deploy/ray/serve.yaml): replicas, "
                                                "autoscaling, the application's args; options given here win.")] = None,
    max_models_per_replica: Annotated[int, typer.Option(help="--ray: adapters one expert replica holds at once.")] = 3,
    ctx: typer.Context = None,  # type: ignore[assignment]
) -> None:
    """Serve a pool's routed experts: openpi websocket at /, HTTP under /v1, /healthz, /metrics."""
    from moira.engine import Engine, backend_for_pool
    from moira.errors import InputError
    from moira.experts import load_pool
    from moira.routers import make_router
    from moira.routers.calibration import calibration_warning
    from moira.server.app import ServerConfig, bind, build_app
    from moira.server.app import serve as run
    from moira.server.reload import PoolSource

    if cache_mb <= 0:
        raise InputError(f"--cache-mb must be positive, got {cache_mb}")
    if ray:
        _serve_ray(ctx, locals())
        return
    if address is not None or config is not None:
        raise InputError("--address and --config are options of --ray; add --ray, or leave them out")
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
    r = make_router(router, p)
    warn = calibration_warning(p, r)
    if warn:
        err_console.print(f"warning: {warn}", markup=False, highlight=False, soft_wrap=True)
    engine = Engine(r, backend, route_cache=route_cache, route_cache_bytes=cache_bytes,
                    records_bytes=cache_bytes, batch_invariant=batch_invariant)
    app = build_app(engine, cfg, source=PoolSource(pool, router))  # POST /v1/pool/reload, SIGHUP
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
    _emit(result, out, json_out, markdown_table)


def _bench_fleet(pool: str, regime: str, duration_s: float, robots: int, json_out: bool, out: Path | None,
                 plot: Path | None) -> None:
    from moira.benchmarks.server_fleet import FleetConfig, markdown_table, plot_latencies, run_fleet_bench

    cfg = FleetConfig(pool=pool, regime=regime, duration_s=duration_s, robots=robots)
    quiet_libraries()
    result = run_fleet_bench(cfg, progress=lambda msg: err_console.print(msg, markup=False, highlight=False))
    if plot is not None:
        plot_latencies(result, plot)
        err_console.print(f"latency distributions → {plot}", markup=False, highlight=False)
    result.pop("latencies_ms", None)  # drawn, not stored: the JSON keeps the percentiles
    _emit(result, out, json_out, markdown_table)


def _emit(result: dict, out: Path | None, json_out: bool, table: Callable[[dict], str]) -> None:
    """A benchmark's result: written to ``out`` (JSON) if given, then printed as JSON or as its table."""
    import json

    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    if json_out:
        print_json(result)
        return
    typer.echo(table(result))


# The options of `moira serve` that mean the same with --ray (RaySettings' fields).
_RAY_FIELDS = ("pool", "regime", "router", "device", "token", "max_batch", "batch_window_ms", "max_frame_bytes",
               "max_prompt_chars", "max_connections", "max_episodes", "episode_timeout_s", "route_cache", "cache_mb",
               "max_models_per_replica")


def _serve_ray(ctx: typer.Context, opts: dict) -> None:
    """``moira serve --ray``: the options (a config file's args, then the options given here) to Ray Serve."""
    from click.core import ParameterSource

    from moira.distributed.launch import read_config, require_ray, serve_on_ray
    from moira.distributed.settings import RaySettings
    from moira.errors import InputError

    require_ray()
    if opts["batch_invariant"]:
        raise InputError("--batch-invariant is not available with --ray: expert replicas batch requests from "
                         "every ingress together; serve without --ray for bitwise-reproducible actions")
    args, deployments, http = read_config(opts["config"]) if opts["config"] is not None else ({}, {}, {})

    def given(name: str) -> bool:
        return ctx is not None and ctx.get_parameter_source(name) not in (ParameterSource.DEFAULT, None)

    values = {**{k: opts[k] for k in _RAY_FIELDS if k not in args}, **args,
              **{k: opts[k] for k in _RAY_FIELDS if given(k)}}
    try:
        settings = RaySettings(**values)
    except Exception as err:  # pydantic's message names the field
        raise InputError(f"the Ray Serve application's options do not validate: {err}") from None
    host = opts["host"] if given("host") or "host" not in http else http["host"]
    port = opts["port"] if given("port") or "port" not in http else int(http["port"])
    if port == 0:
        raise InputError("--ray needs a fixed --port (Ray Serve's proxy does not report a free port back)")
    quiet_libraries()
    if not _loopback(host) and settings.token is None:
        err_console.print(f"warning: listening on {host} without a token: anyone who can reach this port can drive the robots",
                          markup=False, highlight=False)
    serve_on_ray(settings, host, port, address=opts["address"], deployments=deployments,
                 say=lambda line: print(line, flush=True))


@handle_errors
def bench_ray(
    clients: Annotated[str, typer.Option(help="Comma-separated numbers of concurrent robots.")] = "1,4,8,16",
    replicas: Annotated[str, typer.Option(help="Comma-separated numbers of expert replicas, one part each.")] = "1,2",
    max_models_per_replica: Annotated[int, typer.Option(help="Adapters one replica holds (fewer than the pool's experts).")] = 3,
    steps: Annotated[int, typer.Option(help="Chunk requests per robot per round.")] = 60,
    rounds: Annotated[int, typer.Option(help="Rounds alternating Ray and the single-process server.")] = 2,
    pool: Annotated[str, typer.Option("--pool", "-p", help="Built-in pool name or a pool.yaml path.")] = "metaworld",
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object and nothing else on stdout.")] = False,
    out: Annotated[Path | None, typer.Option("--out", help="Also write the JSON result to this file.")] = None,
    plot: Annotated[Path | None, typer.Option(help="Write latency against robots to this PNG.")] = None,
) -> None:
    """Loopback robots against MoIRA on Ray Serve (1 and 2 expert replicas) beside the single-process server."""
    from moira.benchmarks.ray_bench import RayBenchConfig, markdown_table, plot_latency, run_ray_bench
    from moira.errors import InputError

    try:
        counts = tuple(int(x) for x in clients.split(",") if x.strip())
        reps = tuple(int(x) for x in replicas.split(",") if x.strip())
    except ValueError:
        raise InputError(f"--clients and --replicas take comma-separated whole numbers, got {clients!r}, {replicas!r}") from None
    cfg = RayBenchConfig(pool=pool, clients=counts, replicas=reps, max_models_per_replica=max_models_per_replica,
                         steps=steps, rounds=rounds)
    quiet_libraries()
    result = run_ray_bench(cfg, progress=lambda msg: err_console.print(msg, markup=False, highlight=False))
    if plot is not None:
        plot_latency(result, plot)
        err_console.print(f"latency against robots → {plot}", markup=False, highlight=False)
    _emit(result, out, json_out, markdown_table)
