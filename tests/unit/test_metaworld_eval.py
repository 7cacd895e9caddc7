"""The closed-loop evaluation's policy side on the shipped pool, through the episode engine (no
simulator): every serving regime gives the same action chunks, mixed-expert batches equal per-expert
calls, the bare backbone is an expert of the regime and differs from the adapters."""

import numpy as np
import pytest

from moira.benchmarks.metaworld_bench import specialists_pool
from moira.benchmarks.metaworld_eval import predict_chunks
from moira.engine import BACKBONE_EXPERT, Engine, backend_for_pool
from moira.experts import load_pool
from moira.policies.metaworld_mlp import load_backbone
from moira.routers import make_router
from moira.testing import hashing_encoder

ENC = hashing_encoder(384)
EXPERTS = ["mw_push", "mw_grasp", BACKBONE_EXPERT, "mw_generalist", "mw_press", "mw_articulate"]


def _engine(regime: str = "multi-lora") -> Engine:
    pool = load_pool("metaworld")
    router = make_router("embedding", specialists_pool(pool), encoder=ENC, descriptions="examples", cache=False)
    return Engine(router, backend_for_pool(pool, regime=regime, encoder=ENC), fallback="mw_generalist")


@pytest.fixture(scope="module")
def inputs():
    states = np.random.default_rng(0).normal(size=(len(EXPERTS), 39)).astype(np.float32)
    return states, ["push the puck to the goal"] * len(EXPERTS)


@pytest.mark.parametrize("regime", ["disk-swap", "resident"])
def test_regimes_agree_with_multi_lora(regime, inputs):
    ref = predict_chunks(_engine("multi-lora"), *inputs, EXPERTS)
    got = predict_chunks(_engine(regime), *inputs, EXPERTS)
    assert ref.shape == (len(EXPERTS), 4, 4)
    np.testing.assert_allclose(got, ref, atol=1e-4)


def test_mixed_batch_equals_single_expert_calls(inputs):
    eng = _engine()
    states, prompts = inputs
    mixed = predict_chunks(eng, states, prompts, EXPERTS)
    for i, e in enumerate(EXPERTS):
        np.testing.assert_allclose(mixed[i], predict_chunks(eng, states[i : i + 1], prompts[:1], [e])[0], atol=1e-5)
    assert not np.allclose(mixed[2], predict_chunks(eng, states[2:3], prompts[:1], ["mw_push"])[0])


def test_bare_backbone_expert_is_the_untouched_backbone(inputs):
    import torch

    pool = load_pool("metaworld")
    bb = pool.manifest.backbone
    net = load_backbone(pool.root / bb.path, bb.config, bb.sha256)
    states, prompts = inputs
    with torch.inference_mode():
        want = net(state=torch.from_numpy(states), text=torch.from_numpy(ENC.encode(prompts))).numpy()
    got = predict_chunks(_engine(), states, prompts, [BACKBONE_EXPERT] * len(EXPERTS))
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_routed_episode_through_the_one_engine_path(inputs):
    eng = _engine()
    states, _ = inputs
    d = eng.start("push the puck to the goal", episode_id="r")
    out = eng.step({"r": {"observation/state": states[0], "prompt": "push the puck to the goal"}})["r"]
    assert out.expert == d.expert_id and out.action.shape == (4,) and out.queried
    np.testing.assert_allclose(out.chunk, predict_chunks(eng, states[:1], ["push the puck to the goal"], [d.expert_id])[0],
                               atol=1e-5)
