"""The engine's route cache: a repeated instruction is not routed again, and nothing else changes."""

from __future__ import annotations

import threading

import pytest

from moira.engine import Engine, RouteCache
from moira.engine.route_cache import decision_bytes
from moira.errors import AbstentionError, InputError
from moira.routers import make_router
from moira.testing import EchoBackend, fake_observation, hashing_encoder, tiny_pool

DRAWER, BOWL = "open the top drawer", "put the black bowl on the plate"


class CountingRouter:
    """Wraps a router and records every text it was asked to route."""

    def __init__(self, router):
        self.inner, self.pool, self.name = router, router.pool, router.name
        self.threshold = router.threshold
        self.asked: list[str] = []

    def route(self, text, exclude_task=None):
        return self.route_batch([text])[0]

    def route_batch(self, texts, exclude_tasks=None):
        self.asked += list(texts)
        return self.inner.route_batch(texts)


def _router(pool=None, **kw):
    return CountingRouter(make_router("embedding", pool or tiny_pool(), encoder=hashing_encoder(512),
                                      descriptions="examples", cache=False, **kw))


def test_lru_keeps_capacity_and_evicts_the_least_recently_used():
    r = _router()
    cache = RouteCache(2)
    cache.route([DRAWER, BOWL], r.route_batch)
    cache.route([DRAWER], r.route_batch)  # DRAWER is now the most recent
    cache.route(["go to the kitchen"], r.route_batch)  # evicts BOWL
    assert len(cache) == 2
    r.asked.clear()
    cache.route([DRAWER, BOWL], r.route_batch)
    assert r.asked == [BOWL]
    stats = cache.stats()
    assert {k: stats[k] for k in ("hits", "misses", "size", "capacity")} == {"hits": 2, "misses": 4, "size": 2, "capacity": 2}
    assert 0 < stats["bytes"] == cache.nbytes <= stats["max_bytes"]


def test_a_hit_is_the_same_decision_flagged_cached_with_its_own_lookup_time():
    r = _router()
    cache = RouteCache(8)
    fresh = cache.route([DRAWER], r.route_batch)[0]
    hit = cache.route([DRAWER], r.route_batch)[0]
    assert "cached" not in fresh.flags and "cached" in hit.flags
    assert (hit.expert_id, hit.scores, hit.confidence, hit.abstained) == (fresh.expert_id, fresh.scores,
                                                                          fresh.confidence, fresh.abstained)


def test_a_text_repeated_within_one_call_is_routed_once():
    r = _router()
    out = RouteCache(8).route([DRAWER, BOWL, DRAWER, DRAWER], r.route_batch)
    assert r.asked == [DRAWER, BOWL]
    assert [d.expert_id for d in out] == ["drawer", "bowl", "drawer", "drawer"]


def test_a_failing_router_stores_nothing():
    cache = RouteCache(8)

    def broken(texts):
        raise RuntimeError("the LM endpoint is down")

    with pytest.raises(RuntimeError, match="down"):
        cache.route([DRAWER], broken)
    assert len(cache) == 0


def test_the_cache_is_bounded_in_bytes_not_only_in_entries():
    """Long prompts (or a large pool's scores) weigh more: the cache keeps fewer, never more memory."""
    r = _router()
    long = [f"{DRAWER} {'please ' * 400}{i}" for i in range(3)]  # ~2.8 kB texts
    one = decision_bytes(r.inner.route(long[0]))
    cache = RouteCache(100, max_bytes=int(2.5 * one))
    cache.route(long, r.route_batch)
    assert len(cache) == 2 and cache.nbytes <= 2.5 * one  # the least recent went
    r.asked.clear()
    cache.route(long[1:], r.route_batch)
    assert r.asked == []
    cache.route(long[:1], r.route_batch)
    assert r.asked == long[:1] and len(cache) == 2
    # a decision weighs its text: the same decision of a short text weighs much less
    assert decision_bytes(r.inner.route(DRAWER)) < one / 3


def test_a_hit_is_a_copy_no_episode_shares_a_score_map_with_another():
    r = _router()
    cache = RouteCache(8)
    first = cache.route([DRAWER], r.route_batch)[0]
    hit = cache.route([DRAWER], r.route_batch)[0]
    hit.scores["drawer"] = -99.0
    hit.probabilities.clear()
    again = cache.route([DRAWER], r.route_batch)[0]
    assert again.scores == first.scores and again.probabilities == first.probabilities


def test_a_changed_router_or_threshold_never_answers_from_old_decisions():
    pool = tiny_pool()
    eng = Engine(_router(pool), EchoBackend(pool.ids), route_cache=8)
    assert not eng.route([DRAWER])[0].abstained
    eng.router.inner.threshold = 1.0  # the same router object, a stricter threshold
    eng.router.threshold = 1.0
    d = eng.route([DRAWER])[0]
    assert d.abstained and "cached" not in d.flags
    eng.router = _router(pool)  # another router: the old one's decisions are gone
    d = eng.route([DRAWER])[0]
    assert not d.abstained and "cached" not in d.flags
    assert eng.router.asked == [DRAWER]


def test_capacity_must_be_positive():
    with pytest.raises(ValueError, match="at least 1"):
        RouteCache(0)


def test_engine_routes_each_instruction_once_across_episodes_and_robots():
    r = _router()
    eng = Engine(r, EchoBackend(tiny_pool().ids), route_cache=16)
    eng.infer({"a": fake_observation(prompt=DRAWER), "b": fake_observation(prompt=BOWL)})
    eng.infer({"a": fake_observation(prompt=BOWL), "b": fake_observation(prompt=DRAWER)})  # both re-route
    eng.start(DRAWER, episode_id="c")
    assert r.asked == [DRAWER, BOWL]
    out = eng.infer({"a": fake_observation(), "b": fake_observation(), "c": fake_observation()})
    assert {e: s.expert for e, s in out.items()} == {"a": "bowl", "b": "drawer", "c": "drawer"}
    rec = eng.end("a")
    assert [d["expert"] for d in rec.decisions] == ["drawer", "bowl"]
    assert "cached" in rec.decisions[1]["flags"]
    assert eng.route_cache.stats()["hits"] == 3


def test_engine_without_a_cache_routes_every_time():
    r = _router()
    eng = Engine(r, EchoBackend(tiny_pool().ids))
    assert eng.route_cache is None
    eng.start(DRAWER, episode_id="a")
    eng.start(DRAWER, episode_id="b")
    assert r.asked == [DRAWER, DRAWER]
    with pytest.raises(InputError, match="route_cache"):
        Engine(r, EchoBackend(tiny_pool().ids), route_cache=-1)


def test_a_cached_abstention_still_goes_to_the_fallback_or_is_refused_each_time():
    eng = Engine(_router(threshold=1.0), EchoBackend(tiny_pool().ids), route_cache=4)
    for eid in ("a", "b"):
        d = eng.start(DRAWER, episode_id=eid)
        assert d.abstained and d.expert_id == "generalist" and "fallback" in d.flags
    no_fallback = tiny_pool(fallback=None)
    eng = Engine(_router(no_fallback, threshold=1.0), EchoBackend(no_fallback.ids), route_cache=4)
    for eid in ("a", "b"):  # the second refusal comes from the cached decision
        with pytest.raises(AbstentionError, match="no fallback"):
            eng.start(DRAWER, episode_id=eid)
    assert eng.route_cache.stats()["hits"] == 1 and eng.live == []


def test_concurrent_callers_get_their_own_decisions():
    eng = Engine(_router(), EchoBackend(tiny_pool().ids), route_cache=2)  # small: evictions race too
    texts = [DRAWER, BOWL, "open the top drawer please", "put the bowl on the plate"]
    want = {t: d.expert_id for t, d in zip(texts, Engine(_router(), EchoBackend(tiny_pool().ids)).route(texts), strict=True)}
    errors = []

    def work(k):
        try:
            for i in range(60):
                t = texts[(i + k) % len(texts)]
                if eng.route([t])[0].expert_id != want[t]:
                    errors.append(t)
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(repr(err))

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert errors == []
    s = eng.route_cache.stats()
    assert s["hits"] + s["misses"] == 240 and s["size"] <= 2


def test_decide_cached_answers_only_from_the_cache_and_applies_the_fallback_rule():
    r = _router()
    eng = Engine(r, EchoBackend(tiny_pool().ids), route_cache=4)
    assert eng.decide_cached(DRAWER) is None and r.asked == []  # not held: nothing routed, nothing counted
    assert eng.route_cache.stats()["hits"] == 0
    eng.decide([DRAWER])
    d = eng.decide_cached(DRAWER)
    assert d.expert_id == "drawer" and "cached" in d.flags and r.asked == [DRAWER]
    assert eng.route_cache.stats()["hits"] == 1
    eng.swap(_router())  # another router: what the old one decided is not answered
    assert eng.decide_cached(DRAWER) is None
    no_fallback = tiny_pool(fallback=None)
    eng = Engine(_router(no_fallback, threshold=1.0), EchoBackend(no_fallback.ids), route_cache=4)
    eng.decide([DRAWER])
    assert isinstance(eng.decide_cached(DRAWER), AbstentionError)
    assert Engine(_router(), EchoBackend(tiny_pool().ids)).decide_cached(DRAWER) is None  # no cache


def test_a_decision_the_old_router_makes_during_a_swap_is_never_answered_for_the_new_one():
    old, new = _router(), _router()
    eng = Engine(old, EchoBackend(tiny_pool().ids), route_cache=8)
    gate, entered = threading.Event(), threading.Event()
    real = old.route_batch

    def slow(texts, *a):
        out = real(texts)
        entered.set()
        assert gate.wait(10)
        return out

    old.route_batch = slow
    t = threading.Thread(target=lambda: eng.decide([DRAWER]))
    t.start()
    assert entered.wait(10)
    eng.swap(new)  # a pool reload while the old router is still deciding
    gate.set()
    t.join(10)
    assert len(eng.route_cache) == 0  # what the old router decided is not kept
    assert eng.decide_cached(DRAWER) is None
    # an old router's call that reached the cache only after the swap stores under its own key ...
    from moira.engine.episodes import _router_key

    eng.route_cache.route([DRAWER], real, key=_router_key(old))
    assert eng.decide_cached(DRAWER) is None  # ... and is never answered for the new router
    eng.decide([DRAWER])
    assert new.asked == [DRAWER] and "cached" in eng.decide_cached(DRAWER).flags


def test_a_decision_for_an_expert_the_pool_no_longer_has_is_routed_again_when_its_episode_begins():
    from moira.experts import ExpertPool
    from moira.testing import TINY_POOL

    pool = tiny_pool()
    eng = Engine(_router(pool), EchoBackend(pool.ids), route_cache=8)
    (d,) = eng.decide([BOWL])
    assert d.expert_id == "bowl"
    smaller = ExpertPool.from_dict({**TINY_POOL, "experts": [e for e in TINY_POOL["experts"] if e["id"] != "bowl"]})
    eng.swap(_router(smaller))  # "bowl" left the pool (a reload) after the decision was made
    plan = eng.plan({"r": fake_observation(prompt=BOWL)}, {"r": d})
    assert plan.jobs[0].expert != "bowl" and eng.live == ["r"]
