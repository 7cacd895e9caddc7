"""Task catalogues and task sets: parsing rules, file validation, LeRobot loaders (no models loaded)."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from moira.tasks.gr1 import gr1_rows
from moira.tasks import (
    TaskInfo,
    TaskItem,
    catalog,
    catalog_names,
    default_task_set,
    load_jsonl_tasks,
    load_lerobot_tasks,
    load_task_set,
    register_catalog,
    task_set_names,
)
from moira.tasks.catalog import unregister_catalog
from moira.tasks.libero import _libero_perturbed, libero_catalog, libero_language_from_stem
from moira.errors import InputError, TaskSetError, UnknownNameError
from moira.experts import ExpertPool


def _pool(experts: dict[str, list[str]], held: dict[str, list[str]] | None = None, name: str = "toy") -> ExpertPool:
    held = held or {}
    return ExpertPool.from_dict(
        {
            "name": name,
            "experts": [
                {
                    "id": e,
                    "name": e,
                    "descriptions": {"simple": f"does {e}", "abstract": f"intent of {e}"},
                    "tasks": tasks,
                    "held_out_tasks": held.get(e, []),
                }
                for e, tasks in experts.items()
            ],
        }
    )


# -- LIBERO parsing rules on a fake bddl tree ----------------------------------------------------
def _bddl(language: str) -> str:
    return f"(define (problem LIBERO_Tabletop_Manipulation)\n  (:domain robosuite)\n  (:language {language})\n    (:regions\n  )\n)\n"


@pytest.fixture
def bddl_root(tmp_path: Path) -> Path:
    files = {
        "libero_spatial/pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate.bddl": "Pick the akita black bowl on the stove and place it on the plate",
        "libero_goal/turn_on_the_stove.bddl": "Turn on the stove",  # differs only in case -> no alt
        "libero_10/KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it.bddl": "Turn on the stove and put the moka pot on it.",
        "libero_90/LIVING_ROOM_SCENE10_put_the_mug_on_the_plate.bddl": "Put the red mug on the plate",
        "libero_100/KITCHEN_SCENE1_ignored.bddl": "ignored: not a suite we read",
    }
    for rel, lang in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(_bddl(lang))
    return tmp_path


def test_language_rule_matches_libero():
    assert libero_language_from_stem("KITCHEN_SCENE3_turn_on_the_stove") == "turn on the stove"
    # two-digit scene numbers lose the whole prefix too (LIBERO special-cases SCENE10)
    assert libero_language_from_stem("LIVING_ROOM_SCENE10_put_the_mug") == "put the mug"
    # lower-case stems (spatial, object, goal) keep every word, even a later "SCENE"
    assert libero_language_from_stem("open_the_top_drawer") == "open the top drawer"


def test_libero_catalog_parses_fake_tree(bddl_root: Path):
    tasks = libero_catalog(bddl_root, perturbed={"turn_on_the_stove": ("switch the stove on", "power on the stove")})
    by_id = {t.id: t for t in tasks}
    assert set(by_id) == {
        "pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate",
        "turn_on_the_stove",
        "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
        "LIVING_ROOM_SCENE10_put_the_mug_on_the_plate",
    }
    spatial = by_id["pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate"]
    assert spatial.suite == "libero_spatial"
    assert spatial.instruction == "pick up the black bowl on the stove and place it on the plate"
    assert spatial.alt_instructions == ("Pick the akita black bowl on the stove and place it on the plate",)
    # case and a final full stop are not a difference
    assert by_id["turn_on_the_stove"].alt_instructions == ()
    assert by_id["KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it"].alt_instructions == ()
    assert by_id["KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it"].instruction == (
        "turn on the stove and put the moka pot on it"
    )
    assert by_id["LIVING_ROOM_SCENE10_put_the_mug_on_the_plate"].instruction == "put the mug on the plate"
    assert by_id["turn_on_the_stove"].perturbed == ("switch the stove on", "power on the stove")


def test_libero_catalog_refuses_missing_language_line(tmp_path: Path):
    p = tmp_path / "libero_goal" / "broken.bddl"
    p.parent.mkdir(parents=True)
    p.write_text("(define (problem x) (:domain robosuite))")
    with pytest.raises(TaskSetError, match=r"broken\.bddl: no \(:language"):
        libero_catalog(tmp_path, perturbed={})


def test_libero_catalog_refuses_rephrasing_of_unknown_task(bddl_root: Path):
    with pytest.raises(TaskSetError, match="not_a_task"):
        libero_catalog(bddl_root, perturbed={"not_a_task": ("a", "b")})


def test_libero_catalog_missing_root(tmp_path: Path):
    with pytest.raises(TaskSetError, match="no such LIBERO bddl folder"):
        libero_catalog(tmp_path / "nope", perturbed={})


# -- the bundled rephrasings file ----------------------------------------------------------------
def test_every_main_libero_task_has_two_real_rephrasings():
    """Every task of spatial/object/goal/10 named in the file has >= 2 distinct rephrasings != original."""
    rephrased = _libero_perturbed()
    # The 40 task ids of the four main suites, as the file keys them (checked against the real
    # package in the integration test); here: count and quality.
    assert len(rephrased) == 40
    for task, texts in rephrased.items():
        original = libero_language_from_stem(task)
        norm = {" ".join(t.lower().split()) for t in texts}
        assert len(norm) == len(texts) >= 2, task
        assert original not in norm, f"{task}: a rephrasing repeats the original"
        # not a word shuffle: the multiset of words must differ from the original's
        for t in texts:
            assert sorted(t.lower().split()) != sorted(original.split()), f"{task}: {t!r} only shuffles words"


def test_gr1_catalog_tasks_and_rephrasings():
    tasks = catalog("gr1")
    by_id = {t.id: t for t in tasks}
    for tid, emb in {
        "CanSort": "arms_only",
        "PlacematToPlate": "arms_waist",
        "Pouring": "full_upper_body",
        "WineToCabinet": "arms_waist",
        "CuttingboardToTieredBasket": "arms_waist",
        "Coffee": "full_upper_body",
    }.items():
        assert by_id[tid].embodiment == emb
    assert sum(t.embodiment == "arms_waist" for t in tasks) == 24
    for t in tasks:
        assert t.suite == "gr1" and t.instruction_source
        assert len(set(t.perturbed)) >= 2 and t.instruction not in t.perturbed, t.id
        for text in t.perturbed:
            assert sorted(text.lower().split()) != sorted(t.instruction.lower().split()), (t.id, text)
    splits = {r["id"]: r["split"] for r in gr1_rows()}
    assert {k for k, v in splits.items() if v == "train"} == {"CanSort", "PlacematToPlate", "Pouring"}
    assert {k for k, v in splits.items() if v == "held_out"} == {"WineToCabinet", "CuttingboardToTieredBasket", "Coffee"}


# -- registry ------------------------------------------------------------------------------------
def test_registry_names_and_unknown():
    assert {"libero", "gr1", "metaworld"} <= set(catalog_names())
    # modules that register catalogues are imported on first lookup
    assert "metaworld" in catalog_names()
    assert task_set_names() == [*catalog_names(), "pool"]
    with pytest.raises(UnknownNameError, match="Did you mean 'libero'"):
        catalog("libro")


def test_register_catalog_and_load_task_set():
    calls = []

    def loader() -> list[TaskInfo]:
        calls.append(1)
        return [
            TaskInfo("reach-v3", "metaworld", "reach the goal", perturbed=("move to the goal", "go to the target")),
            TaskInfo("push-v3", "metaworld", "push the puck", perturbed=("shove the puck", "slide the puck")),
            TaskInfo("door-open-v3", "metaworld", "open the door", perturbed=("pull the door open", "swing the door open")),
        ]

    register_catalog("toy-mw", loader)
    try:
        assert "toy-mw" in catalog_names()
        pool = _pool({"reacher": ["reach-v3"], "pusher": []}, held={"pusher": ["push-v3"]})
        items = load_task_set("toy-mw", pool)
        assert items == [
            TaskItem("reach the goal", "reacher", "reach-v3", "original"),
            TaskItem("push the puck", "pusher", "push-v3", "original"),  # held-out tasks count too
        ]
        pert = load_task_set("toy-mw", pool, perturbed=True)
        assert [i.instruction for i in pert] == ["move to the goal", "go to the target", "shove the puck", "slide the puck"]
        assert {i.variant for i in pert} == {"perturbed"}
        catalog("toy-mw")
        assert len(calls) == 1  # cached
        with pytest.raises(InputError, match="LIBERO catalogue only"):
            load_task_set("toy-mw", pool, language="bddl")
    finally:
        unregister_catalog("toy-mw")


def test_catalogue_without_pool_tasks_names_the_fitting_one():
    pool = _pool({"a": ["CanSort"], "b": ["Pouring"]}, name="gr1ish")
    register_catalog("empty-cat", lambda: [TaskInfo("x", "s", "do x")])
    try:
        with pytest.raises(TaskSetError, match=r"catalogue 'empty-cat' has no task of pool 'gr1ish'\. Use --tasks gr1"):
            load_task_set("empty-cat", pool)
    finally:
        unregister_catalog("empty-cat")


def test_unknown_task_set_name():
    with pytest.raises(UnknownNameError, match="unknown task set 'gr2'.*Did you mean 'gr1'"):
        load_task_set("gr2", _pool({"a": ["CanSort"]}))


def test_bad_language_value():
    with pytest.raises(InputError, match="language must be one of"):
        load_task_set("gr1", _pool({"a": ["CanSort"]}), language="french")


def test_gr1_task_set_from_catalogue():
    pool = _pool({"arms": ["CanSort"], "body": ["Pouring"]}, held={"body": ["Coffee"]})
    items = load_task_set("gr1", pool)
    assert [(i.task, i.expert) for i in items] == [("CanSort", "arms"), ("Pouring", "body"), ("Coffee", "body")]


# -- JSON Lines files ----------------------------------------------------------------------------
@pytest.fixture
def pool2() -> ExpertPool:
    return _pool({"libero_spatial": [], "libero_goal": []})


def _write(tmp_path: Path, text: str, name: str = "tasks.jsonl") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_jsonl_good(tmp_path: Path, pool2: ExpertPool):
    p = _write(
        tmp_path,
        '{"instruction": "put the bowl on the plate", "expert": "libero_goal", "task": "put_the_bowl_on_the_plate"}\n'
        "\n"
        '{"instruction": "  pick up the black bowl  ", "expert": "libero_spatial", "note": "extra keys are ignored"}\n',
    )
    assert load_jsonl_tasks(p, pool2) == [
        TaskItem("put the bowl on the plate", "libero_goal", "put_the_bowl_on_the_plate", "original"),
        TaskItem("pick up the black bowl", "libero_spatial", None, "original"),
    ]
    assert load_task_set(str(p), pool2) == load_jsonl_tasks(p, pool2)


def test_jsonl_json_array(tmp_path: Path, pool2: ExpertPool):
    p = _write(tmp_path, json.dumps([{"instruction": "turn on the stove", "expert": "libero_goal"}]), "tasks.json")
    assert load_task_set(p, pool2) == [TaskItem("turn on the stove", "libero_goal", None, "original")]


def test_jsonl_unknown_expert(tmp_path: Path, pool2: ExpertPool):
    p = _write(tmp_path, '{"instruction": "a", "expert": "libero_goal"}\n{"instruction": "b", "expert": "libero_10"}\n')
    with pytest.raises(TaskSetError) as err:
        load_jsonl_tasks(p, pool2)
    msg = str(err.value)
    assert f"{p}:2:" in msg and "'expert'" in msg and "'libero_10'" in msg and "pool 'toy'" in msg
    assert "libero_spatial, libero_goal" in msg


def test_jsonl_missing_field(tmp_path: Path, pool2: ExpertPool):
    p = _write(tmp_path, '{"expert": "libero_goal"}\n')
    with pytest.raises(TaskSetError, match=rf"{p}:1: field 'instruction' is missing"):
        load_jsonl_tasks(p, pool2)


def test_jsonl_empty_instruction(tmp_path: Path, pool2: ExpertPool):
    p = _write(tmp_path, '{"instruction": "ok", "expert": "libero_goal"}\n{"instruction": "   ", "expert": "libero_goal"}\n')
    with pytest.raises(TaskSetError) as err:
        load_jsonl_tasks(p, pool2)
    msg = str(err.value)
    assert f"{p}:2:" in msg and "'instruction'" in msg and "must not be empty" in msg and "'   '" in msg


def test_jsonl_wrong_type(tmp_path: Path, pool2: ExpertPool):
    p = _write(tmp_path, '{"instruction": 42, "expert": "libero_goal"}\n')
    with pytest.raises(TaskSetError, match=rf"{p}:1: field 'instruction'.*got 42"):
        load_jsonl_tasks(p, pool2)


def test_jsonl_bad_json(tmp_path: Path, pool2: ExpertPool):
    p = _write(tmp_path, '{"instruction": "a", "expert": "libero_goal"}\n{"instruction": "b", expert: x}\n')
    with pytest.raises(TaskSetError, match=rf"{p}:2: not valid JSON.*expert: x"):
        load_jsonl_tasks(p, pool2)


def test_jsonl_not_an_object(tmp_path: Path, pool2: ExpertPool):
    p = _write(tmp_path, '["put the bowl on the plate", "libero_goal"]\n')
    with pytest.raises(TaskSetError, match=rf"{p}:1: a row must be a JSON object, got list"):
        load_jsonl_tasks(p, pool2)


def test_jsonl_empty_and_missing_file(tmp_path: Path, pool2: ExpertPool):
    with pytest.raises(TaskSetError, match="has no rows"):
        load_jsonl_tasks(_write(tmp_path, "\n\n"), pool2)
    with pytest.raises(TaskSetError, match="no such task file"):
        load_task_set(str(tmp_path / "missing.jsonl"), pool2)


def test_jsonl_refuses_perturbed(tmp_path: Path, pool2: ExpertPool):
    p = _write(tmp_path, '{"instruction": "a", "expert": "libero_goal"}\n')
    with pytest.raises(InputError, match="apply to catalogues"):
        load_task_set(p, pool2, perturbed=True)


# -- LeRobot datasets ----------------------------------------------------------------------------
def _v21(root: Path, rows: list[dict]) -> Path:
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "tasks.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return root


def test_lerobot_v21(tmp_path: Path):
    ds = _v21(
        tmp_path / "gr1_arms_only.CanSort",
        [{"task_index": 1, "task": "sort the blue can"}, {"task_index": 0, "task": "pick up the can and place it in the bin"}],
    )
    assert load_lerobot_tasks(ds) == [(0, "pick up the can and place it in the bin"), (1, "sort the blue can")]
    pool = _pool({"gr1_arms_only": ["CanSort"], "gr1_arms_waist": ["PlacematToPlate"]})
    items = load_task_set(ds, pool)
    assert items == [
        TaskItem("pick up the can and place it in the bin", "gr1_arms_only", "CanSort", "original"),
        TaskItem("sort the blue can", "gr1_arms_only", "CanSort", "original"),
    ]
    # perturbed: the catalogue's rephrasings of the dataset's task
    pert = load_task_set(ds, pool, perturbed=True)
    assert {i.task for i in pert} == {"CanSort"} and len(pert) >= 2


def test_lerobot_folder_of_datasets_by_task_id(tmp_path: Path):
    _v21(tmp_path / "gr1_arms_only.CanSort", [{"task_index": 0, "task": "sort the can"}])
    _v21(tmp_path / "gr1_full_upper_body.Pouring", [{"task_index": 0, "task": "pour the ball"}])
    assert load_lerobot_tasks(tmp_path, task_id="Pouring") == [(0, "pour the ball")]
    with pytest.raises(TaskSetError, match="not a LeRobot dataset"):
        load_lerobot_tasks(tmp_path)


def test_lerobot_task_id_override_and_unknown_task(tmp_path: Path):
    ds = _v21(tmp_path / "my_data", [{"task_index": 0, "task": "put the cup away"}])
    pool = _pool({"w": ["CupToDrawer"]})
    with pytest.raises(TaskSetError, match=r"task 'my_data' \(from the folder name\) is not a task of pool 'toy'.*CupToDrawer"):
        load_task_set(ds, pool)
    assert load_task_set(ds, pool, task_id="CupToDrawer") == [TaskItem("put the cup away", "w", "CupToDrawer", "original")]


def test_lerobot_v21_malformed(tmp_path: Path):
    ds = tmp_path / "d.CanSort"
    (ds / "meta").mkdir(parents=True)
    (ds / "meta" / "tasks.jsonl").write_text('{"task_index": 0, "task": "ok"}\n{"task_index": 1}\n')
    with pytest.raises(TaskSetError, match=r"tasks\.jsonl:2: a row needs 'task_index' and 'task'"):
        load_lerobot_tasks(ds)
    (ds / "meta" / "tasks.jsonl").write_text("not json\n")
    with pytest.raises(TaskSetError, match=r"tasks\.jsonl:1: not valid JSON"):
        load_lerobot_tasks(ds)


def test_lerobot_v30_pandas_index(tmp_path: Path):
    """v3.0: a pandas frame indexed by the task string, written by pandas (unnamed index)."""
    ds = tmp_path / "gr1_arms_waist.PlacematToPlate"
    (ds / "meta").mkdir(parents=True)
    table = pa.table({"task_index": [0, 1], "__index_level_0__": ["pick the apple from the placemat", "pick the pear"]})
    pandas_meta = {"index_columns": ["__index_level_0__"], "columns": []}
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    pq.write_table(table, ds / "meta" / "tasks.parquet")
    assert load_lerobot_tasks(ds) == [(0, "pick the apple from the placemat"), (1, "pick the pear")]
    items = load_task_set(ds, _pool({"gr1_arms_waist": ["PlacematToPlate"]}))
    assert [i.expert for i in items] == ["gr1_arms_waist", "gr1_arms_waist"]


def test_lerobot_v30_task_column(tmp_path: Path):
    ds = tmp_path / "x.Coffee"
    (ds / "meta").mkdir(parents=True)
    pq.write_table(pa.table({"task": ["make coffee"], "task_index": [0]}), ds / "meta" / "tasks.parquet")
    assert load_lerobot_tasks(ds) == [(0, "make coffee")]


def test_lerobot_v30_without_task_strings(tmp_path: Path):
    ds = tmp_path / "x.Coffee"
    (ds / "meta").mkdir(parents=True)
    pq.write_table(pa.table({"task_index": [0]}), ds / "meta" / "tasks.parquet")
    with pytest.raises(TaskSetError, match="cannot find the task strings"):
        load_lerobot_tasks(ds)


def test_existing_path_of_wrong_kind(tmp_path: Path):
    p = _write(tmp_path, "x", "tasks.csv")
    with pytest.raises(TaskSetError, match=r"must be a \.jsonl/\.json file or a LeRobot dataset folder"):
        load_task_set(p, _pool({"a": ["CanSort"]}))


# -- a pool's own task set (its examples and their rephrasings) -----------------------------------
def _own_pool():
    from moira.experts import ExpertPool

    return ExpertPool.from_dict({"name": "own", "experts": [
        {"id": "cups", "name": "Cups", "descriptions": {"simple": "puts cups in the sink", "abstract": "clears dishes"},
         "examples": [{"instruction": "put the cup in the sink", "task": "cup-sink",
                       "rephrasings": ["move the cup into the sink", "place the mug in the sink", "cup to the sink"]}]},
        {"id": "towels", "name": "Towels", "descriptions": {"simple": "folds towels", "abstract": "tidies cloth"},
         "examples": [{"instruction": "fold the towel", "task": "towel-fold", "rephrasings": ["fold up the towel"]},
                      "shake out the towel"]},
    ]})


def test_a_pool_no_catalogue_knows_is_its_own_task_set():
    pool = _own_pool()
    assert default_task_set(pool) == "pool"
    orig = load_task_set("pool", pool)
    # Examples without a task are no rows: nothing says which task they are.
    assert [(i.instruction, i.expert, i.task, i.variant) for i in orig] == [
        ("put the cup in the sink", "cups", "cup-sink", "original"), ("fold the towel", "towels", "towel-fold", "original")]
    pert = load_task_set("pool", pool, perturbed=True)
    assert [i.instruction for i in pert] == ["move the cup into the sink", "place the mug in the sink", "cup to the sink",
                                             "fold up the towel"]
    assert {i.variant for i in pert} == {"perturbed"} and [i.expert for i in pert] == ["cups"] * 3 + ["towels"]


def test_the_dev_half_of_a_pools_rephrasings_are_calibration_texts():
    from moira.routers.calibration import in_scope_texts
    from moira.tasks.splits import split_items

    pool = _own_pool()
    rows, sources = in_scope_texts(pool)
    dev = [i.instruction for i in split_items(load_task_set("pool", pool, perturbed=True), "dev")]
    # rephrasing i of task j is dev when i + j is even: cup-sink (j 0) keeps 0 and 2, towel-fold (j 1) none.
    assert dev == ["move the cup into the sink", "cup to the sink"]
    assert rows == [("put the cup in the sink", "cup-sink"), ("fold the towel", "towel-fold"),
                    *[(t, None) for t in dev], *[(t, "cup-sink") for t in dev]]
    assert sources[1] == "2 pool rephrasings (dev half)"


def test_rephrasings_need_a_task_and_a_pool_without_them_says_where_they_go():
    from moira.errors import PoolError, TaskSetError
    from moira.experts import ExpertPool

    with pytest.raises(PoolError, match="rephrasings need the example's task"):
        ExpertPool.from_dict({"name": "x", "experts": [{"id": "a", "name": "A", "descriptions": {"simple": "s", "abstract": "a"},
                                                         "examples": [{"instruction": "go", "rephrasings": ["move"]}]}]})
    pool = ExpertPool.from_dict({"name": "x", "experts": [{"id": "a", "name": "A", "descriptions": {"simple": "s", "abstract": "a"},
                                                            "examples": [{"instruction": "go", "task": "go"}]}]})
    with pytest.raises(TaskSetError, match="no rephrasings under its examples"):
        load_task_set("pool", pool, perturbed=True)
