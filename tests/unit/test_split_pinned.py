"""The test halves every reported routing and Meta-World figure was measured on, pinned.

The dev / test rule (``moira.tasks.splits``) is positional: inserting a task or a rephrasing in the
middle of a catalogue, instead of appending it, silently moves every later one between the halves,
so options tuned on the old dev half would be reported on rows they were tuned on. If this test
fails, append instead, or re-tune on the new dev half and re-measure before updating the digests.
"""

import hashlib

import pytest

from moira.experts import load_pool
from moira.tasks import default_task_set, load_task_set
from moira.tasks.splits import split_items

PINNED = {  # pool: (test-half rephrasings, digest of "task<TAB>instruction" lines in order)
    "libero-spatial-goal": (30, "66aaa5bd5704e412"),
    "libero-suites": (60, "0fd140b649047d1f"),
    "gr1-embodiments": (30, "0c5b04c9aa86c434"),
    "metaworld": (50, "35df382209ac09d1"),
}


@pytest.mark.parametrize("pool_name", sorted(PINNED))
def test_the_test_half_of_every_builtin_catalogue_is_unchanged(pool_name):
    pool = load_pool(pool_name)
    items = [it for it in split_items(load_task_set(default_task_set(pool), pool, perturbed=True), "test")
             if it.variant == "perturbed"]
    digest = hashlib.sha256("\n".join(f"{it.task}\t{it.instruction}" for it in items).encode()).hexdigest()[:16]
    assert (len(items), digest) == PINNED[pool_name], (
        f"the test half of {pool_name!r} changed: a task or rephrasing was inserted mid-catalogue or edited "
        "(see this file's docstring)")
