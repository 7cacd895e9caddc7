"""Every regime against PEFT's own PeftModel, on a tiny MLP and a tiny random Llama."""

from __future__ import annotations

import copy

import pytest
import torch

from moira.errors import InputError, UnknownNameError
from moira.serving import ExpertHandle, RegimeStats, ServingRegime, make_regime, regime_names
from moira.testing.serving import AdapterSpec, TinyMLP, peft_reference, write_random_adapters

ATOL = 1e-5
# The id under which the tests serve the backbone alone (an expert with no adapter).
BARE = "__backbone__"


@pytest.fixture(scope="module")
def mlp_setup(tmp_path_factory):
    """A tiny MLP and four adapters: different ranks, alphas, targets, one rsLoRA."""
    torch.manual_seed(0)
    backbone = TinyMLP()
    specs = [
        AdapterSpec(r=4, alpha=8, seed=1),
        AdapterSpec(r=2, alpha=4, seed=2, targets=("layers.0", "head")),
        AdapterSpec(r=8, alpha=3, seed=3, targets=("layers.1",)),
        AdapterSpec(r=6, alpha=12, seed=4, use_rslora=True),
    ]
    adapters = write_random_adapters(backbone, tmp_path_factory.mktemp("mlp_adapters"), specs, ["a", "b", "c", "d"])
    x = torch.randn(6, 12, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        refs = {eid: peft_reference(backbone, path)(x) for eid, path in adapters.items()}
        base_out = backbone(x)
    return backbone, adapters, x, refs, base_out


@pytest.mark.parametrize("name", regime_names())
def test_every_expert_matches_peft(mlp_setup, name):
    backbone, adapters, x, refs, base_out = mlp_setup
    regime = make_regime(name, copy.deepcopy(backbone), adapters)
    for eid in adapters:
        y = regime.infer(x, eid)
        assert not torch.allclose(refs[eid], base_out, atol=1e-3), "adapter must change the output"
        torch.testing.assert_close(y, refs[eid], atol=ATOL, rtol=0)
    # back and forth: switching does not leak one adapter into another
    for eid in ["c", "a", "d", "b", "a"]:
        torch.testing.assert_close(regime.activate(eid)(x), refs[eid], atol=ATOL, rtol=0)


@pytest.mark.parametrize("name", regime_names())
def test_mixed_batch_equals_per_sample(mlp_setup, name):
    backbone, adapters, x, refs, _ = mlp_setup
    regime = make_regime(name, copy.deepcopy(backbone), adapters)
    ids = ["a", "c", "b", "a", "d", "c"]
    y = regime.infer_batch(x, ids)
    for i, eid in enumerate(ids):
        torch.testing.assert_close(y[i], refs[eid][i], atol=ATOL, rtol=0)
    # a single-expert "mixed" batch is the plain path
    torch.testing.assert_close(regime.infer_batch(x, ["b"] * 6), refs["b"], atol=ATOL, rtol=0)


@pytest.mark.parametrize("name", regime_names())
def test_contract(mlp_setup, name):
    backbone, adapters, x, refs, _ = mlp_setup
    regime = make_regime(name, copy.deepcopy(backbone), adapters)
    assert isinstance(regime, ServingRegime)
    assert regime.name == name
    assert sorted(regime.expert_ids) == sorted(adapters)
    handle = regime.activate("a")
    assert isinstance(handle, ExpertHandle)
    regime.activate("b")
    # an old handle re-activates its own expert rather than running the wrong one
    torch.testing.assert_close(handle(x), refs["a"], atol=ATOL, rtol=0)
    s = regime.stats()
    assert isinstance(s, RegimeStats)
    assert s.regime == name and s.active == "a" and s.experts == 4
    assert s.switches == 3 and s.switch_ms_p50 >= 0 and s.switch_ms_p99 >= s.switch_ms_p50
    assert s.resident_bytes >= s.backbone_bytes > 0
    assert s.adapter_bytes > 0
    with pytest.raises(UnknownNameError, match="Known: a, b, c, d"):
        regime.activate("zz")
    with pytest.raises(InputError, match="entries for a batch of 6"):
        regime.infer_batch(x, ["a"])
    # dict inputs are forward kwargs
    torch.testing.assert_close(regime.infer({"x": x}, "d"), refs["d"], atol=ATOL, rtol=0)
    assert s.to_dict()["regime"] == name


@pytest.mark.parametrize("name", regime_names())
def test_bare_expert_is_the_untouched_backbone(mlp_setup, name):
    """``None`` for an adapter serves the bare backbone as an expert: infer, activate, mixed
    batches, stats and add_expert all see it like any other."""
    backbone, adapters, x, refs, base_out = mlp_setup
    plain = make_regime(name, copy.deepcopy(backbone), adapters).stats()
    regime = make_regime(name, copy.deepcopy(backbone), {**adapters, BARE: None})
    assert BARE in regime.expert_ids
    torch.testing.assert_close(regime.infer(x, BARE), base_out, atol=ATOL, rtol=0)
    for eid in ("a", BARE, "c", BARE, "d"):  # no adapter leaks into the bare expert, nor out of it
        torch.testing.assert_close(regime.activate(eid)(x), refs.get(eid, base_out), atol=ATOL, rtol=0)
    ids = ["a", BARE, "c", BARE, "d", "b"]
    y = regime.infer_batch(x, ids)
    for i, eid in enumerate(ids):
        torch.testing.assert_close(y[i], (base_out if eid == BARE else refs[eid])[i], atol=ATOL, rtol=0)
    regime.activate(BARE)
    s = regime.stats()
    assert s.active == BARE and s.experts == 5
    assert s.adapter_bytes == plain.adapter_bytes  # the bare expert holds no adapter
    regime.add_expert("also-bare", None)
    torch.testing.assert_close(regime.infer(x, "also-bare"), base_out, atol=ATOL, rtol=0)
    y = regime.infer_batch(x, ["also-bare", "b", BARE, "b", "also-bare", "a"])
    for i, eid in enumerate(["also-bare", "b", BARE, "b", "also-bare", "a"]):
        torch.testing.assert_close(y[i], refs.get(eid, base_out)[i], atol=ATOL, rtol=0)
    assert regime.stats().experts == 6
    with pytest.raises(InputError, match="no adapter .* but a checksum"):
        regime.add_expert("bare-with-sum", None, sha256="ab" * 32)


def test_only_bare_experts(mlp_setup):
    """A regime may serve nothing but the backbone (no layer is ever wrapped)."""
    backbone, _, x, _, base_out = mlp_setup
    for name in regime_names():
        regime = make_regime(name, copy.deepcopy(backbone), {BARE: None})
        torch.testing.assert_close(regime.infer(x, BARE), base_out, atol=ATOL, rtol=0)
        assert regime.stats().adapters_held == 0


def test_disk_swap_bare_expert_clears_every_slot(mlp_setup):
    backbone, adapters, x, refs, base_out = mlp_setup
    regime = make_regime("disk-swap", copy.deepcopy(backbone), {**adapters, BARE: None}, lru_size=2)
    regime.activate("a")
    regime.activate(BARE)
    assert all(layer.factors.a is None and layer.factors.b is None for layer in regime.layers.values())
    s = regime.stats()
    assert s.adapters_held == 1  # a's bytes stay in the LRU; the bare expert holds none
    assert regime.prefetch(BARE).done()  # nothing to read
    torch.testing.assert_close(regime.infer(x, "a"), refs["a"], atol=ATOL, rtol=0)
    assert regime.stats().extra["lru_hits"] == 1


def test_unknown_regime_did_you_mean(mlp_setup):
    backbone, adapters, *_ = mlp_setup
    with pytest.raises(UnknownNameError, match="Did you mean 'multi-lora'"):
        make_regime("multilora", backbone, adapters)


def test_names_are_normalised(mlp_setup):
    backbone, adapters, *_ = mlp_setup
    assert make_regime("Multi_LoRA", copy.deepcopy(backbone), adapters).name == "multi-lora"


def test_memory_accounting(mlp_setup):
    backbone, adapters, *_ = mlp_setup
    one = make_regime("multi-lora", copy.deepcopy(backbone), adapters).stats()
    res = make_regime("resident", copy.deepcopy(backbone), adapters).stats()
    assert res.resident_bytes == 4 * res.backbone_bytes
    # multi-LoRA: one backbone plus the stacked (rank-padded) adapters
    assert one.backbone_bytes + one.adapter_bytes <= one.resident_bytes < res.resident_bytes
    disk = make_regime("disk-swap", copy.deepcopy(backbone), adapters, lru_size=0)
    disk.activate("a")
    assert disk.stats().adapters_held == 1


def test_add_expert_grows_multi_lora(mlp_setup, tmp_path):
    backbone, adapters, x, refs, _ = mlp_setup
    first = {k: adapters[k] for k in ("b", "c")}
    regime = make_regime("multi-lora", copy.deepcopy(backbone), first)
    regime.activate("b")
    regime.add_expert("d", adapters["d"])  # bigger rank and a module set b/c do not cover
    regime.add_expert("a", adapters["a"])
    for eid in ("a", "b", "c", "d"):
        torch.testing.assert_close(regime.infer(x, eid), refs[eid], atol=ATOL, rtol=0)
    y = regime.infer_batch(x, ["d", "b", "a", "c", "d", "a"])
    for i, eid in enumerate(["d", "b", "a", "c", "d", "a"]):
        torch.testing.assert_close(y[i], refs[eid][i], atol=ATOL, rtol=0)
    with pytest.raises(InputError, match="already registered"):
        regime.add_expert("a", adapters["a"])


@pytest.mark.parametrize("name", regime_names())
def test_remove_expert_releases_it_and_the_others_serve_on(mlp_setup, name):
    """A growing or cached pool drops experts at run time (a Ray replica's adapter cache evicts):
    the removed one is refused, the others are unchanged, and it can come back."""
    backbone, adapters, x, refs, base_out = mlp_setup
    regime = make_regime(name, copy.deepcopy(backbone), adapters)
    regime.activate("b")
    held = regime.stats().adapters_held
    regime.remove_expert("b")  # the active one
    assert "b" not in regime.expert_ids and regime.active is None
    with pytest.raises(UnknownNameError):
        regime.infer(x, "b")
    with pytest.raises(UnknownNameError):
        regime.remove_expert("b")
    assert regime.stats().adapters_held <= held - (0 if name == "disk-swap" else 1)
    for eid in ("a", "c", "d"):
        torch.testing.assert_close(regime.infer(x, eid), refs[eid], atol=ATOL, rtol=0)
    ids = ["d", "a", "c", "a", "d", "c"]
    y = regime.infer_batch(x, ids)
    for i, eid in enumerate(ids):
        torch.testing.assert_close(y[i], refs[eid][i], atol=ATOL, rtol=0)
    regime.remove_expert("d")
    regime.add_expert("b", adapters["b"])  # back again, in a freed slot for multi-LoRA
    ids = ["b", "a", "c", "b", "a", "c"]
    y = regime.infer_batch(x, ids)
    for i, eid in enumerate(ids):
        torch.testing.assert_close(y[i], refs[eid][i], atol=ATOL, rtol=0)
    torch.testing.assert_close(regime.infer(x, "b"), refs["b"], atol=ATOL, rtol=0)
    if name == "multi-lora":  # two removals, one addition: the stacks did not grow
        assert all(layer.lora_a.shape[0] == 4 for layer in regime.layers.values())
        regime.add_expert("d", adapters["d"])
        assert all(layer.lora_a.shape[0] == 4 for layer in regime.layers.values())
        torch.testing.assert_close(regime.infer(x, "d"), refs["d"], atol=ATOL, rtol=0)
    regime.close()


def test_close_restores_backbone(mlp_setup):
    backbone, adapters, x, _, base_out = mlp_setup
    for name in ("multi-lora", "disk-swap"):
        bb = copy.deepcopy(backbone)
        regime = make_regime(name, bb, adapters)
        regime.activate("a")
        regime.close()
        assert all(type(m).__name__ in ("TinyMLP", "ModuleList", "Linear") for m in bb.modules())
        with torch.no_grad():
            torch.testing.assert_close(bb(x), base_out)
        with pytest.raises(InputError, match="was closed"):
            regime.infer(x, "a")
        regime.close()  # twice is harmless


# -- a transformer of realistic structure (tiny, random) ---------------------------------------------
@pytest.fixture(scope="module")
def llama_setup(tmp_path_factory):
    from transformers import LlamaConfig, LlamaForCausalLM

    torch.manual_seed(0)
    cfg = LlamaConfig(
        vocab_size=64, hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, max_position_embeddings=64, tie_word_embeddings=True,
    )
    model = LlamaForCausalLM(cfg).eval()
    attn = ("q_proj", "k_proj", "v_proj", "o_proj")
    specs = [
        AdapterSpec(r=4, alpha=8, targets=attn, seed=11, std=0.3),
        AdapterSpec(r=8, alpha=16, targets=attn, seed=12, std=0.3),
        AdapterSpec(r=2, alpha=2, targets=("q_proj", "v_proj"), seed=13, std=0.3),
    ]
    adapters = write_random_adapters(model, tmp_path_factory.mktemp("llama_adapters"), specs, ["x", "y", "z"])
    ids = torch.randint(0, 64, (3, 7), generator=torch.Generator().manual_seed(3))
    inputs = {"input_ids": ids, "use_cache": False}
    with torch.no_grad():
        refs = {eid: peft_reference(model, p)(**inputs).logits for eid, p in adapters.items()}
        refs[BARE] = model(**inputs).logits
    return model, adapters, inputs, refs


@pytest.mark.parametrize("name", regime_names())
def test_transformer_matches_peft(llama_setup, name):
    model, adapters, inputs, refs = llama_setup
    regime = make_regime(name, copy.deepcopy(model), {**adapters, BARE: None})
    for eid in ("x", "y", "z", BARE, "x"):
        torch.testing.assert_close(regime.infer(inputs, eid).logits, refs[eid], atol=ATOL, rtol=0)
    for mixed in (["z", "x", "y"], ["z", BARE, "x"]):
        out = regime.infer_batch(inputs, mixed).logits
        for i, eid in enumerate(mixed):
            torch.testing.assert_close(out[i], refs[eid][i], atol=ATOL, rtol=0)


# -- policies on top of a regime ---------------------------------------------------------------------
def test_tensor_policy_over_a_handle(mlp_setup):
    import numpy as np

    from moira.serving import TensorPolicy

    backbone, adapters, x, refs, _ = mlp_setup
    regime = make_regime("multi-lora", copy.deepcopy(backbone), adapters)
    policy = TensorPolicy(
        regime.activate("c"),
        to_inputs=lambda obs: torch.as_tensor(obs["observation/state"], dtype=torch.float32)[None],
        to_actions=lambda out: out[0].reshape(2, 4).numpy(),
    )
    out = policy.infer({"observation/state": x[2].numpy()})
    assert out["actions"].shape == (2, 4) and out["actions"].dtype == np.float32
    np.testing.assert_allclose(out["actions"].reshape(-1), refs["c"][2].numpy(), atol=ATOL)
    assert out["policy_timing"]["infer_ms"] >= 0
    policy.reset()


@pytest.mark.parametrize("name", regime_names())
def test_metaworld_policy_runs_on_every_regime(tmp_path, name):
    """The built-in Meta-World backbone behind MetaWorldPolicy, served by each regime, equals PEFT."""
    import numpy as np

    mw = pytest.importorskip("moira.policies.metaworld_mlp")
    torch.manual_seed(0)
    net = mw.MetaWorldMLP(mw.MetaWorldMLPConfig(hidden=32)).eval()
    specs = [AdapterSpec(r=4, alpha=8, targets=tuple(mw.LORA_TARGETS), seed=s, std=0.1) for s in (1, 2)]
    adapters = write_random_adapters(net, tmp_path, specs, ["open", "push"])
    rng = np.random.default_rng(0)
    states = rng.normal(size=(3, 39)).astype(np.float32)
    text = lambda texts: rng.normal(size=(len(texts), 384)).astype(np.float32)  # noqa: E731
    emb = text(["a", "b", "c"])
    fixed = lambda texts: emb[: len(texts)]  # noqa: E731
    regime = make_regime(name, copy.deepcopy(net), adapters)
    for eid, path in adapters.items():
        ref = mw.MetaWorldPolicy(peft_reference(net, path), fixed).predict(states, ["x"] * 3)
        got = mw.MetaWorldPolicy(regime.activate(eid), fixed).predict(states, ["x"] * 3)
        np.testing.assert_allclose(got, ref, atol=ATOL)
        one = mw.MetaWorldPolicy(regime.activate(eid), fixed).infer({"observation/state": states[0], "prompt": "x"})
        np.testing.assert_allclose(one["actions"], ref[0], atol=ATOL)
