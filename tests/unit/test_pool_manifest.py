import copy

import pytest
import yaml

from moira.errors import PoolError, UnknownNameError
from moira.experts import ExpertPool, load_pool
from moira.testing import TINY_POOL, tiny_pool


def _data():
    return copy.deepcopy(TINY_POOL)


def test_tiny_pool_loads_with_lookups():
    pool = tiny_pool()
    assert pool.ids == ["drawer", "bowl", "generalist"]
    assert pool.expert_for_task("bowl-basket") == "bowl"  # held-out tasks have an owner too
    assert pool.texts("examples")["generalist"] == ["does every household task reasonably well"]
    assert len(pool.texts("all")["drawer"]) == 4
    assert pool["bowl"].examples[0].task == "bowl-plate"


def _write(tmp_path, data):
    path = tmp_path / "pool.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize(
    ("mutate", "needles"),
    [
        (lambda d: d["experts"][1].update(id="drawer"), ["duplicate expert ids", "drawer"]),
        (lambda d: d["experts"][0]["descriptions"].update(simple="   "), ["experts.0.descriptions.simple", "empty"]),
        (lambda d: d.update(fallback="nobody"), ["fallback 'nobody'", "generalist"]),
        (lambda d: d["experts"][0].pop("descriptions"), ["experts.0.descriptions", "Field required"]),
        (lambda d: d["experts"][0].update(id="has space"), ["experts.0.id", "'has space'"]),
        (lambda d: d["experts"][1]["tasks"].append("open-drawer"), ["open-drawer", "'drawer'", "'bowl'"]),
        (lambda d: d["experts"][1].update(held_out_tasks=["bowl-plate"]), ["both 'tasks' and 'held_out_tasks'"]),
        (lambda d: d.update(confidence_threshold=1.5), ["confidence_threshold", "1.5"]),
        (lambda d: d["experts"][0].update(colour="red"), ["experts.0.colour", "Extra inputs"]),
        (lambda d: d.update(experts=[]), ["experts", "at least 1"]),
    ],
)
def test_bad_manifest_names_file_field_and_value(tmp_path, mutate, needles):
    data = _data()
    mutate(data)
    path = _write(tmp_path, data)
    with pytest.raises(PoolError) as err:
        ExpertPool.from_file(path)
    msg = str(err.value)
    assert str(path) in msg
    for needle in needles:
        assert needle in msg


def test_malformed_yaml_and_missing_file(tmp_path):
    bad = tmp_path / "pool.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(PoolError, match="not valid YAML"):
        ExpertPool.from_file(bad)
    with pytest.raises(PoolError, match="no such pool file"):
        ExpertPool.from_file(tmp_path / "missing.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(PoolError, match="must be a mapping"):
        ExpertPool.from_file(tmp_path / "list.yaml")


def test_unknown_builtin_pool_suggests_names():
    with pytest.raises(UnknownNameError) as err:
        load_pool("libero-suite")
    assert "Did you mean 'libero-suites'" in str(err.value)


def test_unknown_expert_and_task_lookups():
    pool = tiny_pool()
    with pytest.raises(UnknownNameError, match="did you mean|Did you mean"):
        pool["drawr"]
    with pytest.raises(UnknownNameError, match="unknown task"):
        pool.expert_for_task("fly-away")


def test_with_experts_drops_missing_fallback_and_fingerprint_changes():
    pool = tiny_pool()
    sub = pool.with_experts(pool.experts[:2], name="sub")
    assert sub.fallback is None and sub.ids == ["drawer", "bowl"]
    assert sub.fingerprint() != pool.fingerprint()


def test_adapter_paths_resolve_against_manifest_folder(tmp_path):
    data = _data()
    data["experts"][0]["adapter"] = "adapters/drawer"
    data["experts"][1]["adapter"] = {"path": "/abs/bowl", "sha256": "ab" * 32}
    pool = ExpertPool.from_file(_write(tmp_path, data))
    assert pool.adapter_path("drawer") == tmp_path / "adapters" / "drawer"
    assert str(pool.adapter_path("bowl")) == "/abs/bowl"
    assert pool.adapter_path("generalist") is None
