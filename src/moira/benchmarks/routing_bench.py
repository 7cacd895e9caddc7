"""Routing latency as the pool grows, measured on synthetic experts.

Synthetic experts get distinct, realistic descriptions built from a fixed vocabulary (seeded), so
the measured cost is the router's real cost at that size: MiniLM encodes every description once
(cached on disk), the LM router builds its cached prompt prefix once.
"""

from __future__ import annotations

import itertools
import platform
import random
import time
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.progress import Progress

from moira.experts import ExpertPool
from moira.provenance import git_revision

_VERBS = ["picks up", "pushes", "slides", "opens", "closes", "turns", "presses", "lifts", "places", "rotates",
          "pulls", "stacks", "pours", "wipes", "inserts", "drops"]
_OBJECTS = ["the red mug", "the black bowl", "the ketchup bottle", "the wooden drawer", "the microwave door",
            "the blue cube", "the cutting board", "the wine bottle", "the tomato can", "the faucet handle",
            "the plate", "the cream cheese", "the moka pot", "the basket", "the book", "the sponge",
            "the yellow block", "the soup can", "the kettle", "the cabinet door"]
_PLACES = ["on the table", "into the basket", "onto the shelf", "next to the sink", "inside the cabinet",
           "on the stove", "towards the wall", "into the drawer", "on the tray", "behind the plate"]
_STYLES = ["carefully", "quickly", "with one arm", "with both arms", "in a kitchen", "in a workshop",
           "at the counter", "on the left side", "on the right side", "near the robot base"]

QUERIES = [
    "pick up the black bowl and place it on the plate",
    "open the top drawer and put the bowl inside",
    "turn on the stove",
    "put the wine bottle on top of the cabinet",
    "pick up the ketchup and place it in the basket",
    "push the plate to the front of the stove",
    "put both the alphabet soup and the tomato sauce in the basket",
    "close the microwave door",
]


def synthetic_pool(k: int, seed: int = 0) -> ExpertPool:
    """A pool of ``k`` experts with distinct generated descriptions."""
    rng = random.Random(seed)
    combos = list(itertools.product(_VERBS, _OBJECTS, _PLACES, _STYLES))
    rng.shuffle(combos)
    if k > len(combos):
        raise ValueError(f"at most {len(combos)} synthetic experts, asked for {k}")
    experts = []
    for i, (v, o, p, s) in enumerate(combos[:k]):
        experts.append({
            "id": f"expert_{i:05d}",
            "name": f"synthetic expert {i}",
            "descriptions": {"simple": f"{v} {o} {p} {s}",
                             "abstract": f"a skill that {v.split()[0]} objects {s}"},
        })
    return ExpertPool.from_dict({"name": f"synthetic-{k}", "experts": experts}, source=f"<synthetic {k}>")


def _time_router(router, queries: list[str], n: int) -> np.ndarray:
    router.route(queries[0])  # warm-up: first call pays lazy initialisation
    out = []
    for i in range(n):
        t0 = time.perf_counter()
        router.route(queries[i % len(queries)])
        out.append((time.perf_counter() - t0) * 1000.0)
    return np.asarray(out)


# One fresh process loads the bundled LM and builds a channel-mode prompt router on a built-in pool,
# printing the seconds of each step as JSON: what a `moira route --router prompt` start pays.
_LOAD_SCRIPT = """
import json, time
t0 = time.perf_counter()
import torch, transformers  # noqa: F401
t1 = time.perf_counter()
from moira.routers.lm import default_lm
lm = default_lm()
t2 = time.perf_counter()
from moira.experts import load_pool
from moira.routers import make_router
router = make_router("prompt", load_pool("libero-spatial-goal"), backend=lm)
router.route("put the black bowl on the plate")
t3 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "load_s": t2 - t1, "router_ready_s": t3 - t1, "total_s": t3 - t0,
                  "cpu_s": time.process_time()}))
"""


def lm_start_times(cache_dir: str | None = None) -> dict[str, Any]:
    """Cold and warm start of the bundled SmolLM2 prompt router, each in a fresh process.

    Cold: an empty converted-weights cache (the GGUF file is dequantised and the cache written).
    Warm: the same cache again (safetensors read). ``load_s`` is the model + tokenizer load,
    ``router_ready_s`` adds building the router and its first decision; imports are apart.
    """
    import json
    import os
    import subprocess
    import sys
    import tempfile

    folder = cache_dir or tempfile.mkdtemp(prefix="moira-lm-cache-")
    env = {**os.environ, "MOIRA_CACHE_DIR": folder}
    out = {}
    for which in ("cold", "warm"):
        res = subprocess.run([sys.executable, "-c", _LOAD_SCRIPT], env=env, capture_output=True, text=True, check=True)
        out[which] = json.loads(res.stdout.strip().splitlines()[-1])
    if cache_dir is None:
        import shutil

        shutil.rmtree(folder, ignore_errors=True)
    return out


def bench_routing(
    routers: list[str], embedding_sizes: list[int], lm_sizes: list[int], queries: int = 20,
    lm_start: bool = True,
) -> dict[str, Any]:
    """Measure per-query latency of each router at each pool size; return rows and a summary."""
    from moira.routers import make_router

    plan = [(r, k) for r in routers for k in (embedding_sizes if r == "embedding" else lm_sizes)]
    rows = []
    with Progress(console=Console(stderr=True), transient=True) as bar:
        job = bar.add_task("routing bench", total=len(plan))
        for name, k in plan:
            bar.update(job, description=f"{name} K={k}")
            pool = synthetic_pool(k)
            cfg: dict[str, Any] = {"mode": "score"} if name == "prompt" else {}
            t0 = time.perf_counter()
            router = make_router(name, pool, **cfg)
            build_s = time.perf_counter() - t0
            lat = _time_router(router, QUERIES, queries)
            rows.append({"router": router.name, "kind": name, "K": k, "p50_ms": float(np.median(lat)),
                         "p95_ms": float(np.percentile(lat, 95)), "build_s": build_s, "n": len(lat)})
            bar.advance(job)
    summary: dict[str, Any] = {}
    for name in routers:
        mine = sorted((r for r in rows if r["kind"] == name), key=lambda r: r["K"])
        if len(mine) >= 2:
            lo, hi = mine[0], mine[-1]
            summary[f"{name}_p50_ms_K{lo['K']}"] = lo["p50_ms"]
            summary[f"{name}_p50_ms_K{hi['K']}"] = hi["p50_ms"]
            summary[f"{name}_p50_ratio_K{hi['K']}_over_K{lo['K']}"] = hi["p50_ms"] / lo["p50_ms"]
    if lm_start and any(r in ("prompt", "cascade") for r in routers):
        summary["lm_start"] = lm_start_times()
    return {
        "git_revision": git_revision(),
        "threads": torch.get_num_threads(),
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine()},
        "queries": queries,
        "rows": rows,
        "summary": summary,
    }
