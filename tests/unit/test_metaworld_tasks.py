"""The Meta-World catalogue: every env once, families cover all, held-out tasks, rephrasings."""

import importlib.util

import pytest

from moira.tasks import metaworld as mt
from moira.tasks import catalog


def test_catalogue_is_registered_and_complete():
    tasks = catalog("metaworld")
    assert len(tasks) == 50
    assert len({t.id for t in tasks}) == 50


def test_families_cover_every_task_once_and_each_has_a_held_out_task():
    fams = mt.families()
    assert len(fams) >= 4
    ids = [t for ts in fams.values() for t in ts]
    assert sorted(ids) == sorted(mt.task_by_id())
    held = mt.held_out_tasks()
    for fam, ts in fams.items():
        assert held[fam], fam
        assert set(held[fam]) < set(ts)


def test_rephrasings_differ_from_the_instruction():
    for t in mt.metaworld_tasks():
        assert len(t.perturbed) >= 2
        assert t.instruction not in t.perturbed
        assert len(set(t.perturbed)) == len(t.perturbed)
    instructions = [t.instruction for t in mt.metaworld_tasks()]
    assert len(set(instructions)) == len(instructions)


@pytest.mark.skipif(importlib.util.find_spec("metaworld") is None, reason="metaworld not installed")
def test_ids_are_the_scripted_policy_env_names():
    from metaworld.policies import ENV_POLICY_MAP

    assert set(ENV_POLICY_MAP) == set(mt.task_by_id())
