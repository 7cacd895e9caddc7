"""The regimes on the real SmolLM2-135M trunk with rank-16 attention adapters, against PEFT."""

from __future__ import annotations

import pytest
import torch

from moira.serving import make_regime, regime_names
from moira.testing.serving import AdapterSpec, peft_reference, write_random_adapters

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def lm(tmp_path_factory):
    from moira.policies.lm_backbone import SMOLLM2_LORA_TARGETS, lm_inputs, load_smollm2

    model = load_smollm2()
    specs = [AdapterSpec(r=16, alpha=32, targets=SMOLLM2_LORA_TARGETS, seed=s, std=0.02) for s in (1, 2)]
    adapters = write_random_adapters(model, tmp_path_factory.mktemp("smol"), specs, ["p", "q"])
    inputs = lm_inputs(4, 6, vocab=model.config.vocab_size, seed=0)
    with torch.inference_mode():
        base = model(**inputs).logits
        refs = {}
        for eid, path in adapters.items():
            ref = peft_reference(model, path)
            refs[eid] = ref(**inputs).logits
            del ref
    return model, adapters, inputs, refs, base


@pytest.mark.parametrize("name", regime_names())
def test_smollm2_regimes_match_peft(lm, name):
    model, adapters, inputs, refs, base = lm
    # logits are O(10) after 30 layers: fp32 rounding of merged vs unmerged weights is ~1e-5 relative
    tol = {"atol": 1e-4, "rtol": 1e-5}
    saved = {k: v.detach().clone() for k, v in model.state_dict().items()}
    modules = {n: type(m) for n, m in model.named_modules()}
    regime = make_regime(name, model, dict(adapters))
    try:
        for eid in ("p", "q", "p"):
            out = regime.infer(inputs, eid).logits
            assert (refs[eid] - base).abs().max() > 1e-2, "the adapter must change the logits"
            torch.testing.assert_close(out, refs[eid], **tol)
        # unequal groups (padding), equal groups unsorted, and already sorted by adapter (views, in place)
        for ids in (["q", "p", "q", "q"], ["q", "p", "p", "q"], ["p", "p", "q", "q"]):
            mixed = regime.infer_batch(inputs, ids).logits
            for row, eid in enumerate(ids):
                torch.testing.assert_close(mixed[row], refs[eid][row], **tol)
    finally:
        regime.close()
    # Closing restored the backbone for the next regime: the same modules and, bit for bit, the
    # weights saved before. Bitwise is the property here (restoring copies no arithmetic, so it
    # holds on every CPU); logits recomputed after closing would differ in the last bits wherever
    # the kernels pick another summation order, which says nothing about the restore.
    assert {n: type(m) for n, m in model.named_modules()} == modules
    after = model.state_dict()
    assert after.keys() == saved.keys()
    changed = [k for k, v in saved.items() if not torch.equal(after[k], v)]
    assert not changed, f"closing {name} left weights changed: {changed[:5]}"
