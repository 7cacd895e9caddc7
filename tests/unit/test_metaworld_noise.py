"""The dev / test split of the Meta-World rephrasings in the bench, and the text-noise selection's
choice logic on fake episodes (no simulator, no training)."""

import dataclasses

import pytest

from moira.benchmarks.metaworld_bench import EPISODE_COLUMNS, HELD_CONDITIONS, PROFILES, BenchProfile, build_items
from moira.benchmarks.metaworld_noise import (GRID, SELECTION_PROFILE, choose, grid_pool, paired_against, run_selection,
                                              summarise, to_json)
from moira.errors import InputError
from moira.experts import load_pool
from moira.tasks import load_task_set
from moira.tasks.metaworld import metaworld_tasks, task_by_id
from moira.tasks.splits import rephrasings_by_task, split_items
from moira.train.metaworld import TEXT_NOISE_DEFAULT


def test_rephrasing_halves_partition_every_task():
    dev, test = (rephrasings_by_task(metaworld_tasks(), p) for p in ("dev", "test"))
    every = rephrasings_by_task(metaworld_tasks(), "all")
    for t in metaworld_tasks():
        assert dev[t.id] and test[t.id], t.id  # two rephrasings per task: one in each half
        assert not set(dev[t.id]) & set(test[t.id])
        assert sorted(dev[t.id] + test[t.id]) == sorted(t.perturbed) == sorted(every[t.id])
    with pytest.raises(InputError):
        rephrasings_by_task(metaworld_tasks(), "train")


@pytest.mark.parametrize("ref", ["metaworld"])
def test_the_halves_are_the_ones_routing_and_calibration_use(ref):
    # calibration and `moira eval routing --split` split the pool's task set; over a pool that owns
    # every catalogue task that is the same split as the bench's
    pool = load_pool(ref)
    items = load_task_set("metaworld", pool, perturbed=True)
    for part in ("dev", "test"):
        mine = rephrasings_by_task(metaworld_tasks(), part)
        assert sorted(it.instruction for it in split_items(items, part)) == sorted(s for v in mine.values() for s in v)


@pytest.mark.parametrize("name", ["smoke", "standard", "quick", "full"])
def test_reported_profiles_evaluate_only_test_rephrasings(name):
    pool = load_pool("metaworld")
    prof = dataclasses.replace(PROFILES[name], episodes=4)
    assert prof.rephrasings == "test"
    test = {s for v in rephrasings_by_task(metaworld_tasks(), "test").values() for s in v}
    dev = {s for v in rephrasings_by_task(metaworld_tasks(), "dev").values() for s in v}
    items = build_items(pool, prof)
    rephrased = [i for i in items if i.condition in ("perturbed", *HELD_CONDITIONS[1:])]
    assert {i.condition for i in rephrased} == {"perturbed", "held_out_perturbed"}
    assert {i.instruction for i in rephrased} <= test and not {i.instruction for i in items} & dev
    for i in rephrased:  # the rephrasing belongs to the episode's own task
        assert i.instruction in task_by_id()[i.task].perturbed
    originals = [i for i in items if i.condition in ("original", "held_out")]
    assert all(i.instruction == task_by_id()[i.task].instruction for i in originals)


def test_selection_profile_is_apart_from_the_report():
    std = PROFILES["standard"]
    assert SELECTION_PROFILE.rephrasings == "dev" and SELECTION_PROFILE.seed != std.seed
    assert not any("s0" in p or p == "metaworld" for p in std.pools)
    assert TEXT_NOISE_DEFAULT in GRID and grid_pool(0.0) == "runs/pools/noise-s0-0"
    items = build_items(load_pool("metaworld"), dataclasses.replace(SELECTION_PROFILE, tasks_per_family=1, episodes=2))
    dev = {s for v in rephrasings_by_task(metaworld_tasks(), "dev").values() for s in v}
    assert {i.instruction for i in items if i.condition == "perturbed"} <= dev
    with pytest.raises(InputError, match="rephrasings"):
        BenchProfile("x", tasks_per_family=1, episodes=1, max_steps=1, routers=(), offline_episodes=0, rephrasings="train")


def test_selection_refuses_the_test_half_and_a_grid_without_the_incumbent():
    with pytest.raises(InputError, match="never the test half"):
        run_selection({0.04: "metaworld"}, dataclasses.replace(SELECTION_PROFILE, rephrasings="test"))
    with pytest.raises(InputError, match="incumbent"):
        run_selection({0.0: "metaworld"}, incumbent=0.04)


def _rows(success: dict[float, dict[tuple[str, str], list[int]]]) -> list[list]:
    """Fake episode rows: value → (method, condition) → per-episode outcomes on tasks a / b."""
    rows = []
    for v, cells in success.items():
        for (m, c), outs in cells.items():
            for k, s in enumerate(outs):
                rows.append([f"noise={v:g}", c, m, "ab"[k % 2], "push", k // 2, "x", False, bool(s), 10, False])
    assert all(len(r) == len(EPISODE_COLUMNS) for r in rows)
    return rows


def _cells(joint_o, joint_p, oracle_o, oracle_p):
    return {("joint", "original"): joint_o, ("joint", "perturbed"): joint_p,
            ("oracle", "original"): oracle_o, ("oracle", "perturbed"): oracle_p}


def test_criterion_pools_the_four_cells_and_takes_the_best():
    ones, zeros, half = [1] * 4, [0] * 4, [1, 0, 1, 0]
    rows = _rows({0.0: _cells(ones, zeros, ones, zeros),      # 8/16: fine on originals, lost when rephrased
                  0.02: _cells(ones, half, ones, half),       # 12/16
                  0.04: _cells(ones, half, half, half),       # 10/16
                  0.08: _cells(half, half, half, half)})      # 8/16
    s = summarise(rows, GRID)
    assert [s[f"noise={v:g}"]["successes"] for v in GRID] == [8, 12, 10, 8]
    assert s["noise=0"]["cells"]["joint/perturbed"] == {"successes": 0, "episodes": 4, "rate": 0.0}
    assert s["noise=0.02"]["score"] == pytest.approx(0.75)
    assert choose(s, incumbent=0.04) == 0.02
    p = paired_against(rows, GRID, 0.04)
    assert set(p) == {"noise=0", "noise=0.02", "noise=0.08"}
    assert p["noise=0.02"]["only_value"] == 2 and p["noise=0.02"]["only_incumbent"] == 0
    assert p["noise=0.02"]["diff_points"] == pytest.approx(100 * 2 / 16) and 0 < p["noise=0.02"]["p_mcnemar"] <= 1


def test_criterion_ties_go_to_the_incumbent_then_the_smallest_value():
    def summary(successes):
        return {f"noise={v:g}": {"text_noise": v, "successes": s, "episodes": 16} for v, s in successes.items()}

    assert choose(summary({0.0: 12, 0.02: 12, 0.04: 12, 0.08: 3}), incumbent=0.04) == 0.04
    assert choose(summary({0.0: 5, 0.02: 12, 0.04: 11, 0.08: 12}), incumbent=0.04) == 0.02
    # exact ties, compared as fractions: 12/16 and 9/12 are the same rate
    unequal = summary({0.0: 12, 0.04: 9})
    unequal["noise=0.04"]["episodes"] = 12
    assert choose(unequal, incumbent=0.04) == 0.04
    with pytest.raises(InputError):
        choose({}, incumbent=0.04)


def test_result_json_keeps_rows_compact():
    import json

    res = {"chosen": 0.04, "episodes": {"columns": ["a"], "rows": [[1], [2]]}}
    text = to_json(res)
    assert json.loads(text) == res and '"rows":[[1],[2]]' in text
