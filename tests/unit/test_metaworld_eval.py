"""The closed-loop runner's policy side on the shipped pool (no simulator): every serving regime gives
the same action chunks, mixed-expert batches equal per-expert calls, the bare backbone differs."""

import numpy as np
import pytest

from moira.benchmarks.metaworld_eval import BACKBONE, PoolRunner
from moira.encoders import HashingEncoder
from moira.experts import load_pool

ENC = HashingEncoder(384)
EXPERTS = ["mw_push", "mw_grasp", BACKBONE, "mw_generalist", "mw_press", "mw_articulate"]


@pytest.fixture(scope="module")
def inputs():
    states = np.random.default_rng(0).normal(size=(len(EXPERTS), 39)).astype(np.float32)
    return states, ["push the puck to the goal"] * len(EXPERTS)


@pytest.mark.parametrize("regime", ["disk-swap", "resident"])
def test_regimes_agree_with_multi_lora(regime, inputs):
    pool = load_pool("metaworld")
    ref = PoolRunner(pool, "multi-lora", encoder=ENC).act(*inputs, EXPERTS)
    got = PoolRunner(pool, regime, encoder=ENC).act(*inputs, EXPERTS)
    assert ref.shape == (len(EXPERTS), 4, 4)
    np.testing.assert_allclose(got, ref, atol=1e-4)


def test_mixed_batch_equals_single_expert_calls(inputs):
    runner = PoolRunner(load_pool("metaworld"), encoder=ENC)
    states, prompts = inputs
    mixed = runner.act(states, prompts, EXPERTS)
    for i, e in enumerate(EXPERTS):
        np.testing.assert_allclose(mixed[i], runner.act(states[i : i + 1], prompts[:1], [e])[0], atol=1e-5)
    assert not np.allclose(mixed[2], runner.act(states[2:3], prompts[:1], ["mw_push"])[0])


def test_policy_protocol_through_the_regime(inputs):
    runner = PoolRunner(load_pool("metaworld"), encoder=ENC)
    states, prompts = inputs
    out = runner.policy("mw_push").infer({"observation/state": states[0], "prompt": prompts[0]})
    np.testing.assert_allclose(out["actions"], runner.act(states[:1], prompts[:1], ["mw_push"])[0], atol=1e-5)
