"""``moira bench server``'s cross-talk check, without a server: a reply is compared with what the
router decides now and what that expert computes, never with what a route cache says."""

from __future__ import annotations

import numpy as np

from moira.benchmarks.server_bench import cross_talk
from moira.engine import Engine
from moira.routers import make_router
from moira.testing import EchoBackend, hashing_encoder, tiny_pool

DRAWER, BOWL = "open the top drawer", "put the black bowl on the plate"


def _rows(backend, states, prompts, expert_of):
    rows = []
    for c, ps in enumerate(prompts):
        for k, p in enumerate(ps):
            for s in range(states.shape[2]):
                e = expert_of[p]
                rows.append({"prompt": p, "state": states[c, k, s], "expert": e,
                             "actions": backend.expected(e, {"observation/state": states[c, k, s]})})
    return rows


def test_a_wrong_decision_in_both_route_caches_is_still_counted_as_cross_talk():
    """Old gap: the reference expert came from the in-process engine's own route cache, the same code
    as the server's, so a cached decision that had gone wrong on both sides agreed with itself."""
    pool = tiny_pool()
    backend = EchoBackend(pool.ids)
    router = make_router("embedding", pool, encoder=hashing_encoder(512), descriptions="examples", cache=False)
    engine = Engine(router, backend, route_cache=8)
    states = np.random.default_rng(0).uniform(-1, 1, size=(2, 1, 3, 3)).astype(np.float32)
    prompts = [[DRAWER], [BOWL]]
    right = {p: d.expert_id for p, d in zip((DRAWER, BOWL), engine.route([DRAWER, BOWL]), strict=True)}
    assert right == {DRAWER: "drawer", BOWL: "bowl"}
    assert cross_talk(engine, _rows(backend, states, prompts, right))[0] == 0

    # The drawer instruction's cached decision now names the bowl expert; a server with the same
    # wrong entry serves the bowl expert's actions to the drawer robot.
    held = engine.route_cache._items
    held.put({DRAWER: held.take([BOWL])[BOWL]})
    wrong = {DRAWER: "bowl", BOWL: "bowl"}
    assert engine.route([DRAWER])[0].expert_id == "bowl"
    bad, _ = cross_talk(engine, _rows(backend, states, prompts, wrong))
    assert bad == 3  # the drawer robot's 3 replies
