"""Training the Meta-World pool on a synthetic dataset: the artefacts are complete, checksummed and load
with plain PEFT. No simulator; the text encoder is the hashing test double."""

import hashlib
import json
import re
from importlib import resources

import numpy as np
import pytest
import torch
import yaml

from moira.benchmarks.metaworld_offline import open_loop_mse
from moira.tasks.metaworld import families, held_out_tasks, task_by_id
from moira.data.lerobot import Episode, read_lerobot, write_lerobot_v3
from moira.encoders import HashingEncoder
from moira.errors import ConfigError
from moira.experts import load_pool
from moira.policies.metaworld_mlp import MetaWorldMLPConfig, MetaWorldPolicy, TextCache, load_backbone
from moira.train.metaworld import TrainConfig, train_pool

ENC = HashingEncoder(384)
SHIPPED = resources.files("moira.experts") / "pools" / "metaworld" / "pool.yaml"


def _shipped() -> dict:
    return yaml.safe_load(SHIPPED.read_text(encoding="utf-8"))


def _dataset(tmp_path, per_family=1):
    rng = np.random.default_rng(0)
    held = {t for ts in held_out_tasks().values() for t in ts}
    cat = task_by_id()
    eps = []
    for fam, ts in families().items():
        for t in [t for t in ts if t not in held][:per_family]:
            for _ in range(2):
                eps.append(Episode(cat[t].instruction, rng.normal(size=(12, 39)).astype(np.float32),
                                   rng.uniform(-1, 1, size=(12, 4)).astype(np.float32)))
    # The recorder's dataset info (seed, noise, ...), as `moira data record metaworld` writes it.
    info = {"moira": _shipped()["meta"]["dataset_info"]}
    return write_lerobot_v3(tmp_path / "ds", eps, extra_info=info)


@pytest.fixture(scope="module")
def pool_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mw")
    cfg = TrainConfig(dataset=_dataset(tmp), out=tmp / "pool", backbone_steps=3, adapter_steps=3, batch_size=8,
                      lora_rank=2, lora_alpha=4, model=MetaWorldMLPConfig(hidden=16, text_proj=8))
    return train_pool(cfg, encoder=ENC, progress=False)


def test_pool_manifest_is_complete(pool_dir):
    pool = load_pool(pool_dir)
    assert pool.fallback == "mw_generalist"
    specialists = [e for e in pool if "specialist" in e.tags]
    assert len(specialists) == len(families()) >= 4
    for e in specialists:
        assert e.held_out_tasks and not set(e.held_out_tasks) & set(e.tasks)
        assert e.descriptions.simple and e.descriptions.abstract
        assert {x.task for x in e.examples} == set(e.tasks)
        blob = (pool.adapter_path(e.id) / "adapter_model.safetensors").read_bytes()
        assert hashlib.sha256(blob).hexdigest() == e.adapter.sha256
    bb = pool.manifest.backbone
    assert hashlib.sha256((pool_dir / bb.path).read_bytes()).hexdigest() == bb.sha256


def _field_paths(obj, prefix="") -> set[str]:
    """Every mapping key path in ``obj`` (list items share one path: ``experts[].adapter.sha256``)."""
    if isinstance(obj, dict):
        out = set()
        for k, v in obj.items():
            path = f"{prefix}.{k}" if prefix else str(k)
            out |= {path} | _field_paths(v, path)
        return out
    if isinstance(obj, list):
        return set().union(*(_field_paths(v, prefix + "[]") for v in obj)) if obj else set()
    return set()


def test_training_writes_every_field_of_the_shipped_manifest(pool_dir):
    shipped, text = _shipped(), (pool_dir / "pool.yaml").read_text()
    written = yaml.safe_load(text)
    missing = _field_paths(shipped) - _field_paths(written)
    assert not missing, f"the shipped manifest has fields training does not write: {sorted(missing)}"
    # The settings a rebuild must not change silently: the default router, abstention, fallback.
    for key in ("name", "description", "fallback", "routing", "confidence_threshold", "calibration"):
        assert written[key] == shipped[key], key
    assert written["routing"]["router"] == "embedding" and written["routing"]["descriptions"] == "all"
    # The note above the routing default is written too, so the rebuilt file reads like the shipped one.
    lines = SHIPPED.read_text(encoding="utf-8").splitlines()
    note = lines[lines.index("routing:") - 1]
    assert note.startswith("# ")
    assert f"{note}\nrouting:\n" in text
    assert load_pool(pool_dir).manifest.routing.descriptions == "all"
    calib = next(line for line in SHIPPED.read_text(encoding="utf-8").splitlines() if line.startswith("# Calibrated"))
    assert f"{calib}\ncalibration:\n" in text
    # The calibration block is the shipped one byte for byte, with no YAML anchors or aliases (records
    # sharing one sources list would be dumped as &id001 / *id001).
    def block(s: str) -> str:
        return s[s.index("\n# Calibrated"):s.index("\nexperts:")]

    assert block(text) == block(SHIPPED.read_text(encoding="utf-8"))
    assert not re.search(r"[&*]id\d", text), "the written manifest has YAML anchors or aliases"


def test_adapter_configs_are_written_in_a_stable_order(pool_dir):
    for cfg in (pool_dir / "adapters").glob("*/adapter_config.json"):
        modules = json.loads(cfg.read_text())["target_modules"]
        assert modules == sorted(modules), cfg


def test_adapters_load_with_plain_peft_and_change_the_output(pool_dir):
    from peft import PeftModel

    pool = load_pool(pool_dir)
    bb = pool.manifest.backbone
    base = load_backbone(pool_dir / bb.path, bb.config, bb.sha256)
    s, t = torch.randn(3, 39), torch.as_tensor(ENC.encode(["a", "b", "c"]))
    y0 = base(state=s, text=t)
    model = PeftModel.from_pretrained(load_backbone(pool_dir / bb.path, bb.config), str(pool.adapter_path("mw_push")))
    y1 = model(state=s, text=t)
    assert y1.shape == (3, 4, 4)
    assert not torch.allclose(y0, y1)


def test_policy_protocol(pool_dir):
    pool = load_pool(pool_dir)
    bb = pool.manifest.backbone
    pol = MetaWorldPolicy(load_backbone(pool_dir / bb.path, bb.config), TextCache(ENC))
    out = pol.infer({"observation/state": np.zeros(39, np.float32), "prompt": "push the puck to the goal"})
    assert out["actions"].shape == (4, 4) and np.all(np.abs(out["actions"]) <= 1)


def test_missing_family_is_refused(tmp_path):
    cat = task_by_id()
    ds = write_lerobot_v3(tmp_path / "ds", [Episode(cat["reach-v3"].instruction, np.zeros((5, 39), np.float32), np.zeros((5, 4), np.float32))])
    with pytest.raises(ConfigError, match="no demonstrations"):
        train_pool(TrainConfig(dataset=ds, out=tmp_path / "p", model=MetaWorldMLPConfig()), encoder=ENC, progress=False)


def test_open_loop_mse_protocol(tmp_path):
    acts = np.arange(20, dtype=np.float32).reshape(10, 2) / 20
    ds = read_lerobot(write_lerobot_v3(tmp_path / "d", [Episode("t", np.zeros((10, 3), np.float32), acts)]))

    def predict(states, prompts, experts):  # "perfect" returns the truth chunk; "zero" predicts zeros
        q = len(states)
        if experts[0] == "zero":
            return np.zeros((q, 4, 2), np.float32)
        idx = np.minimum(np.arange(q)[:, None] * 4 + np.arange(4)[None], 9)
        return acts[idx]

    res = open_loop_mse(ds, predict, {"zero": lambda s: "zero", "perfect": lambda s: "perfect"}, horizon=4)
    assert res["overall"]["perfect"]["mse"] == pytest.approx(0.0)
    assert res["overall"]["zero"]["mse"] == pytest.approx(float(np.mean(acts**2)))


def test_defaults_write_no_new_options(pool_dir):
    cfg = yaml.safe_load((pool_dir / "pool.yaml").read_text())["meta"]["train_config"]
    assert "held_out" not in cfg and "baselines" not in cfg  # the shipped pool's manifest is unchanged
    assert [e.id for e in load_pool(pool_dir)][-1] == "mw_generalist"


def test_text_noise_is_an_option_named_in_the_rebuild_only_when_changed(pool_dir, tmp_path):
    meta = yaml.safe_load((pool_dir / "pool.yaml").read_text())["meta"]
    assert meta["train_config"]["text_noise"] == 0.04 and "--text-noise" not in meta["rebuild"]
    cfg = TrainConfig(dataset=_dataset(tmp_path), out=tmp_path / "pool", backbone_steps=3, adapter_steps=3, batch_size=8,
                      lora_rank=2, lora_alpha=4, model=MetaWorldMLPConfig(hidden=16, text_proj=8), text_noise=0.02)
    meta = yaml.safe_load((train_pool(cfg, encoder=ENC, progress=False) / "pool.yaml").read_text())["meta"]
    assert meta["train_config"]["text_noise"] == 0.02 and "--text-noise 0.02 " in meta["rebuild"]
    with pytest.raises(Exception, match="text_noise"):
        TrainConfig(dataset="x", out="y", text_noise=-0.1)


def test_rotated_fold_and_matched_baselines(tmp_path):
    from moira.train.metaworld import BASELINE_IDS, HELD_OUT_FOLDS

    fold = HELD_OUT_FOLDS[1]
    cfg = TrainConfig(dataset=_dataset(tmp_path, per_family=2), out=tmp_path / "pool", backbone_steps=3, adapter_steps=3,
                      batch_size=8, lora_rank=2, lora_alpha=4, model=MetaWorldMLPConfig(hidden=16, text_proj=8),
                      held_out=fold, baselines=("compute", "params"))
    pool = load_pool(train_pool(cfg, encoder=ENC, progress=False))
    assert sorted(t for e in pool for t in e.held_out_tasks) == sorted(fold)
    assert not set(fold) & {t for e in pool for t in e.tasks}
    comp, par = pool[BASELINE_IDS["compute"]], pool[BASELINE_IDS["params"]]
    assert comp.meta["steps"] == 4 * 3 and comp.meta["lora_rank"] == 2
    assert par.meta["steps"] == 3 and par.meta["lora_rank"] == 4 * 2
    assert json.loads((pool.adapter_path(par.id) / "adapter_config.json").read_text())["r"] == 8
    assert "baseline" in comp.tags and "generalist" in comp.tags
    # per-task sample budget: steps x batch split over the adapter's tasks by their frames
    spec = pool["mw_push"]
    assert sum(spec.meta["samples_per_task"].values()) == pytest.approx(3 * 8, rel=1e-3)
    assert sum(comp.meta["samples_per_task"].values()) == pytest.approx(12 * 8, rel=1e-3)
    with pytest.raises(Exception, match="baselines"):
        TrainConfig(dataset="x", out="y", baselines=("bogus",))
