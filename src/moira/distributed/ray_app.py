"""MoIRA on Ray Serve: an ingress that speaks the single-process server's protocol, and expert
replicas that hold a bounded set of adapters each, placed by Ray Serve's model multiplexing.

* :class:`MoiraIngress` — a FastAPI ingress (``@serve.ingress``) whose app is exactly
  ``moira.server.app.build_app``: the openpi websocket at ``/``, ``/v1``, ``/healthz``,
  ``/metrics``, the same token and the same answers to bad input. It owns routing and episode state
  (the engine's rules), and sends each expert's queries to the expert deployment through
  :class:`moira.distributed.ray_backend.RayExpertBackend` with
  ``handle.options(multiplexed_model_id=expert)`` — per call, since over a websocket the ingress's
  own multiplexed id is fixed at the handshake.
* :class:`ExpertReplica` — the pool's backbone in a serving regime (multi-LoRA or disk-swap)
  that starts with no adapter: ``@serve.multiplexed`` loads an expert's adapter into the running
  regime on its first request (``add_expert``) and unloads the least recently used one beyond
  ``max_models_per_replica`` (``remove_expert``, once its requests in flight are done), and Ray
  Serve routes each expert's requests to a replica that holds it. Concurrent requests are gathered by
  ``@serve.batch``; Ray 2.60 splits such a batch by multiplexed model id
  (``ray/serve/batching.py``, ``_split_batch_by_model_id``) and runs the per-expert sub-batches
  concurrently, so the replica hands them to one continuous-batching worker
  (``moira.server.scheduler.Worker``, the single-process server's lane) that serves whatever is
  queued in **one** mixed-expert forward pass.

``build(args)`` is the application builder a Ray Serve config file names
(``import_path: moira.distributed.ray_app:build``); ``moira serve --ray`` calls it too.

Usage::

    serve.run(build({"pool": "metaworld", "max_models_per_replica": 2}), route_prefix="/")
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import os
import threading
from collections.abc import Mapping
from typing import Any

import numpy as np
from ray import serve

from moira.distributed.settings import RaySettings
from moira.lru import LRU

__all__ = ["ExpertReplica", "MoiraIngress", "build"]


class _Loaded:
    """One adapter a replica holds (what ``@serve.multiplexed`` caches): unloaded on eviction, once
    the requests using it are done."""

    def __init__(self, replica: ExpertReplica, expert_id: str):
        self.replica, self.expert_id = replica, expert_id
        self._cv = threading.Condition()
        self._users = 0
        self._gone = False

    def __enter__(self) -> _Loaded:
        with self._cv:
            self._users += 1
        return self

    def __exit__(self, *exc: Any) -> None:
        with self._cv:
            self._users -= 1
            self._cv.notify_all()

    def __del__(self) -> None:  # Ray Serve calls it (in a thread) when it evicts the adapter
        with self._cv:
            if self._gone:
                return
            self._gone = True
            self._cv.wait_for(lambda: self._users == 0, timeout=60)
        self.replica._unload(self.expert_id)


# Requests in flight per replica (Serve's default is 5): the ingress holds every robot's websocket
# connection as one long request; an expert replica takes many short calls at once, to batch them.
INGRESS_MAX_ONGOING = 1024
EXPERT_MAX_ONGOING = 256


@serve.deployment(max_ongoing_requests=EXPERT_MAX_ONGOING)
class ExpertReplica:
    """The pool's backbone with up to ``max_models_per_replica`` adapters (see the module docstring)."""

    def __init__(self, settings: Mapping[str, Any]):
        from moira.engine import backend_for_pool
        from moira.experts import load_pool
        from moira.server.scheduler import Worker

        s = RaySettings(**settings)
        _threads()
        self.pool = load_pool(s.pool)
        # No adapter yet: @serve.multiplexed loads each on its first request.
        self.backend = backend_for_pool(self.pool, regime=s.regime, device=s.device, bare_expert=None,
                                        text_cache_bytes=s.cache_bytes, experts=[])
        self.id = _replica_id()
        self._lock = threading.Lock()
        self._loaded: dict[str, _Loaded] = {}
        self.loads = 0
        # Instructions whose text features were computed here (their embeddings sit in the backend's cache).
        # (Keyed and valued by the text itself: an entry weighs its length.)
        self._warmed: LRU[str, str] = LRU(65_536, weight=len, max_weight=s.cache_bytes)
        self._worker = Worker(f"moira-replica-{self.id}", self._serve, s.replica_max_batch)
        async def load(expert_id: str) -> _Loaded:  # a function of its own: Serve keeps its cache on it
            return await self._load(expert_id)

        self.adapter = serve.multiplexed(max_num_models_per_replica=s.max_models_per_replica)(load)
        self.infer.set_max_batch_size(s.replica_max_batch)
        self.infer.set_batch_wait_timeout_s(s.replica_batch_wait_s)

    # -- adapters --------------------------------------------------------------------------------
    async def _load(self, expert_id: str) -> _Loaded:
        from moira.errors import UnknownNameError

        if expert_id not in self.pool.ids or self.pool.adapter_path(expert_id) is None:
            raise UnknownNameError("expert with an adapter", expert_id, [e.id for e in self.pool if e.adapter])
        path, sha = self.pool.adapter_path(expert_id), self.pool[expert_id].adapter.sha256
        await asyncio.get_running_loop().run_in_executor(None, self.backend.regime.add_expert, expert_id, path, sha)
        loaded = _Loaded(self, expert_id)
        with self._lock:
            self._loaded[expert_id] = loaded
            self.loads += 1
        return loaded

    def _unload(self, expert_id: str) -> None:
        with self._lock:
            self._loaded.pop(expert_id, None)
        self.backend.regime.remove_expert(expert_id)

    # -- serving ---------------------------------------------------------------------------------
    @serve.batch(max_batch_size=64, batch_wait_timeout_s=0.0)
    async def infer(self, requests: list[list[dict[str, Any]]]) -> list[dict[str, Any]]:
        """Concurrent calls for one expert (``@serve.batch``'s sub-batch): each a list of observations."""
        expert = serve.get_multiplexed_model_id()
        with self._lock:
            hit = expert in self._loaded
        adapter = await self.adapter(expert)
        with adapter:  # held from here on: an eviction meanwhile waits for this request
            flat = [o for r in requests for o in r]
            await self.warm(flat)
            fut: concurrent.futures.Future = concurrent.futures.Future()
            self._worker.put((expert, flat, fut))
            chunks = await asyncio.wrap_future(fut)
        with self._lock:
            loaded, loads = sorted(self._loaded), self.loads
        out, k = [], 0
        for r in requests:
            out.append({"chunks": chunks[k:k + len(r)], "replica": self.id, "hit": hit, "loads": loads,
                        "loaded": loaded})
            k += len(r)
        return out

    async def warm(self, observations: list[dict[str, Any]]) -> list[str]:
        """Compute the text features of the observations' new instructions (in a thread, before the
        batch that needs them, not inside it, where a long prompt's encoder pass would hold up every
        expert's requests); the instructions that were new."""
        prompts = sorted({str(o["prompt"]) for o in observations})
        held = self._warmed.take(prompts)
        new = [p for p in prompts if p not in held]
        if new:
            await asyncio.get_running_loop().run_in_executor(None, self.backend.warm, new)
            self._warmed.put({p: p for p in new})
        return new

    def _serve(self, items: list[tuple[str, list[dict[str, Any]], concurrent.futures.Future]]) -> None:
        """Whatever is queued, of any experts, in one forward pass; a failing batch per item."""
        obs = [o for _, os_, _ in items for o in os_]
        experts = [e for e, os_, _ in items for _ in os_]
        try:
            chunks = np.asarray(self.backend.infer_batch(obs, experts), dtype=np.float32)
        except Exception:  # noqa: BLE001 - each item alone, so only the culprit fails
            for e, os_, fut in items:
                try:
                    fut.set_result(np.asarray(self.backend.infer_batch(os_, [e] * len(os_)), dtype=np.float32))
                except Exception as err:  # noqa: BLE001
                    fut.set_exception(err)
            return
        k = 0
        for _, os_, fut in items:
            fut.set_result(chunks[k:k + len(os_)])
            k += len(os_)


@serve.deployment(max_ongoing_requests=INGRESS_MAX_ONGOING)
@serve.ingress()
class MoiraIngress:
    """The single-process server's app over an engine whose experts are the expert deployment."""

    def __init__(self, experts: Any, settings: Mapping[str, Any]):
        from moira.distributed.ray_backend import RayExpertBackend
        from moira.engine import Engine
        from moira.experts import load_pool
        from moira.routers import make_router
        from moira.server.app import ServerConfig, build_app

        s = RaySettings(**settings)
        _threads()
        pool = load_pool(s.pool)
        backend = RayExpertBackend(experts, pool, timeout_s=s.expert_timeout_s)
        self.engine = Engine(make_router(s.router, pool), backend, route_cache=s.route_cache,
                             route_cache_bytes=s.cache_bytes, records_bytes=s.cache_bytes)
        cfg = ServerConfig(max_batch=s.max_batch, batch_window_ms=s.batch_window_ms, token=s.token,
                           max_frame_bytes=s.max_frame_bytes, max_prompt_chars=s.max_prompt_chars,
                           max_connections=s.max_connections, max_episodes=s.max_episodes,
                           episode_timeout_s=s.episode_timeout_s, reap_every_s=min(10.0, s.episode_timeout_s / 2))
        self._app = build_app(self.engine, cfg)

    def __serve_build_asgi_app__(self) -> Any:
        return self._app


def _threads() -> None:
    """Honour MOIRA_NUM_THREADS in each replica process, as the CLI does in its own."""
    n = os.environ.get("MOIRA_NUM_THREADS")
    if n:
        import torch

        torch.set_num_threads(int(n))


def _replica_id() -> str:
    try:
        return serve.get_replica_context().replica_id.unique_id
    except Exception:  # noqa: BLE001 - outside a replica (tests)
        return f"pid-{os.getpid()}"


def build(args: Mapping[str, Any] | None = None, ingress: Mapping[str, Any] | None = None,
          experts: Mapping[str, Any] | None = None) -> Any:
    """The Ray Serve application: ``MoiraIngress`` over ``ExpertReplica``.

    Args:
        args: ``RaySettings`` fields (a config file's ``args``).
        ingress: ``MoiraIngress``'s deployment options (``num_replicas``, ``autoscaling_config``,
            ``ray_actor_options``, ...); a config file's ``deployments`` entry overrides them the way
            Serve applies it.
        experts: ``ExpertReplica``'s deployment options, likewise.
    """
    s = RaySettings(**dict(args or {}))
    replicas = ExpertReplica.options(**dict(experts or {})).bind(s.model_dump())
    return MoiraIngress.options(**dict(ingress or {})).bind(replicas, s.model_dump())
