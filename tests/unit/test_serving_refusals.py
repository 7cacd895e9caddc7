"""Every adapter refusal, in every regime, and the previous expert staying usable after one."""

from __future__ import annotations

import copy
import json
import pickle
import shutil
import struct

import pytest
import torch
from safetensors.torch import save_file

from moira.errors import AdapterError, InputError
from moira.experts import ExpertPool
from moira.provenance import sha256_file
from moira.serving import make_regime, regime_from_pool, regime_names
from moira.serving.adapters import inspect_adapter
from moira.testing.serving import AdapterSpec, TinyMLP, peft_reference, write_random_adapters

ATOL = 1e-5


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    backbone = TinyMLP()
    root = tmp_path_factory.mktemp("good")
    adapters = write_random_adapters(
        backbone, root, [AdapterSpec(r=4, seed=1), AdapterSpec(r=2, seed=2)], ["a", "b"]
    )
    x = torch.randn(5, 12, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        refs = {k: peft_reference(backbone, p)(x) for k, p in adapters.items()}
    return backbone, adapters, x, refs


@pytest.fixture()
def bad(setup, tmp_path):
    """A fresh copy of adapter "b" to damage."""
    _, adapters, *_ = setup
    dst = tmp_path / "bad"
    shutil.copytree(adapters["b"], dst)
    return dst


@pytest.fixture(autouse=True)
def no_pickle(monkeypatch):
    """Any unpickling during these tests is a failure: adapters are never loaded through pickle."""

    def boom(*a, **k):
        raise AssertionError("pickle was used to load an adapter")

    monkeypatch.setattr(pickle, "load", boom)
    monkeypatch.setattr(pickle, "loads", boom)
    monkeypatch.setattr(torch, "load", boom)


# -- each damage, with the words its message must contain ------------------------------------------
def _missing_folder(p):
    shutil.rmtree(p)


def _missing_weights(p):
    (p / "adapter_model.safetensors").unlink()


def _missing_config(p):
    (p / "adapter_config.json").unlink()


def _pickle_instead(p):
    (p / "adapter_model.safetensors").unlink()
    (p / "adapter_model.bin").write_bytes(b"\x80\x04not really a pickle but never opened anyway.")


def _garbage(p):
    (p / "adapter_model.safetensors").write_bytes(b"\x00\x01garbage" * 50)


def _truncated(p):
    f = p / "adapter_model.safetensors"
    f.write_bytes(f.read_bytes()[:-40])


def _huge_header_len(p):
    f = p / "adapter_model.safetensors"
    data = f.read_bytes()
    f.write_bytes(struct.pack("<Q", 10**9) + data[8:])


def _bad_json_header(p):
    f = p / "adapter_model.safetensors"
    data = bytearray(f.read_bytes())
    data[8:12] = b"\xff\xfe{{"
    f.write_bytes(bytes(data))


def _config(p, **changes):
    cfg = json.loads((p / "adapter_config.json").read_text())
    cfg.update(changes)
    (p / "adapter_config.json").write_text(json.dumps(cfg))


def _dora(p):
    _config(p, use_dora=True)


def _modules_to_save(p):
    _config(p, modules_to_save=["head"])


def _rank_pattern(p):
    _config(p, rank_pattern={"head": 2})


def _not_lora(p):
    _config(p, peft_type="IA3")


def _config_targets_absent(p):
    _config(p, target_modules=["layers.0", "decoder.q_proj"])


def _bad_config_json(p):
    (p / "adapter_config.json").write_text("{not json")


def _tensors(p, tensors):
    save_file(tensors, str(p / "adapter_model.safetensors"))


def _target_absent(p):
    _tensors(p, {
        "base_model.model.layers.7.lora_A.weight": torch.zeros(2, 32),
        "base_model.model.layers.7.lora_B.weight": torch.zeros(32, 2),
    })  # fmt: skip


def _target_not_linear(p):
    _tensors(p, {
        "base_model.model.layers.lora_A.weight": torch.zeros(2, 32),
        "base_model.model.layers.lora_B.weight": torch.zeros(32, 2),
    })  # fmt: skip


def _wrong_shape(p):
    _tensors(p, {
        "base_model.model.head.lora_A.weight": torch.zeros(2, 16),
        "base_model.model.head.lora_B.weight": torch.zeros(8, 2),
    })  # fmt: skip


def _rank_disagrees(p):
    _tensors(p, {
        "base_model.model.head.lora_A.weight": torch.zeros(2, 32),
        "base_model.model.head.lora_B.weight": torch.zeros(8, 3),
    })  # fmt: skip


def _missing_b(p):
    _tensors(p, {"base_model.model.head.lora_A.weight": torch.zeros(2, 32)})


def _dora_tensor(p):
    _tensors(p, {
        "base_model.model.head.lora_A.weight": torch.zeros(2, 32),
        "base_model.model.head.lora_B.weight": torch.zeros(8, 2),
        "base_model.model.head.lora_magnitude_vector": torch.ones(8),
    })  # fmt: skip


def _int_tensor(p):
    _tensors(p, {
        "base_model.model.head.lora_A.weight": torch.zeros(2, 32, dtype=torch.int32),
        "base_model.model.head.lora_B.weight": torch.zeros(8, 2),
    })  # fmt: skip


def _empty(p):
    _tensors(p, {"other": torch.zeros(1)})


DAMAGES = {
    "missing folder": (_missing_folder, "adapter folder does not exist"),
    "missing weights": (_missing_weights, "weights file is missing"),
    "missing config": (_missing_config, "adapter config is missing"),
    "pickle instead of safetensors": (_pickle_instead, "adapter_model.bin: adapter weights are a pickle file"),
    "garbage safetensors": (_garbage, "corrupt safetensors"),
    "truncated safetensors": (_truncated, "corrupt safetensors"),
    "header length": (_huge_header_len, "corrupt safetensors"),
    "header not json": (_bad_json_header, "corrupt safetensors"),
    "DoRA": (_dora, "DoRA"),
    "modules_to_save": (_modules_to_save, "unsupported PEFT LoRA option.*modules_to_save"),
    "rank_pattern": (_rank_pattern, "unsupported PEFT LoRA option.*rank_pattern"),
    "not LoRA": (_not_lora, "peft_type 'IA3' is not supported"),
    "config targets absent": (_config_targets_absent, r"target modules \['decoder.q_proj'\] do not exist"),
    "config not json": (_bad_config_json, "not a readable JSON adapter config"),
    "target module absent": (_target_absent, "target module 'layers.7' does not exist in the backbone"),
    "target not linear": (_target_not_linear, "is a ModuleList, not an nn.Linear"),
    "wrong shape": (_wrong_shape, "shapes do not match the backbone at 'head'"),
    "rank disagrees": (_rank_disagrees, "expected \\(r, in\\) and \\(out, r\\)"),
    "missing lora_B": (_missing_b, "has no lora_B"),
    "DoRA magnitude tensor": (_dora_tensor, "unexpected tensor .*lora_magnitude_vector"),
    "integer tensor": (_int_tensor, "must be floating point"),
    "no LoRA tensors": (_empty, "unexpected tensor 'other'"),
}


@pytest.mark.parametrize("case", DAMAGES)
def test_inspect_refuses(setup, bad, case):
    backbone = setup[0]
    damage, words = DAMAGES[case]
    damage(bad)
    with pytest.raises(AdapterError, match=words) as err:
        inspect_adapter(bad, backbone)
    if case not in ("config targets absent",):
        assert str(bad) in str(err.value), "the message names the file"


def test_checksum_mismatch(setup):
    backbone, adapters, *_ = setup
    good = sha256_file(adapters["a"] / "adapter_model.safetensors")
    assert inspect_adapter(adapters["a"], backbone, sha256=good).nbytes > 0
    with pytest.raises(AdapterError, match="checksum mismatch"):
        inspect_adapter(adapters["a"], backbone, sha256="0" * 64)


@pytest.mark.parametrize("name", regime_names())
@pytest.mark.parametrize("case", ["pickle instead of safetensors", "wrong shape", "target module absent", "garbage safetensors"])
def test_refusal_keeps_previous_expert(setup, bad, name, case):
    backbone, adapters, x, refs = setup
    regime = make_regime(name, copy.deepcopy(backbone), adapters)
    regime.activate("a")
    DAMAGES[case][0](bad)
    with pytest.raises(AdapterError):
        regime.add_expert("bad", bad)
    assert regime.active == "a" and "bad" not in regime.expert_ids
    torch.testing.assert_close(regime.infer(x, "a"), refs["a"], atol=ATOL, rtol=0)
    torch.testing.assert_close(regime.infer(x, "b"), refs["b"], atol=ATOL, rtol=0)


@pytest.mark.parametrize("name", regime_names())
def test_construction_refuses_bad_adapter(setup, bad, name):
    backbone, adapters, *_ = setup
    _wrong_shape(bad)
    with pytest.raises(AdapterError, match="shapes do not match"):
        make_regime(name, copy.deepcopy(backbone), {"a": adapters["a"], "bad": bad})


@pytest.mark.parametrize(
    "damage", [_truncated, _garbage, _missing_weights, lambda p: _tensors(p, {"x": torch.zeros(3)})]
)
def test_disk_swap_refuses_file_damaged_after_start(setup, bad, damage):
    """The file is fine at start-up and damaged later: the swap is refused, the active expert stays."""
    backbone, adapters, x, refs = setup
    regime = make_regime("disk-swap", copy.deepcopy(backbone), {"a": adapters["a"], "b": bad}, lru_size=0)
    regime.activate("b")
    regime.activate("a")
    damage(bad)
    with pytest.raises(AdapterError, match=str(bad)):
        regime.activate("b")
    assert regime.active == "a"
    torch.testing.assert_close(regime.activate("a")(x), refs["a"], atol=ATOL, rtol=0)
    torch.testing.assert_close(regime.infer(x, "a"), refs["a"], atol=ATOL, rtol=0)


def test_disk_swap_sha256_catches_flipped_tensor_bytes(setup, bad):
    backbone, adapters, x, refs = setup
    regime = make_regime(
        "disk-swap", copy.deepcopy(backbone), {"a": adapters["a"], "b": bad}, lru_size=0, verify="sha256"
    )
    regime.activate("b")
    regime.activate("a")
    f = bad / "adapter_model.safetensors"
    data = bytearray(f.read_bytes())
    data[-3] ^= 0xFF  # inside the last tensor: header and size unchanged
    f.write_bytes(bytes(data))
    with pytest.raises(AdapterError, match="checksum changed"):
        regime.activate("b")
    torch.testing.assert_close(regime.infer(x, "a"), refs["a"], atol=ATOL, rtol=0)


def _pool(adapters, sums):
    experts = [
        {"id": k, "name": k, "descriptions": {"simple": f"does {k}", "abstract": f"{k} things"},
         "adapter": {"path": str(p), "sha256": sums.get(k)}}
        for k, p in adapters.items()
    ]  # fmt: skip
    return ExpertPool.from_dict({"name": "t", "experts": experts})


@pytest.mark.parametrize("name", regime_names())
def test_regime_from_pool_verifies_checksums(setup, name):
    backbone, adapters, x, refs = setup
    sums = {k: sha256_file(p / "adapter_model.safetensors") for k, p in adapters.items()}
    regime = regime_from_pool(name, copy.deepcopy(backbone), _pool(adapters, sums))
    torch.testing.assert_close(regime.infer(x, "b"), refs["b"], atol=ATOL, rtol=0)
    with pytest.raises(AdapterError, match="checksum mismatch"):
        regime_from_pool(name, copy.deepcopy(backbone), _pool(adapters, {**sums, "b": "ab" * 32}))


@pytest.mark.parametrize("name", regime_names())
def test_regime_from_pool_serves_the_bare_backbone(setup, name):
    backbone, adapters, x, refs = setup
    pool = _pool(adapters, {})
    regime = regime_from_pool(name, copy.deepcopy(backbone), pool, bare_expert="__backbone__")
    assert sorted(regime.expert_ids) == sorted([*adapters, "__backbone__"])
    with torch.no_grad():
        base_out = backbone(x)
    torch.testing.assert_close(regime.infer(x, "__backbone__"), base_out, atol=ATOL, rtol=0)
    torch.testing.assert_close(regime.infer(x, "b"), refs["b"], atol=ATOL, rtol=0)
    first = next(iter(adapters))
    with pytest.raises(InputError, match="already an expert of pool"):
        regime_from_pool(name, copy.deepcopy(backbone), pool, bare_expert=first)
