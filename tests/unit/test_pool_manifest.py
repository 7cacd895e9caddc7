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


BAD_MANIFESTS = [
    (lambda d: d["experts"][1].update(id="drawer"), ["duplicate expert ids", "drawer"]),
    (lambda d: d["experts"][0]["descriptions"].update(simple="   "), ["experts.0.descriptions.simple", "empty"]),
    (lambda d: d.update(fallback="nobody"), ["fallback 'nobody'", "generalist"]),
    (lambda d: d["experts"][0].pop("descriptions"), ["experts.0.descriptions", "Field required"]),
    (lambda d: d["experts"][0].update(id="has space"), ["experts.0.id", "'has space'"]),
    (lambda d: d["experts"][1]["tasks"].append("open-drawer"), ["open-drawer", "'drawer'", "'bowl'"]),
    (lambda d: d["experts"][1].update(held_out_tasks=["bowl-plate"]), ["both 'tasks' and 'held_out_tasks'"]),
    (lambda d: d.update(confidence_threshold=1.5), ["confidence_threshold", "1.5"]),
    (lambda d: d["experts"][0].update(colour="red"),
     ["experts.0.colour", "unknown field 'colour'", "Allowed: adapter, descriptions, embodiment"]),
    (lambda d: d.update(experts=[]), ["experts", "at least 1"]),
]


@pytest.mark.parametrize(("mutate", "needles"), BAD_MANIFESTS)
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


# -- routing.options and backbone.config, checked against the registered router / backbone kind --
MW_CONFIG = {"state_dim": 39, "action_dim": 4, "text_dim": 384, "text_proj": 64, "hidden": 256, "horizon": 4}

TYPOS = [
    pytest.param({"routing": {"router": "embedding", "options": {"temprature": 0.05}}},
                 ["routing.options.temprature", "unknown option 'temprature' of router 'embedding'",
                  "Did you mean 'temperature'?", ("Allowed: cache, calibrated, description_weight, lexical_weight, model, normalize, "
                   "novel_description_weight, novelty_threshold, probe_augment, probe_c, probe_template, score_threshold, "
                   "spelling, spelling_real_words, temperature, template_min_df, template_weight, threshold, top.")],
                 id="option-typo"),
    pytest.param({"routing": {"router": "embedding", "options": {"temperature": "cold"}}},
                 ["routing.options.temperature", "valid number", "(got 'cold')"], id="option-wrong-type"),
    pytest.param({"routing": {"router": "embedding", "options": {"temperature": 0}}},
                 ["routing.options.temperature", "greater than 0", "(got 0)"], id="option-out-of-range"),
    pytest.param({"routing": {"router": "embedding", "options": {"cache": "yes"}}},
                 ["routing.options.cache", "valid boolean", "(got 'yes')"], id="option-no-coercion"),
    pytest.param({"routing": {"router": "prompt", "options": {"mdoe": "score"}}},
                 ["routing.options.mdoe", "of router 'prompt'", "Did you mean 'mode'", "max_new_tokens"],
                 id="prompt-option-typo"),
    pytest.param({"routing": {"router": "prompt", "options": {"mode": "chanel"}}},
                 ["routing.options.mode", "'channel', 'score' or 'generate'", "(got 'chanel')"], id="prompt-mode"),
    pytest.param({"routing": {"router": "prompt", "descriptions": "examples"}},
                 ["routing.descriptions", "'simple', 'abstract' or 'all'", "(got 'examples')"],
                 id="prompt-descriptions"),
    pytest.param({"routing": {"router": "cascade", "options": {"short_list": 2}}},
                 ["routing.options.short_list", "Did you mean 'shortlist'"], id="cascade-option-typo"),
    pytest.param({"routing": {"router": "embedding", "options": {"descriptions": "all"}}},
                 ["routing.options.descriptions", "set it as routing.descriptions"], id="descriptions-as-option"),
    pytest.param({"routing": {"router": "embeding"}},
                 ["routing.router", "unknown router 'embeding'", "Did you mean 'embedding'?",
                  "Known: cascade, embedding, prompt."], id="unknown-router"),
    pytest.param({"backbone": {"kind": "metaworld-mlp", "config": {**MW_CONFIG, "hiden": 128}}},
                 ["backbone.config.hiden", "unknown setting 'hiden' of backbone kind 'metaworld-mlp'",
                  "Did you mean 'hidden'?", "Allowed: action_dim, hidden, horizon, state_dim, text_dim, text_proj."],
                 id="backbone-config-typo"),
    pytest.param({"backbone": {"kind": "metaworld-mlp", "config": {"hidden": "wide"}}},
                 ["backbone.config.hidden", "valid integer", "(got 'wide')"], id="backbone-config-wrong-type"),
    pytest.param({"backbone": {"kind": "metaworld-mlp", "config": {"horizon": 0}}},
                 ["backbone.config", "MetaWorldMLPConfig.horizon must be a positive integer, got 0"],
                 id="backbone-config-check"),
    pytest.param({"backbone": {"kind": "metaworld-mpl", "config": MW_CONFIG}},
                 ["backbone.config", "'metaworld-mpl' is a display-only name", "Did you mean 'metaworld-mlp'?"],
                 id="backbone-kind-typo"),
    pytest.param({"routng": {"router": "embedding"}},
                 ["routng", "unknown field 'routng' at the top level", "Did you mean 'routing'?"], id="top-level-typo"),
]


@pytest.mark.parametrize(("overrides", "needles"), TYPOS)
def test_a_typo_is_one_line_naming_the_field_and_the_allowed_ones(tmp_path, overrides, needles):
    path = _write(tmp_path, {**_data(), **overrides})
    with pytest.raises(PoolError) as err:
        ExpertPool.from_file(path)
    msg = str(err.value)
    assert "\n" not in msg, msg
    assert msg.startswith(f"{path}: invalid pool manifest: ")
    for needle in needles:
        assert needle in msg, msg


def test_every_problem_is_reported_at_once(tmp_path):
    data = {**_data(), "routing": {"router": "embedding", "options": {"temprature": 0.1, "top": 0}},
            "backbone": {"kind": "metaworld-mlp", "config": {"hiden": 1}}, "confidence_threshold": 2}
    with pytest.raises(PoolError) as err:
        ExpertPool.from_file(_write(tmp_path, data))
    msg = str(err.value)
    assert "(4 problems)" in msg
    for loc in ("confidence_threshold", "routing.options.temprature", "routing.options.top", "backbone.config.hiden"):
        assert f"  - {loc}: " in msg


def test_valid_options_and_configs_load_and_reach_the_router(tmp_path):
    from moira.routers import make_router
    from moira.testing import hashing_encoder

    pool = tiny_pool(routing={"router": "embedding", "descriptions": "examples",
                              "options": {"temperature": 0.2, "top": 2, "cache": False}},
                     backbone={"kind": "metaworld-mlp", "config": {"hidden": 32}})
    router = make_router(None, pool, encoder=hashing_encoder())
    assert router.name == "embedding/examples" and router.temperature == 0.2 and router.top == 2
    # display-only kinds (remote or external backbones) carry a name, no config
    assert tiny_pool(backbone={"kind": "pi0-base"}).manifest.backbone.kind == "pi0-base"
    tiny_pool(routing={"router": "cascade", "descriptions": "abstract",
                       "options": {"shortlist": 2, "mode": "score", "embedding_descriptions": "examples"}})


def test_every_registered_router_declares_closed_options():
    from moira.routers import router_names
    from moira.routers.base import ROUTERS, RouterOptions
    from moira.schemas import ROUTER_OPTIONS

    for name in router_names():
        schema = ROUTER_OPTIONS[name]
        assert issubclass(schema, RouterOptions) and ROUTERS[name].Options is schema
        assert schema.model_config["extra"] == "forbid"
