"""The episode engine on the shipped Meta-World pool with the real MiniLM router and the real simulator:
two robots whose prompts change mid-episode are re-routed, and an abstained decision goes to the
fallback expert."""

import numpy as np
import pytest

pytest.importorskip("metaworld")
pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def parts():
    from moira.benchmarks.metaworld_bench import specialists_pool
    from moira.engine import backend_for_pool
    from moira.experts import load_pool
    from moira.routers import make_router

    pool = load_pool("metaworld")
    spool = specialists_pool(pool)
    router = make_router("embedding", spool, descriptions="examples")
    return pool, router, backend_for_pool(pool, regime="multi-lora", encoder=router.encoder)


def test_two_robots_change_prompts_mid_episode_and_are_rerouted(parts):
    from moira.data.metaworld_env import new_env, reset_to
    from moira.engine import Engine
    from moira.tasks.metaworld import task_by_id

    pool, router, backend = parts
    cat = task_by_id()
    engine = Engine(router, backend, replan_every=2, fallback="mw_generalist")
    plan = {"r1": ("drawer-open-v3", "push-v3"), "r2": ("button-press-topdown-v3", "pick-place-v3")}
    envs = {r: new_env(t0) for r, (t0, _) in plan.items()}
    obs = {r: reset_to(envs[r], plan[r][0], 1000, 0) for r in plan}
    experts: dict[str, list[str]] = {r: [] for r in plan}
    batches = []
    for t in range(12):
        phase = 0 if t < 6 else 1
        if t == 6:  # the robots get new tasks: a new prompt is the episode boundary the engine sees
            for r in plan:
                envs[r] = new_env(plan[r][1])
                obs[r] = reset_to(envs[r], plan[r][1], 1000, 0)
        out = engine.step({r: {"observation/state": np.asarray(obs[r], np.float32),
                               "prompt": cat[plan[r][phase]].instruction} for r in plan})
        batches.append(out["r1"].timing["batch_size"])
        for r in plan:
            experts[r].append(out[r].expert)
            assert out[r].action.shape == (4,) and np.isfinite(out[r].action).all()
            obs[r] = envs[r].step(out[r].action)[0]
    for r, (t0, t1) in plan.items():
        want0, want1 = pool.expert_for_task(t0), pool.expert_for_task(t1)
        assert set(experts[r][:6]) == {want0} and set(experts[r][6:]) == {want1}, (r, experts[r])
        rec = engine.end(r)
        assert [d["expert"] for d in rec.decisions] == [want0, want1]
        assert [d["step"] for d in rec.decisions] == [0, 6]
        assert rec.steps == 12 and rec.queries == 6  # re-planned every 2 actions
    assert max(batches) == 2  # both robots' queries went in one batch


def test_abstained_decision_runs_the_fallback_expert(parts):
    from moira.engine import Engine
    from moira.routers import make_router

    pool, router, backend = parts
    strict = make_router("embedding", router.pool, descriptions="examples", threshold=1.0, encoder=router.encoder)
    engine = Engine(strict, backend, fallback="mw_generalist")
    d = engine.start("make me a sandwich", episode_id="x")
    assert d.abstained and d.expert_id == "mw_generalist" and "fallback" in d.flags
    out = engine.step({"x": {"observation/state": np.zeros(39, np.float32), "prompt": "make me a sandwich"}})["x"]
    assert out.expert == "mw_generalist"
    assert engine.end("x").decision["fallback"] is True
