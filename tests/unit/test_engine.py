"""The episode engine: mixed-expert batches, chunk brokering, re-routing, abstention, records, threads."""

from __future__ import annotations

import sys
import threading
import time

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


def test_a_rerouted_episode_drops_the_rest_of_its_old_chunk(backend):
    """The old chunk was planned for the old instruction: after a new prompt the next action is the
    first of the new expert's fresh chunk, not the rest of the old one."""
    eng = Engine(_router(), backend, replan_every=4)
    eng.start(DRAWER, episode_id="a")
    first = eng.step({"a": fake_observation(0.5)})["a"]
    assert first.expert == "drawer" and first.queried
    r = eng.step({"a": fake_observation(0.5, prompt=BOWL)})["a"]  # mid-chunk: 3 drawer actions were left
    assert r.routed and r.queried and r.expert == "bowl"
    np.testing.assert_array_equal(r.action, backend.expected("bowl", fake_observation(0.5))[0])
    nxt = eng.step({"a": fake_observation(9.0)})["a"]  # then the rest of the bowl chunk
    assert not nxt.queried
    np.testing.assert_array_equal(nxt.action, backend.expected("bowl", fake_observation(0.5))[1])


def test_each_episode_has_its_own_policy_state_and_a_stateful_policy_serves_one_at_a_time():
    from moira.engine import ExpertBusyError, PolicyBackend

    class Counter:
        """Keeps state for one episode: how many chunks it gave since its reset."""

        def __init__(self):
            self.n, self.resets = 0, 0

        def infer(self, obs):
            self.n += 1
            return {"actions": np.full((4, 2), self.n, np.float32)}

        def reset(self):
            self.n, self.resets = 0, self.resets + 1

    class Sessions:
        """Makes one Counter per episode."""

        def __init__(self):
            self.made = []

        def session(self):
            self.made.append(Counter())
            return self.made[-1]

    pool = tiny_pool()
    counters = {"drawer": Sessions(), "bowl": Counter(), "generalist": Counter()}
    eng = Engine(_router(), PolicyBackend(counters))
    eng.start(DRAWER, episode_id="a")
    eng.infer({"a": fake_observation()})
    eng.infer({"a": fake_observation()})
    eng.start(DRAWER, episode_id="b")  # robot b starting never resets robot a's state
    assert eng.infer({"a": fake_observation()})["a"].chunk[0, 0] == 3
    assert eng.infer({"b": fake_observation()})["b"].chunk[0, 0] == 1
    assert len(counters["drawer"].made) == 2
    # a policy without sessions keeps one episode's state: a second live episode on it is refused
    eng.start(BOWL, episode_id="c")
    with pytest.raises(ExpertBusyError, match="serves one episode at a time"):
        eng.start(BOWL, episode_id="d")
    assert "d" not in eng.live
    eng.end("c")  # free again, and reset for the next episode
    eng.start(BOWL, episode_id="d")
    assert counters["bowl"].resets == 2 and eng.infer({"d": fake_observation()})["d"].chunk[0, 0] == 1
    assert pool.ids  # (the pool's experts are the backend's)


def test_a_request_whose_episode_ended_before_it_ran_fails_and_leaks_no_policy_state():
    """plan -> end (a robot gone, the reaper) -> run: the row must not begin the ended episode again,
    which would hold a one-episode policy for a dead episode (every later episode refused) or leak
    a remote connection."""
    from moira.engine import PolicyBackend

    class OneEpisode:
        def infer(self, obs):
            return {"actions": np.zeros((4, 2), np.float32)}

        def reset(self):
            pass

    pool = tiny_pool()
    eng = Engine(_router(), PolicyBackend({e: OneEpisode() for e in pool.ids}))
    eng.start(DRAWER, episode_id="gone")
    plan = eng.plan({"gone": fake_observation()})
    eng.end("gone")
    with pytest.raises(Exception, match="has no state on expert 'drawer'"):
        eng.run(plan.jobs)
    eng.start(DRAWER, episode_id="next")  # the one-episode policy is free
    assert eng.infer({"next": fake_observation()})["next"].expert == "drawer"


def test_ended_episodes_records_stay_readable_in_a_bounded_log(backend):
    eng = Engine(_router(), backend, max_records=2)
    for eid in "abc":
        eng.start(DRAWER, episode_id=eid)
        eng.infer({eid: fake_observation()})
        eng.end(eid)
    assert eng.record("c").steps == 1 and eng.record("b").ended_s is not None
    with pytest.raises(UnknownNameError, match="episode 'a'"):
        eng.record("a")  # the oldest went
    eng.start(BOWL, episode_id="live")
    assert eng.record("live").ended_s is None


def test_a_job_whose_episode_ended_while_it_was_computed_is_dropped(backend):
    eng = Engine(_router(), backend)
    eng.start(DRAWER, episode_id="a")
    plan = eng.plan({"a": fake_observation(1.0)})
    result = eng.run(plan.jobs)
    eng.end("a")
    eng.start(BOWL, episode_id="a")  # the same id, a new episode
    assert eng.finish(plan.jobs, result) == {}
    assert eng.record("a").queries == 0


def test_batch_invariant_routes_and_serves_each_request_alone(backend):
    router = _router()
    calls = []
    real = router.route_batch
    router.route_batch = lambda texts, *a, **k: calls.append(list(texts)) or real(texts, *a, **k)
    eng = Engine(router, backend, batch_invariant=True)
    backend.batches.clear()
    out = eng.infer({"a": fake_observation(1.0, prompt=DRAWER), "b": fake_observation(2.0, prompt=BOWL)})
    assert calls == [[DRAWER], [BOWL]] and backend.batches == [["drawer"], ["bowl"]]
    assert {e: r.expert for e, r in out.items()} == {"a": "drawer", "b": "bowl"}
    assert eng.metadata()["batch_invariant"] is True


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


class SlowEcho(EchoBackend):
    """An EchoBackend whose forward pass lets other threads run in the middle of an engine call."""

    def infer_batch(self, observations, expert_ids, episode_ids=None):
        time.sleep(0.002)
        return super().infer_batch(observations, expert_ids, episode_ids)


def _threaded(fn, n, phases=1):
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as CPython allows: races show up here
    try:
        for _ in range(phases):
            start = threading.Barrier(n)
            threads = [threading.Thread(target=fn, args=(k, start)) for k in range(n)]
            for th in threads:
                th.start()
            for th in threads:
                th.join(timeout=60)
    finally:
        sys.setswitchinterval(interval)


def test_threads_never_get_each_others_actions():
    backend = SlowEcho(tiny_pool().ids)
    eng = Engine(_router(), backend)
    errors: list[str] = []

    def robot(k: int, start) -> None:
        start.wait()
        prompt = DRAWER if k % 2 else BOWL
        expert = "drawer" if k % 2 else "bowl"
        for t in range(20):
            obs = fake_observation(float(k * 100 + t), prompt=prompt)
            r = eng.infer({f"robot-{k}": obs})[f"robot-{k}"]
            if r.expert != expert or not np.array_equal(r.chunk, backend.expected(expert, obs)):
                errors.append(f"robot {k} step {t}")

    _threaded(robot, 6)
    assert not errors and len(eng.live) == 6


def test_threads_stepping_one_episode_hand_out_each_action_once_and_query_once_per_chunk():
    """Several callers stepping the same episode: each call is atomic, so the chunk's actions are
    handed out in order, each once, and the expert is queried once per chunk. Without the engine's
    lock two calls see the same used-up chunk and both query (the slow forward pass lets them
    interleave), or hand out one action twice."""
    backend = SlowEcho(tiny_pool().ids, horizon=4)
    eng = Engine(_router(), backend, replan_every=4)
    eng.start(DRAWER, episode_id="shared")
    got: list[float] = []
    lock = threading.Lock()

    def caller(k: int, start) -> None:
        start.wait()
        for _ in range(10):
            r = eng.step({"shared": fake_observation(0.0)})["shared"]
            with lock:
                got.append(float(r.action[0]))

    _threaded(caller, 4)
    rec = eng.record("shared")
    assert rec.steps == 40 and rec.queries == 10  # one query per 4 actions
    # every chunk's four actions (0, .01, .02, .03 after the expert's offset), each handed out once
    assert sorted(round(a % 1, 2) for a in got) == sorted([0.0, 0.01, 0.02, 0.03] * 10)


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


def test_batch_invariant_actions_are_bitwise_the_same_in_any_batch_composition(tmp_path):
    """16 robots send one (prompt, observation) while others come and go in the same batches: with
    the option on, each gets bitwise the chunk it gets alone (real PEFT adapters, multi-LoRA)."""
    import torch

    from moira.engine import RegimeBackend
    from moira.serving import make_regime
    from moira.testing.serving import AdapterSpec, TinyMLP, write_random_adapters

    pool = tiny_pool()
    backbone = TinyMLP(d_in=3, hidden=64, d_out=8)
    adapters = write_random_adapters(backbone, tmp_path, [AdapterSpec(seed=s, targets=("layers.0", "layers.1", "head"))
                                                          for s in range(3)], pool.ids)
    regime = make_regime("multi-lora", backbone, adapters)

    def encode(observations):
        return torch.from_numpy(np.stack([np.asarray(o["observation/state"], np.float32) for o in observations]))

    def decode(out):
        return out.detach().numpy().reshape(-1, 4, 2)

    eng = Engine(_router(), RegimeBackend(regime, encode, decode, 4, 2), batch_invariant=True)
    rng = np.random.default_rng(0)
    probe = {"observation/state": rng.normal(size=3).astype(np.float32), "prompt": DRAWER}
    alone = eng.infer({"probe": probe})["probe"].chunk.copy()
    texts = [DRAWER, BOWL, "close the bottom drawer"]
    for trial in range(16):
        others = {f"o{trial}-{k}": {"observation/state": rng.normal(size=3).astype(np.float32), "prompt": texts[k % 3]}
                  for k in range(int(rng.integers(1, 12)))}
        batch = {**others, f"robot-{trial}": dict(probe)}
        order = list(batch)
        rng.shuffle(order)
        out = eng.infer({e: batch[e] for e in order})
        assert out[f"robot-{trial}"].chunk.tobytes() == alone.tobytes()  # bitwise: the property under test
