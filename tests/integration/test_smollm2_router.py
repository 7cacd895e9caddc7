"""The prompt router on the bundled SmolLM2-135M-Instruct (GGUF through transformers), loaded once."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from moira.experts import load_pool
from moira.routers import make_router
from moira.routers.lm import TransformersLM, default_lm

pytestmark = pytest.mark.integration

# Clearly separable LIBERO instructions (spatial: which bowl; goal: which end state).
SEPARABLE = {
    "pick up the black bowl on the stove and place it on the plate": "libero_spatial",
    "pick up the black bowl next to the cookie box and place it on the plate": "libero_spatial",
    "turn on the stove": "libero_goal",
    "open the middle drawer of the cabinet": "libero_goal",
    "put the wine bottle on top of the cabinet": "libero_goal",
}


@pytest.fixture(scope="session")
def smollm2() -> TransformersLM:
    return default_lm()


@pytest.fixture(scope="session")
def pool():
    return load_pool("libero-spatial-goal")


def test_loads_once_per_process(smollm2):
    assert default_lm().model is smollm2.model


def test_cached_prefix_scores_equal_full_prompt_scores(smollm2, pool):
    r = make_router("prompt", pool, mode="score", backend=smollm2, permutations=1)
    prefix = r.score_prefix([0, 1])
    query = "Instruction: turn on the stove\nAnswer:"
    got = smollm2.label_logprobs(prefix, [query], r.labels)[0]
    full, ids = smollm2.full_logprobs([prefix, query])
    ref = [float(full[-1, smollm2.label_ids(lab)[0]]) for lab in r.labels]
    np.testing.assert_allclose(got, ref, atol=1e-4)
    # Channel mode: the batched, left-padded continuation pass equals separate uncached passes.
    cont = " turn on the stove"
    n = len(smollm2.encode(cont))
    rows = smollm2.continuation_logprobs(r._channel_prefixes, cont)
    for p, row in zip(r._channel_prefixes, rows, strict=True):
        full, ids = smollm2.full_logprobs([p, cont])
        ref = full[len(ids) - n - 1:-1].gather(1, torch.tensor(ids[-n:])[:, None])[:, 0].numpy()
        np.testing.assert_allclose(row, ref, atol=1e-4)


def test_default_prompt_router_routes_separable_instructions(smollm2, pool):
    r = make_router("prompt", pool, backend=smollm2)
    decisions = r.route_batch(list(SEPARABLE))
    assert [d.predicted_id for d in decisions] == list(SEPARABLE.values())
    assert all(0.5 <= d.confidence <= 1.0 for d in decisions)


def test_generate_mode_produces_a_parsed_or_flagged_answer(smollm2, pool):
    r = make_router("prompt", pool, mode="generate", backend=smollm2, permutations=1, max_new_tokens=32)
    d = r.route("turn on the stove")
    assert d.raw_output
    assert d.predicted_id in pool.ids
    assert ("unparseable" in d.flags) or d.confidence == 1.0
