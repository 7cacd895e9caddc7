"""The built-in LIBERO and GR1 pools load, and every task they name exists in a catalogue."""

from __future__ import annotations

import pytest

from moira.tasks import catalog
from moira.tasks.gr1 import gr1_rows
from moira.tasks.libero import _libero_perturbed, libero_language_from_stem
from moira.experts import load_pool

LIBERO_POOLS = {
    "libero-spatial-goal": ["libero_spatial", "libero_goal"],
    "libero-suites": ["libero_spatial", "libero_object", "libero_goal", "libero_10"],
}
GR1_POOL = "gr1-embodiments"
POOLS = [*LIBERO_POOLS, GR1_POOL]

# Object words that an abstract description must not name (the task objects of both benchmarks).
_OBJECT_WORDS = {
    "bowl", "plate", "ramekin", "cookie", "stove", "cabinet", "drawer", "wine", "bottle", "rack",
    "cheese", "basket", "soup", "ketchup", "sauce", "butter", "milk", "juice", "pudding", "dressing",
    "mug", "moka", "microwave", "book", "caddy", "can", "bin", "cup", "ball", "pad", "coffee", "pod",
    "placemat", "tray", "pan", "pot", "shelf", "potato", "board",
}


@pytest.mark.parametrize("name", POOLS)
def test_pool_loads_without_fallback(name: str):
    pool = load_pool(name)
    assert pool.name == name
    assert pool.fallback is None
    assert pool.manifest.backbone is not None and pool.manifest.backbone.path is None
    for e in pool:
        # about 35 tokens each: allow a generous band, but not a one-liner or an essay
        for text in (e.descriptions.simple, e.descriptions.abstract):
            assert 15 <= len(text.split()) <= 50, (e.id, text)


@pytest.mark.parametrize("name", POOLS)
def test_abstract_descriptions_name_no_objects(name: str):
    for e in load_pool(name):
        words = {w.strip(".,;:()").lower() for w in e.descriptions.abstract.split()}
        assert not words & _OBJECT_WORDS, (e.id, sorted(words & _OBJECT_WORDS))


@pytest.mark.parametrize("name,suites", LIBERO_POOLS.items())
def test_libero_pools_cover_their_suites(name: str, suites: list[str]):
    pool = load_pool(name)
    assert pool.ids == suites
    rephrased = _libero_perturbed()
    for e in pool:
        assert len(e.tasks) == 10 and not e.held_out_tasks
        # examples are the Task.language strings of the expert's own tasks
        assert [(x.instruction, x.task) for x in e.examples] == [(libero_language_from_stem(t), t) for t in e.tasks]
        assert all(t in rephrased for t in e.tasks)
    assert pool.manifest.backbone.kind == "pi0-base"


def test_gr1_pool_split_matches_catalogue():
    pool = load_pool(GR1_POOL)
    assert pool.ids == ["gr1_arms_only", "gr1_arms_waist", "gr1_full_upper_body"]
    assert pool.manifest.backbone.kind == "gr00t-n1-2b"
    rows = {r["id"]: r for r in gr1_rows()}
    trained = {t for e in pool for t in e.tasks}
    assert trained == {"CanSort", "PlacematToPlate", "Pouring"}
    paper_held = {t for e in pool for t in e.meta["paper_held_out"]}
    assert paper_held == {"WineToCabinet", "CuttingboardToTieredBasket", "Coffee"}
    # every GR1 task is placed, with the expert of its embodiment
    assert set(pool.task_owner) == set(rows)
    for task, expert in pool.task_owner.items():
        assert expert == f"gr1_{rows[task]['embodiment']}"
        assert pool[expert].embodiment == rows[task]["embodiment"]
    for e in pool:
        assert [(x.instruction, x.task) for x in e.examples] == [(rows[t]["instruction"], t) for t in e.tasks]


@pytest.mark.parametrize("name", POOLS)
def test_every_pool_task_exists_in_a_catalogue(name: str):
    cat = "gr1" if name == GR1_POOL else "libero"
    if cat == "libero":
        pytest.importorskip("libero", reason="the libero package ships the task files")
    ids = {t.id for t in catalog(cat)}
    missing = sorted(set(load_pool(name).task_owner) - ids)
    assert not missing
