"""LeRobot experts: actions equal LeRobot's own inference (PeftModel) in every regime, routing picks
each adapter, switching mid-run, and a closed-loop smoke run in Meta-World."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from moira.engine import Engine, backend_for_pool
from moira.experts.pool import ExpertPool
from moira.routers import make_router
from moira.serving import regime_names

TASKS = ("push-v3", "reach-v3")  # as in conftest.py


def _reference(base, adapter, state, task):
    """LeRobot's own inference: the policy class from_pretrained, PeftModel on it, its processors."""
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    policy = ACTPolicy.from_pretrained(str(base))
    if adapter is not None:
        from peft import PeftModel

        policy = PeftModel.from_pretrained(policy, str(adapter))
    policy.eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(base))
    x = torch.from_numpy(np.asarray(state, dtype=np.float32))
    batch = pre({"observation.state": x, "observation.environment_state": x, "task": task})
    with torch.inference_mode():
        return post(policy.predict_action_chunk(batch)).numpy()[0]


def _obs(seed, prompt):
    return {"observation/state": np.random.default_rng(seed).normal(size=39).astype(np.float32), "prompt": prompt}


def _pool(base, adapters, by_task, inputs):
    experts = [{
        "id": f"act_{t.split('-')[0]}", "name": f"ACT {t}",
        "descriptions": {"simple": by_task[t], "abstract": by_task[t]},
        "examples": [by_task[t]], "tasks": [t],
        "policy": {"kind": "lerobot", "path": str(base), "adapter": str(adapters[t]), "inputs": inputs},
    } for t in TASKS]
    return ExpertPool.from_dict({"name": "lerobot-mw", "experts": experts,
                                 "routing": {"router": "embedding", "descriptions": "examples"}})


@pytest.mark.parametrize("regime", regime_names())
def test_actions_equal_lerobot_peft_inference_in_every_regime(lerobot_experts, inputs, regime):
    from moira.engine.lerobot_backend import lerobot_backend

    _, base, adapters, by_task = lerobot_experts
    backend = lerobot_backend(base, {"push": adapters["push-v3"], "reach": adapters["reach-v3"], "bare": None},
                              regime=regime, inputs=inputs)
    ids = ["push", "reach", "push", "bare", "reach"]
    folder = {"push": adapters["push-v3"], "reach": adapters["reach-v3"], "bare": None}
    obs = [_obs(i, by_task["push-v3"] if e != "reach" else by_task["reach-v3"]) for i, e in enumerate(ids)]
    mixed = backend.infer_batch(obs, ids)  # one mixed-expert batch
    assert mixed.shape == (5, 4, 4) and mixed.dtype == np.float32
    for i, e in enumerate(ids):
        ref = _reference(base, folder[e], obs[i]["observation/state"], obs[i]["prompt"])
        np.testing.assert_allclose(mixed[i], ref, atol=1e-5)
        one = backend.infer_batch([obs[i]], [e])  # a single-expert batch, after a switch
        np.testing.assert_allclose(one[0], ref, atol=1e-5)
    # The adapters really differ, so equality above is not the backbone twice.
    assert np.abs(mixed[0] - backend.infer_batch([obs[0]], ["reach"])[0]).max() > 1e-3


def test_lerobot_policy_select_action_queue_and_reset(lerobot_experts, inputs):
    from moira.policies.lerobot import LeRobotPolicy

    _, base, adapters, by_task = lerobot_experts
    policy = LeRobotPolicy(base, adapters["push-v3"], inputs=inputs)
    obs = _obs(0, by_task["push-v3"])
    chunk = policy.infer(obs)["actions"]
    np.testing.assert_allclose(chunk, _reference(base, adapters["push-v3"], obs["observation/state"], obs["prompt"]), atol=1e-5)
    policy.reset()
    first = [policy.select_action(obs) for _ in range(4)]  # LeRobot's queue hands out the chunk
    np.testing.assert_allclose(np.stack(first), chunk, atol=1e-5)
    policy.drop_queued_actions()
    np.testing.assert_allclose(policy.select_action(_obs(1, obs["prompt"])),
                               policy.infer(_obs(1, obs["prompt"]))["actions"][0], atol=1e-5)


def test_missing_input_is_a_clear_error(lerobot_experts):
    from moira.errors import InputError
    from moira.engine.lerobot_backend import lerobot_backend

    _, base, adapters, _ = lerobot_experts
    backend = lerobot_backend(base, {"push": adapters["push-v3"]})  # no inputs mapping for the env state
    with pytest.raises(InputError, match="observation.environment_state"):
        backend.check_observation({"observation/state": np.zeros(39, np.float32), "prompt": "x"})
    with pytest.raises(InputError, match="shape"):
        backend.check_observation({"observation/state": np.zeros(5), "observation/environment_state": np.zeros(39)})


@pytest.mark.parametrize("regime", ["multi-lora", "disk-swap"])
def test_routing_picks_each_adapter_and_switches_mid_run(lerobot_experts, inputs, regime):
    _, base, adapters, by_task = lerobot_experts
    pool = _pool(base, adapters, by_task, inputs)
    engine = Engine(make_router(None, pool), backend_for_pool(pool, regime=regime), replan_every=2)
    push, reach = by_task["push-v3"], by_task["reach-v3"]
    assert engine.start(push, episode_id="a").expert_id == "act_push"
    assert engine.start(reach, episode_id="b").expert_id == "act_reach"
    o = _obs(3, push)
    out = engine.step({"a": o, "b": {**o, "prompt": reach}})  # one batch, two adapters
    np.testing.assert_allclose(out["a"].chunk, _reference(base, adapters["push-v3"], o["observation/state"], push), atol=1e-5)
    np.testing.assert_allclose(out["b"].chunk, _reference(base, adapters["reach-v3"], o["observation/state"], reach), atol=1e-5)
    # Mid-run the instruction of "a" changes: it is re-routed and served by the other adapter.
    out = engine.step({"a": {**o, "prompt": reach}})
    assert out["a"].routed and out["a"].expert == "act_reach" and out["a"].queried
    np.testing.assert_allclose(out["a"].chunk, _reference(base, adapters["reach-v3"], o["observation/state"], reach), atol=1e-5)
    rec = engine.end("a")
    assert [d["expert"] for d in rec.decisions] == ["act_push", "act_reach"]


def test_closed_loop_smoke_in_metaworld(lerobot_experts, inputs):
    from moira.data.metaworld_env import new_env, reset_to

    _, base, adapters, by_task = lerobot_experts
    pool = _pool(base, adapters, by_task, inputs)
    engine = Engine(make_router(None, pool), backend_for_pool(pool, regime="multi-lora"), replan_every=2)
    envs, obs = {}, {}
    for t in TASKS:
        envs[t] = new_env(t)
        obs[t] = reset_to(envs[t], t, seed=7, episode=0)
        assert engine.start(by_task[t], episode_id=t).expert_id == f"act_{t.split('-')[0]}"
    for _ in range(12):
        out = engine.step({t: {"observation/state": obs[t]} for t in TASKS})
        for t in TASKS:
            a = out[t].action
            assert a.shape == (4,) and np.isfinite(a).all()
            obs[t], *_ = envs[t].step(np.clip(a, -1, 1))
    for t in TASKS:
        rec = engine.end(t)
        assert rec.steps == 12 and rec.queries == 6
        envs[t].close()
