"""``moira serve --ray``: start a local Ray cluster (or join one), run the application, stop it.

Usage::

    serve_on_ray(RaySettings(pool="metaworld"), host="127.0.0.1", port=8000)            # local cluster
    serve_on_ray(settings, host="0.0.0.0", port=8000, address="ray://head:10001")       # an existing one
    serve_on_ray(settings, host, port, config=Path("deploy/ray/serve.yaml"))            # replicas from the file
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from moira.distributed.settings import RaySettings
from moira.errors import ConfigError, MissingDependencyError

__all__ = ["APP_NAME", "read_config", "require_ray", "serve_on_ray"]

#: The application's name in Ray Serve (``serve status``, ``serve delete moira``).
APP_NAME = "moira"
DEPLOYMENTS = ("MoiraIngress", "ExpertReplica")


def require_ray() -> None:
    """Ray Serve, or an error naming the extra to install."""
    import importlib.util

    if importlib.util.find_spec("ray") is None or importlib.util.find_spec("ray.serve") is None:
        raise MissingDependencyError("`moira serve --ray` needs Ray Serve: pip install 'moira[ray]' "
                                     "(ray[serve] 2.60; `make setup` installs it)")


def read_config(path: Path) -> tuple[dict[str, Any], dict[str, dict[str, Any]], dict[str, Any]]:
    """A Ray Serve config file (the one ``serve run`` / ``serve deploy`` takes) →
    (the application's args, deployment name → options, http_options).

    Raises:
        ConfigError: the file is not a Serve config with a ``moira.distributed.ray_app:build`` application.
    """
    import yaml

    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f"{path}: cannot read the Ray Serve config ({err})") from None
    apps = (data or {}).get("applications") if isinstance(data, Mapping) else None
    ours = [a for a in apps or [] if isinstance(a, Mapping) and str(a.get("import_path", "")).startswith("moira.distributed.ray_app")]
    if len(ours) != 1:
        raise ConfigError(f"{path}: expected one application with import_path moira.distributed.ray_app:build "
                          f"under 'applications' (see deploy/ray/serve.yaml), found {len(ours)}")
    app = ours[0]
    args = dict(app.get("args") or {})
    deps: dict[str, dict[str, Any]] = {}
    for d in app.get("deployments") or []:
        name = d.get("name") if isinstance(d, Mapping) else None
        if name not in DEPLOYMENTS:
            raise ConfigError(f"{path}: deployment {name!r} is not one of {', '.join(DEPLOYMENTS)}")
        deps[name] = {k: v for k, v in d.items() if k != "name"}
    return args, deps, dict(data.get("http_options") or {})


def serve_on_ray(settings: RaySettings, host: str, port: int, address: str | None = None,
                 deployments: Mapping[str, Mapping[str, Any]] | None = None, num_cpus: int | None = None,
                 say: Callable[[str], None] = print, stop: threading.Event | None = None) -> None:
    """Run the application until SIGINT/SIGTERM (or ``stop``), then shut down what this call started.

    Args:
        settings: the application's options.
        host: where Serve's HTTP proxy listens (robots connect there).
        port: its port.
        address: an existing cluster's address (``ray start --head`` printed it); None: a local one.
        deployments: per deployment (``MoiraIngress``, ``ExpertReplica``), Serve options.
        num_cpus: CPUs of a local cluster (None: Ray's own count).
        say: where the banner goes.
        stop: set it to stop (tests); signals set it too.
    """
    require_ray()
    import ray
    from ray import serve

    from moira.distributed.ray_app import build

    deps = dict(deployments or {})
    local = address is None
    if local:
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False, configure_logging=False)
    else:
        ray.init(address=address, log_to_driver=False, configure_logging=False)
    done = stop or threading.Event()
    previous: dict[int, Any] = {}
    try:
        serve.start(http_options={"host": host, "port": port})
        app = build(settings.model_dump(), ingress=deps.get("MoiraIngress"), experts=deps.get("ExpertReplica"))
        serve.run(app, name=APP_NAME, route_prefix="/", blocking=False)
        shown = f"[{host}]" if ":" in host else host
        say(f"moira serve: listening on ws://{shown}:{port} (HTTP http://{shown}:{port}/v1; Ray Serve application "
            f"{APP_NAME!r}, cluster {'local' if local else address})")
        ex = deps.get("ExpertReplica", {})
        say(f"moira serve: pool {settings.pool!r}, regime {settings.regime}, expert replicas "
            f"{ex.get('num_replicas', ex.get('autoscaling_config', 1))}, up to {settings.max_models_per_replica} adapters each")
        # Installed now: Ray and Serve install handlers of their own while they start.
        if threading.current_thread() is threading.main_thread():
            previous = {sig: signal.signal(sig, lambda *_: done.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
        while not done.wait(0.5):
            pass
        say("moira serve: stopping")
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        try:
            serve.delete(APP_NAME)
            if local:
                serve.shutdown()
        finally:
            ray.shutdown()
