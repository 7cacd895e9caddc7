"""Adding and removing experts on a pool on disk: happy paths, and every refusal leaves the folder
byte-identical. A tiny Meta-World MLP backbone with genuine PEFT adapters; the router is the
pool's default (embedding) on the hashing encoder, so calibration runs without MiniLM."""

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import pytest
import torch
import yaml
from typer.testing import CliRunner

from moira.encoders import HashingEncoder
from moira.errors import AdapterError, InputError, MoiraError
from moira.experts import load_pool
from moira.experts.editing import add_expert, read_examples, remove_expert
from moira.policies.metaworld_mlp import MetaWorldMLP, MetaWorldMLPConfig, save_backbone
from moira.provenance import sha256_file
from moira.routers import make_router
from moira.testing.serving import AdapterSpec, write_random_adapters

CFG = MetaWorldMLPConfig(hidden=16, text_proj=8)
TARGETS = ("trunk.0", "head")
ENC = HashingEncoder(384)
# Three tasks per expert, two examples each: 6 in-scope texts per expert, enough for alpha 0.2 (4).
TEXTS = {
    "doors": [("open the door", "door-a"), ("pull the door open", "door-a"), ("close the door", "door-b"),
              ("push the door shut", "door-b"), ("unlock the door", "door-c"), ("turn the door key", "door-c")],
    "buttons": [("press the button", "btn-a"), ("push the red button", "btn-a"), ("press the top button", "btn-b"),
                ("hit the button from above", "btn-b"), ("press the wall button", "btn-c"), ("tap the side button", "btn-c")],
}
NEW = [("pick up the puck", "pick-a"), ("lift the puck", "pick-a"), ("grab the block", "pick-b"),
       ("pick the block up", "pick-b"), ("take the ball", "pick-c"), ("hold the ball", "pick-c")]


def _factory(pool):
    return make_router(None, pool, calibrated=False, encoder=ENC)


def _snapshot(folder: Path) -> dict[str, str]:
    """Every file (hidden ones too) → sha256, and every folder → "dir": byte identity of a tree."""
    out = {}
    for root, dirs, files in os.walk(folder):
        for d in dirs:
            out[str(Path(root, d).relative_to(folder))] = "dir"
        for f in files:
            p = Path(root, f)
            out[str(p.relative_to(folder))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="module")
def material(tmp_path_factory):
    """A backbone, two pool adapters, a new adapter, a wrong-backbone one, an examples file."""
    tmp = tmp_path_factory.mktemp("material")
    torch.manual_seed(0)
    net = MetaWorldMLP(CFG)
    save_backbone(net, tmp / "backbone.safetensors")
    ads = write_random_adapters(net, tmp / "adapters", [AdapterSpec(r=2, alpha=4, targets=TARGETS, seed=s) for s in range(3)],
                                names=["doors", "buttons", "new"])
    other = write_random_adapters(MetaWorldMLP(MetaWorldMLPConfig(hidden=24, text_proj=8)), tmp / "other",
                                  [AdapterSpec(r=2, alpha=4, targets=TARGETS)], names=["wide"])
    ex = tmp / "new.jsonl"
    ex.write_text("".join(json.dumps({"instruction": i, "task": t}) + "\n" for i, t in NEW))
    return {"backbone": tmp / "backbone.safetensors", "adapters": ads, "wrong": other["wide"], "examples": ex}


@pytest.fixture
def pool_dir(tmp_path, material):
    import shutil

    folder = tmp_path / "pool"
    (folder / "adapters").mkdir(parents=True)
    shutil.copy(material["backbone"], folder / "backbone.safetensors")
    experts = []
    for eid in ("doors", "buttons"):
        shutil.copytree(material["adapters"][eid], folder / "adapters" / eid)
        experts.append({"id": eid, "name": eid, "descriptions": {"simple": f"{eid} skill", "abstract": f"{eid} intent"},
                        "examples": [{"instruction": i, "task": t} for i, t in TEXTS[eid]],
                        "tasks": list(dict.fromkeys(t for _, t in TEXTS[eid])),
                        "adapter": {"path": f"adapters/{eid}",
                                    "sha256": sha256_file(folder / "adapters" / eid / "adapter_model.safetensors")}})
    manifest = {"name": "edit-me", "backbone": {"kind": "metaworld-mlp", "path": "backbone.safetensors",
                                                 "sha256": sha256_file(folder / "backbone.safetensors"),
                                                 "config": asdict(CFG)},
                "routing": {"router": "embedding", "descriptions": "all"},
                "calibration": [], "experts": experts}
    (folder / "pool.yaml").write_text("# a comment\n" + yaml.safe_dump(manifest, sort_keys=False))
    # A first calibration at alpha 0.2, so an edit keeps that target.
    from moira.routers.calibration import calibration_records, write_calibration

    write_calibration(folder, calibration_records(_factory(load_pool(folder)), alpha=0.2))
    return folder


def _add(pool_dir, material, **kw):
    args = {"description": "picks up small objects", "abstract": "grasps and lifts things",
            "examples": read_examples(material["examples"]), "adapter": material["adapters"]["new"],
            "router_factory": _factory}
    return add_expert(pool_dir, kw.pop("expert_id", "grasp"), **{**args, **kw})


def test_add_expert_copies_checks_describes_recalibrates_and_validates(pool_dir, material):
    before = load_pool(pool_dir).manifest.calibration[0]
    res = _add(pool_dir, material)
    pool = load_pool(pool_dir)
    assert pool.ids == ["doors", "buttons", "grasp"] and res.pool.ids == pool.ids
    e = pool["grasp"]
    assert e.descriptions.simple == "picks up small objects" and [x.instruction for x in e.examples] == [i for i, _ in NEW]
    assert e.tasks == ["pick-a", "pick-b", "pick-c"]
    copied = pool_dir / "adapters" / "grasp" / "adapter_model.safetensors"
    assert e.adapter.sha256 == sha256_file(copied) == sha256_file(material["adapters"]["new"] / "adapter_model.safetensors")
    after = pool.manifest.calibration
    assert len(after) == 1 and after[0].router == before.router and after[0].alpha == 0.2  # the pool's target kept
    assert after[0].n == before.n + len(NEW)  # the new examples are in-scope texts now
    assert [r["score_threshold"] for r in res.calibration] == [after[0].score_threshold]
    # the copied adapter serves: the pool's backend builds and runs it
    from moira.engine import backend_for_pool

    backend = backend_for_pool(pool, encoder=ENC)
    obs = {"observation/state": [0.0] * 39, "prompt": "lift the puck"}
    assert backend.infer_batch([obs, obs], ["grasp", "doors"]).shape == (2, CFG.horizon, 4)
    assert not list((pool_dir / "adapters").glob(".adding-*")) and not list(pool_dir.glob(".pool-*"))


def test_remove_expert_drops_it_and_its_adapter_and_recalibrates(pool_dir, material):
    _add(pool_dir, material)
    res = remove_expert(pool_dir, "grasp", router_factory=_factory)
    pool = load_pool(pool_dir)
    assert pool.ids == ["doors", "buttons"] == res.pool.ids
    assert not (pool_dir / "adapters" / "grasp").exists() and res.adapter_dir == pool_dir / "adapters" / "grasp"
    assert pool.manifest.calibration[0].n == 2 * 6


def test_add_then_remove_gives_back_the_same_experts_and_calibration(pool_dir, material):
    first = load_pool(pool_dir)
    _add(pool_dir, material)
    remove_expert(pool_dir, "grasp", router_factory=_factory)
    again = load_pool(pool_dir)
    assert again.manifest.experts == first.manifest.experts and again.manifest.calibration == first.manifest.calibration


def _bad_pickle(tmp_path, material):
    import shutil

    d = tmp_path / "pickled"
    shutil.copytree(material["adapters"]["new"], d)
    (d / "adapter_model.safetensors").rename(d / "adapter_model.bin")
    return d


def _corrupt(tmp_path, material):
    import shutil

    d = tmp_path / "corrupt"
    shutil.copytree(material["adapters"]["new"], d)
    (d / "adapter_model.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}")
    return d


def _unparsable(tmp_path, material):
    f = tmp_path / "bad.jsonl"
    f.write_text('{"instruction": "lift the puck", "task": "pick-a"}\n{"instruction": oops}\n')
    return f


def _leftover(folder):
    (folder / "adapters" / "grasp").mkdir()


def _set_fallback(folder):
    text = (folder / "pool.yaml").read_text()
    (folder / "pool.yaml").write_text(text.replace("routing:", "fallback: doors\nrouting:", 1))


REFUSALS = {
    # name: (set-up of the folder before the snapshot or None, the call, the error type, a phrase of the message)
    "taken id": (None, lambda p, m, t: _add(p, m, expert_id="doors"), InputError, "is taken"),
    "missing adapter": (None, lambda p, m, t: _add(p, m, adapter=t / "nowhere"), AdapterError, "does not exist"),
    "pickle adapter": (None, lambda p, m, t: _add(p, m, adapter=_bad_pickle(t, m)), AdapterError, "pickle"),
    "corrupt adapter": (None, lambda p, m, t: _add(p, m, adapter=_corrupt(t, m)), AdapterError, "corrupt"),
    "wrong backbone": (None, lambda p, m, t: _add(p, m, adapter=m["wrong"]), AdapterError, "do not match the backbone"),
    "leftover folder": (_leftover, lambda p, m, t: _add(p, m), InputError, "already exists"),
    "bad example": (None, lambda p, m, t: _add(p, m, examples=["  "]), InputError, "example instructions"),
    "bad id": (None, lambda p, m, t: _add(p, m, expert_id="no spaces"), MoiraError, "experts.2.id"),
    "clashing task": (None, lambda p, m, t: _add(p, m, tasks=["door-a"]), MoiraError, "belongs to both"),
    "neither adapter nor policy": (None, lambda p, m, t: _add(p, m, adapter=None), InputError, "exactly one"),
    "too few texts for alpha": (None, lambda p, m, t: _add(p, m, alpha=0.01), InputError, "needs at least"),
    "remove unknown": (None, lambda p, m, t: remove_expert(p, "grasp", router_factory=_factory), InputError, "no expert"),
    "remove the fallback": (_set_fallback, lambda p, m, t: remove_expert(p, "doors", router_factory=_factory),
                            InputError, "fallback"),
}


@pytest.mark.parametrize("case", sorted(REFUSALS))
def test_every_refusal_leaves_the_pool_byte_identical(case, pool_dir, material, tmp_path):
    setup, call, kind, phrase = REFUSALS[case]
    if setup is not None:
        setup(pool_dir)
    before = _snapshot(pool_dir)
    with pytest.raises(kind) as err:
        call(pool_dir, material, tmp_path)
    assert phrase in str(err.value)
    assert _snapshot(pool_dir) == before


def test_an_unwritable_pool_is_refused_untouched(pool_dir, material, monkeypatch):
    # The suite may run as root, which writes anywhere: the check itself is what is tested.
    import moira.experts.editing as editing

    real = os.access
    monkeypatch.setattr(editing.os, "access", lambda p, mode: False if Path(p) == pool_dir else real(p, mode))
    before = _snapshot(pool_dir)
    with pytest.raises(InputError, match="not writable"):
        _add(pool_dir, material)
    with pytest.raises(InputError, match="not writable"):
        remove_expert(pool_dir, "doors", router_factory=_factory)
    assert _snapshot(pool_dir) == before


def test_a_failed_manifest_write_removes_the_copied_adapter(pool_dir, material, monkeypatch):
    import moira.experts.editing as editing

    def boom(path, text):
        raise OSError("disk full")

    monkeypatch.setattr(editing, "_write_manifest", boom)
    before = _snapshot(pool_dir)
    with pytest.raises(OSError, match="disk full"):
        _add(pool_dir, material)
    assert _snapshot(pool_dir) == before


def test_builtin_pools_are_refused_with_how_to_copy_them(material, monkeypatch):
    from importlib import resources

    import moira.experts.editing as editing

    def never(*a, **k):
        raise AssertionError("a built-in pool was about to be written")

    # Should the refusal break, nothing of the package data is touched all the same.
    monkeypatch.setattr(editing, "_write_manifest", never)
    monkeypatch.setattr(editing, "_copy_adapter", never)
    monkeypatch.setattr(editing.os, "replace", never)

    with pytest.raises(InputError, match="built-in pool .*copy it out") as err:
        _add("metaworld", material)
    assert "cp -r" in str(err.value)
    inside = Path(str(resources.files("moira.experts") / "pools" / "metaworld"))
    with pytest.raises(InputError, match="built-in pool"):
        remove_expert(inside, "mw_push", router_factory=_factory)


def test_examples_files_read_lines_or_json_lines(tmp_path):
    plain = tmp_path / "plain.txt"
    plain.write_text("# my drawer skill\nopen the drawer\n\n  close the drawer  \n")
    assert [(e.instruction, e.task) for e in read_examples(plain)] == [("open the drawer", None), ("close the drawer", None)]
    js = tmp_path / "x.jsonl"
    js.write_text('{"instruction": "open it", "task": "t1"}\n{"instruction": "shut it"}\n')
    assert [(e.instruction, e.task) for e in read_examples(js)] == [("open it", "t1"), ("shut it", None)]
    for bad, phrase in [('{"instruction": 3}\n', "non-empty string"), ('{"text": "x"}\n', "unknown key"),
                        ("\n# only a comment\n", "no example"), ('{"instruction": "a"\n', "not a JSON object")]:
        f = tmp_path / "bad.jsonl"
        f.write_text(bad)
        with pytest.raises(InputError, match=phrase):
            read_examples(f)


def test_cli_refusal_is_one_error_line_and_the_pool_is_untouched(pool_dir, material, tmp_path):
    from moira.cli.main import app

    before = _snapshot(pool_dir)
    res = CliRunner().invoke(app, ["pools", "add-expert", str(pool_dir), "--id", "x", "--adapter",
                                   str(material["wrong"]), "--description", "d", "--abstract", "a",
                                   "--examples", str(_unparsable(tmp_path, material))])
    assert res.exit_code == 1
    lines = [x for x in res.output.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "bad.jsonl:2" in lines[0]
    assert _snapshot(pool_dir) == before


CLI_REFUSALS = {
    # name: (extra set-up with monkeypatch, argv after `moira pools`, a phrase of the error line)
    "taken id": (None, lambda p, m, t: ["add-expert", p, "--id", "doors", "--adapter", m["adapters"]["new"]], "is taken"),
    "bad adapter": (None, lambda p, m, t: ["add-expert", p, "--id", "x", "--adapter", _corrupt(t, m)], "corrupt"),
    "wrong backbone": (None, lambda p, m, t: ["add-expert", p, "--id", "x", "--adapter", m["wrong"]],
                       "do not match the backbone"),
    "bad examples": (None, lambda p, m, t: ["add-expert", p, "--id", "x", "--adapter", m["adapters"]["new"],
                                            "--examples", _unparsable(t, m)], "bad.jsonl:2"),
    "unwritable pool": ("unwritable", lambda p, m, t: ["add-expert", p, "--id", "x", "--adapter", m["adapters"]["new"]],
                        "not writable"),
    "remove unknown": (None, lambda p, m, t: ["remove-expert", p, "--id", "nobody"], "no expert"),
    "remove from unwritable pool": ("unwritable", lambda p, m, t: ["remove-expert", p, "--id", "doors"], "not writable"),
}


@pytest.mark.parametrize("case", sorted(CLI_REFUSALS))
def test_every_cli_refusal_is_one_error_line_and_the_pool_is_byte_identical(case, pool_dir, material, tmp_path,
                                                                            monkeypatch):
    from moira.cli.main import app

    setup, argv, phrase = CLI_REFUSALS[case]
    if setup == "unwritable":  # the suite may run as root, which writes anywhere: the check itself is tested
        import moira.experts.editing as editing

        real = os.access
        monkeypatch.setattr(editing.os, "access", lambda p, mode: False if Path(p) == pool_dir else real(p, mode))
    args = [str(a) for a in argv(pool_dir, material, tmp_path)]
    if args[0] == "add-expert":
        args += ["--description", "d", "--abstract", "a"]
        if "--examples" not in args:
            args += ["--examples", str(material["examples"])]
    before = _snapshot(pool_dir)
    res = CliRunner().invoke(app, ["pools", *args])
    assert res.exit_code == 1, res.output
    lines = [x for x in res.output.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and phrase in lines[0], res.output
    assert _snapshot(pool_dir) == before


def test_a_pool_too_small_for_its_own_target_is_edited_uncalibrated_and_says_so(pool_dir, material):
    # The pool's record asks for alpha 0.01 (99 texts; it has 18): adding an expert still works, the
    # default router's record (computed on the old experts) is dropped and the reason is returned.
    manifest = pool_dir / "pool.yaml"
    manifest.write_text(manifest.read_text().replace("alpha: 0.2", "alpha: 0.01"))
    res = _add(pool_dir, material)
    assert res.calibration == () and "needs at least" in res.uncalibrated
    pool = load_pool(pool_dir)
    assert "grasp" in pool.ids and pool.manifest.calibration == []
    assert _add(pool_dir, material, expert_id="grasp2", tasks=["g2"], alpha=0.2).uncalibrated is None  # a target it meets
