"""The episode engine: mixed-expert batches, chunk brokering, re-routing, abstention, records, threads."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from moira.engine import Engine
from moira.errors import AbstentionError, ConfigError, InputError, UnknownNameError
from moira.routers import make_router
from moira.testing import EchoBackend, fake_observation, hashing_encoder, tiny_pool

DRAWER, BOWL = "open the top drawer", "put the black bowl on the plate"


def _router(pool=None, **kw):
    return make_router("embedding", pool or tiny_pool(), encoder=hashing_encoder(512), descriptions="examples",
                       cache=False, **kw)


@pytest.fixture
def backend():
    return EchoBackend(tiny_pool().ids)


def test_one_batch_serves_every_episode_with_its_own_expert(backend):
    eng = Engine(_router(), backend)
    eng.start(DRAWER, episode_id="a")
    eng.start(BOWL, episode_id="b")
    backend.batches.clear()
    out = eng.infer({"a": fake_observation(0.5), "b": fake_observation(0.25)})
    assert backend.batches == [["drawer", "bowl"]]  # one call, two experts
    assert out["a"].expert == "drawer" and out["b"].expert == "bowl"
    np.testing.assert_array_equal(out["a"].chunk, backend.expected("drawer", fake_observation(0.5)))
    np.testing.assert_array_equal(out["b"].chunk, backend.expected("bowl", fake_observation(0.25)))
    assert out["a"].timing["batch_size"] == 2 and out["a"].queried


def test_step_brokers_chunks_and_replans_every_k(backend):
    eng = Engine(_router(), backend, replan_every=2)
    eng.start(DRAWER, episode_id="a")
    backend.batches.clear()
    actions, queried = [], []
    for t in range(5):
        r = eng.step({"a": fake_observation(float(t))})["a"]
        actions.append(r.action[0])
        queried.append(r.queried)
    assert queried == [True, False, True, False, True]
    # Step t executes action t % 2 of the chunk planned at step t - t % 2.
    assert np.allclose(actions, [0.0, 0.01, 2.0, 2.01, 4.0])
    rec = eng.end("a")
    assert rec.steps == 5 and rec.queries == 3


def test_step_queries_only_episodes_at_a_replanning_point(backend):
    eng = Engine(_router(), backend, replan_every=2)
    eng.start(DRAWER, episode_id="a")
    eng.step({"a": fake_observation()})
    eng.start(BOWL, episode_id="b")
    backend.batches.clear()
    out = eng.step({"a": fake_observation(), "b": fake_observation()})
    assert backend.batches == [["bowl"]] and not out["a"].queried and out["b"].queried


def test_prompt_change_reroutes_and_the_record_keeps_both_decisions(backend):
    eng = Engine(_router(), backend)
    first = eng.infer({"r1": fake_observation(prompt=DRAWER)})["r1"]  # unknown id + prompt: starts it
    assert first.routed and first.expert == "drawer" and first.timing["route_ms"] > 0
    same = eng.infer({"r1": fake_observation(prompt=DRAWER)})["r1"]
    assert not same.routed and same.timing["route_ms"] == 0
    changed = eng.infer({"r1": fake_observation(prompt=BOWL)})["r1"]
    assert changed.routed and changed.expert == "bowl"
    rec = eng.end("r1")
    assert [d["expert"] for d in rec.decisions] == ["drawer", "bowl"]
    assert [d["step"] for d in rec.decisions] == [0, 2]
    assert rec.expert == "bowl" and {"scores", "confidence", "abstained", "fallback"} <= set(rec.decision)


def test_new_and_changed_prompts_of_one_batch_are_routed_in_one_call(backend):
    router = _router()
    calls = []
    real = router.route_batch
    router.route_batch = lambda texts, *a, **k: calls.append(list(texts)) or real(texts, *a, **k)
    eng = Engine(router, backend)
    eng.start(DRAWER, episode_id="old")
    calls.clear()
    out = eng.infer({"new1": fake_observation(prompt=DRAWER), "new2": fake_observation(prompt=BOWL),
                     "old": fake_observation(prompt=BOWL)})
    assert calls == [[DRAWER, BOWL, BOWL]]  # two new episodes and one re-route: one routing call
    assert {e: r.expert for e, r in out.items()} == {"new1": "drawer", "new2": "bowl", "old": "bowl"}
    assert all(r.routed and r.timing["route_ms"] > 0 for r in out.values())
    assert [d["expert"] for d in eng.end("old").decisions] == ["drawer", "bowl"]
    calls.clear()
    eng.infer({"new1": fake_observation(prompt=DRAWER), "new2": fake_observation()})
    assert calls == []  # nothing new to route


def test_abstained_decision_goes_to_the_fallback_or_is_refused(backend):
    eng = Engine(_router(threshold=1.0), backend)
    d = eng.start(DRAWER, episode_id="a")
    assert d.abstained and d.expert_id == "generalist" and "fallback" in d.flags
    assert eng.end("a").decision["fallback"] is True
    no_fallback = tiny_pool(fallback=None)
    eng = Engine(_router(no_fallback, threshold=1.0), EchoBackend(no_fallback.ids))
    with pytest.raises(AbstentionError, match="no fallback"):
        eng.start(DRAWER, episode_id="a")
    assert eng.live == []


def test_fallback_outside_the_routers_pool(backend):
    pool = tiny_pool(fallback=None).with_experts([e for e in tiny_pool() if e.id != "generalist"])
    eng = Engine(_router(pool, threshold=1.0), backend, fallback="generalist")
    assert eng.start(DRAWER).expert_id == "generalist"


def test_fixed_expert_and_refusals(backend):
    eng = Engine(_router(), backend)
    assert eng.start("anything", episode_id="x", expert_id="bowl").router == "fixed"
    with pytest.raises(UnknownNameError):
        eng.start("anything", expert_id="nope")
    with pytest.raises(UnknownNameError, match="live episode"):
        eng.infer({"ghost": fake_observation()})  # no prompt, not live
    with pytest.raises(InputError, match="shape"):
        eng.infer({"x": {"observation/state": np.zeros(7, dtype=np.float32)}})
    with pytest.raises(InputError, match="NaN"):
        eng.infer({"x": fake_observation(float("nan"))})
    with pytest.raises(InputError, match="empty"):
        eng.start("   ")
    with pytest.raises(ConfigError, match="does not serve"):
        Engine(_router(), EchoBackend(["drawer"]))
    with pytest.raises(InputError, match="replan_every"):
        Engine(_router(), backend, replan_every=9)


def test_reap_ends_idle_episodes(backend):
    eng = Engine(_router(), backend)
    eng.start(DRAWER, episode_id="a")
    assert [r.episode_id for r in eng.reap(idle_s=-1.0)] == ["a"] and eng.live == []


def test_threads_never_get_each_others_actions(backend):
    eng = Engine(_router(), backend)
    errors: list[str] = []

    def robot(k: int) -> None:
        prompt = DRAWER if k % 2 else BOWL
        expert = "drawer" if k % 2 else "bowl"
        for t in range(30):
            obs = fake_observation(float(k * 100 + t), prompt=prompt)
            r = eng.infer({f"robot-{k}": obs})[f"robot-{k}"]
            if r.expert != expert or not np.array_equal(r.chunk, backend.expected(expert, obs)):
                errors.append(f"robot {k} step {t}")

    threads = [threading.Thread(target=robot, args=(k,)) for k in range(6)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=30)
    assert not errors and len(eng.live) == 6


def test_metadata_describes_the_pool_and_the_actions(backend):
    meta = Engine(_router(), backend).metadata()
    assert meta["experts"] == tiny_pool().ids and meta["action_horizon"] == 4 and meta["action_dim"] == 2
    assert "observation/state" in meta["observation"]


@pytest.mark.parametrize("prompt", [np.array([DRAWER]), np.array([DRAWER, DRAWER]), [DRAWER]],
                         ids=["array-1", "array-2", "list"])
def test_a_prompt_that_is_no_string_is_refused_even_when_it_compares_equal_to_the_instruction(backend, prompt):
    """Old bug: the same-prompt fast path compared the prompt with the episode's instruction before
    checking it was a string; a one-element array of the instruction passed as the same prompt, and
    a longer one raised numpy's ambiguous-truth ValueError instead of InputError."""
    eng = Engine(_router(), backend)
    eng.start(DRAWER, episode_id="a")
    obs = fake_observation()
    obs["prompt"] = prompt
    with pytest.raises(InputError, match="must be a string"):
        eng.infer({"a": obs})
    with pytest.raises(InputError, match="must be a string"):
        eng.step({"a": obs})
    assert eng.infer({"a": fake_observation(prompt=np.str_(DRAWER))})["a"].expert == "drawer"  # a str subclass is a string
