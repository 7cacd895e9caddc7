"""The real LIBERO task files (``libero`` package) and the real MiniLM over the built-in pools."""

from __future__ import annotations

import collections

import pytest

from moira.tasks import catalog, load_task_set
from moira.tasks.libero import LIBERO_PERTURBED_SUITES

pytestmark = pytest.mark.integration


def test_real_libero_catalogue():
    pytest.importorskip("libero", reason="the libero package ships the task files")
    tasks = catalog("libero")
    assert len(tasks) == 130
    counts = collections.Counter(t.suite for t in tasks)
    assert counts == {"libero_spatial": 10, "libero_object": 10, "libero_goal": 10, "libero_10": 10, "libero_90": 90}
    main = [t for t in tasks if t.suite in LIBERO_PERTURBED_SUITES]
    assert len(main) == 40
    assert all(len(set(t.perturbed)) >= 2 for t in main)
    # Task.language and the (:language ...) line disagree (beyond case) on 29 tasks
    assert sum(bool(t.alt_instructions) for t in tasks) == 29
    by_id = {t.id: t for t in tasks}
    t = by_id["KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it"]
    assert t.suite == "libero_10" and t.instruction == "turn on the stove and put the moka pot on it"
    s = by_id["pick_up_the_black_bowl_next_to_the_cookie_box_and_place_it_on_the_plate"]
    assert s.alt_instructions == ("Pick the akita black bowl next to the cookies box and place it on the plate",)


@pytest.mark.parametrize(
    "pool_name,tasks,floor",
    [
        # Floors sit a little under what the shipped descriptions measured (0.9499 / 1.00 / 0.838 on
        # original and perturbed): a description edit that loses separation fails here. On
        # spatial-goal the one miss is "put the bowl on the plate" (goal), which MiniLM finds closer
        # to the spatial expert's black-bowl-onto-the-plate description.
        ("libero-spatial-goal", "libero", 0.94),
        ("gr1-embodiments", "gr1", 0.95),
        ("libero-suites", "libero", 0.80),
    ],
)
def test_default_descriptions_separate_the_pool(pool_name: str, tasks: str, floor: float):
    pytest.importorskip("libero", reason="the libero package ships the task files")
    from sklearn.metrics import f1_score

    from moira.experts import load_pool
    from moira.routers import make_router

    pool = load_pool(pool_name)
    router = make_router("embedding", pool, descriptions="simple")
    for perturbed in (False, True):
        items = load_task_set(tasks, pool, perturbed=perturbed)
        got = [d.expert_id for d in router.route_batch([i.instruction for i in items])]
        f1 = f1_score([i.expert for i in items], got, average="macro")
        assert f1 >= floor, (pool_name, perturbed, f1)
