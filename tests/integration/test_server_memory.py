"""The server's memory stays bounded whatever its robots send: 10,000 distinct prompts at the length
limit, each a new episode (routed, embedded, recorded), grow a real server process's RSS by no more
than its caches' documented bound (``--cache-mb`` for each of the route cache, the instruction-
embedding cache and the ended-episode log, plus slack for the allocator).

Measured from outside on a real server process over the test doubles (``moira.testing.tiny_server``:
no model to load, so 10,000 requests take seconds). Unbounded, the three would hold ~120 MB here.
"""

from __future__ import annotations

import numpy as np
import pytest

from moira import wire
from moira.server.process import ServerProcess

pytestmark = pytest.mark.integration

LIMIT = 4096
CACHE_MB = 2
# Three caches at CACHE_MB each, and what the allocator keeps around (freed blocks not returned).
BOUND_MB = 3 * CACHE_MB + 24


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS in /proc")


def test_ten_thousand_distinct_prompts_at_the_limit_leave_memory_bounded():
    pytest.importorskip("websockets")
    from websockets.sync.client import connect

    args = ["--max-prompt-chars", str(LIMIT), "--cache-mb", str(CACHE_MB)]
    with ServerProcess(args, module=["moira.testing.tiny_server"], timeout_s=120) as srv:
        assert srv.proc is not None
        with connect(f"ws://127.0.0.1:{srv.port}", max_size=None) as ws:
            ws.recv()
            state = np.zeros(3, np.float32)

            def send(i: int) -> None:
                prompt = f"open the drawer {i} " + "x" * LIMIT
                ws.send(wire.packb({"observation/state": state, "prompt": prompt[:LIMIT]}))
                reply = ws.recv()
                assert not isinstance(reply, str), reply
                assert wire.unpackb(reply)["actions"].shape == (4, 2)

            for i in range(500):  # warm: imports, first allocations
                send(i)
            before = _rss_mb(srv.proc.pid)
            for i in range(500, 10_500):
                send(i)
            after = _rss_mb(srv.proc.pid)
        # one prompt over the limit is refused, naming it
        with connect(f"ws://127.0.0.1:{srv.port}", max_size=None) as ws:
            ws.recv()
            ws.send(wire.packb({"observation/state": state, "prompt": "x" * (LIMIT + 1)}))
            assert f"limit of {LIMIT}" in ws.recv()
    assert after - before <= BOUND_MB, f"RSS grew {after - before:.1f} MB over 10,000 prompts (bound {BOUND_MB} MB)"
