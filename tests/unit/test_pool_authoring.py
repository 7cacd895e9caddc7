"""Writing one's own pool: `pools show` output loads back as the same pool, the JSON Schema accepts
every shipped pool and refuses broken ones, `pools init` writes a template that works as it stands,
and `pools check` finds everything to fix in one go."""

import copy
import hashlib
import shutil
import json
from pathlib import Path

import jsonschema
import pytest
import yaml
from typer.testing import CliRunner

from moira.cli.main import app
from moira.encoders import HashingEncoder
from moira.experts import ExpertPool, builtin_pool_names, load_pool
from moira.experts.manifest import manifest_schema
from moira.experts.template import SCHEMA_FILE, write_template
from moira.pool_check import check_pool
from moira.routers import embedding as embedding_module
from moira.routers.calibration import in_scope_texts
from moira.testing import TINY_POOL
from moira.testing.routers import make_test_router

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = sorted((ROOT / "src/moira/experts/pools").rglob("*.yaml")) + sorted((ROOT / "examples").rglob("pool.yaml"))


def _err(res):
    return res.stderr if hasattr(res, "stderr") else res.output


@pytest.mark.parametrize("name", builtin_pool_names())
@pytest.mark.parametrize("columns", ["40", "300"])
def test_pools_show_round_trips_for_every_builtin_pool(name, columns, tmp_path):
    # A narrow terminal must not fold a line: the output is YAML, not a rendering of it.
    res = CliRunner().invoke(app, ["pools", "show", name], env={"COLUMNS": columns})
    assert res.exit_code == 0, _err(res)
    out = tmp_path / "f.yaml"  # another folder than the pool's: its weights must still be found
    out.write_text(res.stdout)
    got, want = load_pool(out), load_pool(name)
    assert [got.adapter_path(e) for e in got.ids] == [want.adapter_path(e) for e in want.ids]
    bb, wb = got.manifest.backbone, want.manifest.backbone
    if wb is not None and wb.path is not None:
        assert got.root / bb.path == (want.root / wb.path).resolve()
    paths = {"backbone": None, "experts": None}
    assert got.manifest.model_copy(update=paths) == want.manifest.model_copy(update=paths)
    assert [e.model_copy(update={"adapter": None}) for e in got] == [e.model_copy(update={"adapter": None}) for e in want]
    # --as-written: the manifest verbatim (it loads back the same beside the pool's own file)
    res = CliRunner().invoke(app, ["pools", "show", name, "--as-written"], env={"COLUMNS": columns})
    out.write_text(res.stdout)
    assert load_pool(out).manifest == want.manifest


def test_the_schema_holds_every_shipped_and_example_pool():
    assert len(SHIPPED) >= 5
    validator = jsonschema.Draft202012Validator(manifest_schema())
    for path in SHIPPED:
        errors = [e.message for e in validator.iter_errors(yaml.safe_load(path.read_text()))]
        assert errors == [], path


def test_the_schema_refuses_what_the_manifest_refuses():
    validator = jsonschema.Draft202012Validator(manifest_schema())
    good = copy.deepcopy(TINY_POOL)
    assert validator.is_valid(good)
    for bad in ({**good, "fallbak": "generalist"},                                         # unknown field
                {**good, "experts": []},                                                   # no expert
                {**good, "experts": [{**good["experts"][0], "descriptions": {"simple": "x"}}]},  # no abstract
                {**good, "confidence_threshold": 2}):                                      # out of range
        assert not validator.is_valid(bad), bad
        with pytest.raises(Exception):
            ExpertPool.from_dict(bad)


def test_the_schema_carries_each_fields_description():
    schema = manifest_schema()
    assert "abstains" in schema["properties"]["fallback"]["description"]
    assert "task" in schema["$defs"]["Example"]["properties"]["task"]["description"]


def test_pools_schema_prints_the_schema():
    res = CliRunner().invoke(app, ["pools", "schema"])
    assert res.exit_code == 0 and json.loads(res.stdout) == json.loads(json.dumps(manifest_schema()))


# -- init ------------------------------------------------------------------------------------------
def test_init_writes_a_valid_three_expert_template_with_its_schema(tmp_path):
    res = CliRunner().invoke(app, ["pools", "init", str(tmp_path / "kitchen")])
    assert res.exit_code == 0, _err(res)
    path = tmp_path / "kitchen" / "pool.yaml"
    pool = load_pool(path)
    assert pool.name == "kitchen" and len(pool) == 3 and pool.fallback == "generalist"
    assert json.loads((path.parent / SCHEMA_FILE).read_text()) == json.loads(json.dumps(manifest_schema()))
    assert jsonschema.Draft202012Validator(manifest_schema()).is_valid(yaml.safe_load(path.read_text()))
    # Every example has a task and rephrasings: enough in-scope texts to calibrate at alpha 0.05 as it stands.
    assert all(x.task and x.rephrasings for e in pool for x in e.examples)
    assert len(in_scope_texts(pool)[0]) == 24
    assert path.read_text().startswith("# yaml-language-server: $schema=pool.schema.json")


def test_init_does_not_overwrite_a_pool(tmp_path):
    write_template(tmp_path)
    res = CliRunner().invoke(app, ["pools", "init", str(tmp_path)])
    assert res.exit_code == 1 and "exists already" in _err(res) and "--force" in _err(res)
    assert CliRunner().invoke(app, ["pools", "init", str(tmp_path), "--force"]).exit_code == 0


# -- check -----------------------------------------------------------------------------------------
def _where(found, level):
    return {f.where for f in found if f.level == level}


def test_check_of_the_template_names_the_missing_adapters_and_calibration(tmp_path):
    pool = load_pool(write_template(tmp_path))
    found = check_pool(pool, make_test_router("embedding", pool))
    assert _where(found, "error") == {"backbone", "experts.pick_place.adapter", "experts.wipe.adapter",
                                      "experts.generalist.adapter"}
    assert "'my-vla', which `moira serve` cannot build" in next(f.message for f in found if f.where == "backbone")
    assert _where(found, "warning") == {"calibration"}
    assert "moira calibrate --pool" in next(f.message for f in found if f.where == "calibration")


def _peft_folder(folder: Path) -> str:
    folder.mkdir(parents=True)
    (folder / "adapter_config.json").write_text("{}")
    (folder / "adapter_model.safetensors").write_bytes(b"weights")
    return hashlib.sha256(b"weights").hexdigest()


def test_check_finds_every_problem_at_once(tmp_path):
    data = copy.deepcopy(TINY_POOL)
    data["experts"][0]["examples"].append({"instruction": "shut the drawer"})  # no task
    data["experts"][0]["examples"].append({"instruction": "pull it", "task": "bowl-plate"})  # another's task
    data["experts"][1]["examples"] = []  # a specialist without examples
    data["experts"][1]["descriptions"]["simple"] = data["experts"][0]["descriptions"]["simple"].upper()
    sha = _peft_folder(tmp_path / "adapters" / "drawer")
    data["experts"][0]["adapter"] = {"path": "adapters/drawer", "sha256": "0" * 64}
    data["experts"][2]["adapter"] = "adapters/missing"
    path = tmp_path / "pool.yaml"
    path.write_text(yaml.safe_dump(data))
    pool = load_pool(path)
    found = check_pool(pool, make_test_router("embedding", pool))
    assert _where(found, "error") == {"experts.drawer.adapter.sha256", "experts.generalist.adapter", "backbone"}
    assert _where(found, "warning") == {"experts.drawer.examples", "experts.bowl.examples", "experts.drawer.tasks",
                                        "experts.bowl.descriptions.simple", "experts", "in-scope texts", "calibration"}
    assert "bowl has no adapter" in next(f.message for f in found if f.where == "experts")
    assert "needs at least 19" in next(f.message for f in found if f.where == "in-scope texts")
    assert [f.level for f in found] == sorted((f.level for f in found), key=("error", "warning", "note").index)
    # The right sha256 and the right adapter folder clear those two errors (adapters with no backbone to
    # put them on stay one).
    data["experts"][0]["adapter"]["sha256"] = sha
    _peft_folder(tmp_path / "adapters" / "missing")
    path.write_text(yaml.safe_dump(data))
    assert _where(check_pool(load_pool(path)), "error") == {"backbone"}


def test_check_finds_a_calibration_made_on_other_texts(tmp_path, monkeypatch):
    monkeypatch.setattr(embedding_module, "routing_encoder", lambda model=None: HashingEncoder(256))
    path = write_template(tmp_path)
    assert CliRunner().invoke(app, ["calibrate", "--pool", str(path)]).exit_code == 0
    pool = load_pool(path)
    assert "calibration" not in {f.where for f in check_pool(pool, make_test_router("embedding", pool))}
    # A new example after calibrating: the threshold was computed without it.
    text = path.read_text().replace("  tasks: [wipe-table, wipe-counter, clean-stove]",
                                    "  - instruction: wipe the window\n    task: wipe-window\n"
                                    "  tasks: [wipe-table, wipe-counter, clean-stove, wipe-window]")
    path.write_text(text)
    pool = load_pool(path)
    stale = [f for f in check_pool(pool, make_test_router("embedding", pool)) if f.where == "calibration"]
    assert len(stale) == 1 and "made on 24 in-scope texts, the pool gives 25 now" in stale[0].message


def test_pools_check_exits_1_with_every_finding_and_0_when_clean(tmp_path, monkeypatch):
    monkeypatch.setattr(embedding_module, "routing_encoder", lambda model=None: HashingEncoder(256))
    path = write_template(tmp_path)
    res = CliRunner().invoke(app, ["pools", "check", str(path)])
    assert res.exit_code == 1
    assert "4 error(s), 1 warning(s)" in res.stdout and res.stdout.count("experts.") == 3
    # Weights that serve: the built-in Meta-World backbone and three of its adapters.
    mw = load_pool("metaworld")
    data = yaml.safe_load(path.read_text())
    data["backbone"] = {**mw.to_dict()["backbone"], "path": str(mw.root / mw.manifest.backbone.path)}
    for e, src in zip(data["experts"], ("mw_grasp", "mw_articulate", "mw_generalist"), strict=True):
        shutil.copytree(mw.adapter_path(src), tmp_path / "adapters" / e["id"])
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    assert CliRunner().invoke(app, ["calibrate", "--pool", str(path)]).exit_code == 0
    res = CliRunner().invoke(app, ["pools", "check", str(path), "--json"])
    assert res.exit_code == 0, res.stdout
    assert json.loads(res.stdout)["ok"] is True and json.loads(res.stdout)["findings"] == []


def test_pools_check_of_an_invalid_manifest_lists_its_problems(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"name": "x", "experts": [{"id": "a", "name": "A"}], "fallbak": 1}))
    res = CliRunner().invoke(app, ["pools", "check", str(bad)])
    assert res.exit_code == 1 and "2 problems" in _err(res) and "fallbak" in _err(res)


def test_pools_show_notes_a_pool_without_calibration_on_stderr_only(tmp_path):
    path = write_template(tmp_path)
    res = CliRunner().invoke(app, ["pools", "show", str(path)])
    assert res.exit_code == 0 and "has no calibration" in _err(res)
    got = load_pool(_write(tmp_path / "f.yaml", res.stdout))
    assert [got.adapter_path(e) for e in got.ids] == [load_pool(path).adapter_path(e) for e in got.ids]


def _write(path, text):
    path.write_text(text)
    return path
