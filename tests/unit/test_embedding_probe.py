"""The embedding router's linear probe, slot substitution and template vocabulary option."""

import numpy as np
import pytest

from moira.encoders import HashingEncoder
from moira.errors import InputError
from moira.experts import ExpertPool
from moira.routers import make_router
from moira.routers.probe import LinearProbe, slot_augment, split_slots
from moira.testing import tiny_pool

OBJECTS = ["red cup", "green soup", "blue box", "milk", "butter", "ketchup"]


def shape_pool(**routing) -> ExpertPool:
    """Two experts told apart by their instruction *shape*, sharing every object."""
    basket = [{"instruction": f"pick up the {o} and place it in the basket", "task": f"basket-{i}"}
              for i, o in enumerate(OBJECTS)]
    both = [{"instruction": f"put both the {a} and the {b} on the shelf", "task": f"both-{i}"}
            for i, (a, b) in enumerate(zip(OBJECTS, OBJECTS[1:] + OBJECTS[:1], strict=True))]
    return ExpertPool.from_dict({
        "name": "shapes",
        **({"routing": {"router": "embedding", "descriptions": "all", "options": routing}} if routing else {}),
        "experts": [
            {"id": "basket", "name": "Basket", "examples": basket, "tasks": [x["task"] for x in basket],
             "descriptions": {"simple": "picks up one item and places it in the basket", "abstract": "collects one item"}},
            {"id": "shelf", "name": "Shelf", "examples": both, "tasks": [x["task"] for x in both],
             "descriptions": {"simple": "puts two items on the shelf", "abstract": "stores pairs of items"}},
        ],
    }, source="<shapes>")


@pytest.fixture
def enc():
    return HashingEncoder(512)


def test_split_slots_marks_runs_of_rare_words():
    vocab = {"pick", "up", "the", "and", "place", "it", "in", "basket"}
    shape, slots = split_slots("Pick up the alphabet soup and place it in the basket", vocab)
    assert slots == ["alphabet soup"]
    assert shape == ["pick", "up", "the", None, "and", "place", "it", "in", "the", "basket"]
    assert split_slots("the basket", vocab) == (["the", "basket"], [])


def test_slot_augment_is_deterministic_and_fills_slots_from_the_inventory():
    vocab = frozenset({"pick", "up", "the", "and", "place", "it", "in", "basket", "put", "both", "on", "shelf"})
    texts = ["pick up the milk and place it in the basket", "put both the butter and the ketchup on the shelf"]
    a = slot_augment(texts, [0, 1], vocab, copies=3)
    assert a == slot_augment(texts, [0, 1], vocab, copies=3)
    aug, labels = a
    assert aug and len(aug) == len(labels) and set(labels) == {0, 1}
    inventory = {"milk", "butter", "ketchup"}
    for t, y in zip(aug, labels, strict=True):
        shape, slots = split_slots(t, vocab)
        assert set(slots) <= inventory and t not in texts
        assert (shape[0] == "pick") == (y == 0)  # the shape and the label stay together
    assert len(set(aug)) == len(aug)  # no duplicate copies
    assert slot_augment(texts, [0, 1], vocab, copies=0) == ([], [])
    assert slot_augment(["the basket"], [0], vocab, copies=2) == ([], [])  # nothing to substitute


def test_slot_augment_refuses_bad_arguments():
    with pytest.raises(InputError, match="copies must be >= 0"):
        slot_augment(["a b"], [0], set(), copies=-1)
    with pytest.raises(InputError, match="1 texts and 2 labels"):
        slot_augment(["a b"], [0, 1], set(), copies=1)


def test_linear_probe_maps_classes_to_expert_columns_and_refuses_bad_input():
    x = np.array([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0], [0.1, 0.9]])
    probe = LinearProbe(x, [0, 0, 2, 2], n_experts=3)
    p = probe.predict_proba(np.array([[1.0, 0.0], [0.0, 1.0]]))
    assert p.shape == (2, 3) and np.allclose(p.sum(axis=1), 1.0)
    assert np.all(p[:, 1] == 0.0)  # an expert without texts is never picked
    assert p[0].argmax() == 0 and p[1].argmax() == 2
    with pytest.raises(InputError, match="at least two experts"):
        LinearProbe(x, [1, 1, 1, 1], n_experts=3)
    with pytest.raises(InputError, match="C must be > 0"):
        LinearProbe(x, [0, 0, 2, 2], n_experts=3, c=0.0)
    with pytest.raises(InputError, match="do not match"):
        LinearProbe(x, [0, 2], n_experts=3)
    with pytest.raises(InputError, match="labels must be in"):
        LinearProbe(x, [0, 0, 5, 5], n_experts=3)


def test_probe_decides_the_pick_and_the_fused_score_stays_the_score(enc):
    pool = shape_pool()
    plain = make_router("embedding", pool, encoder=enc, cache=False, descriptions="all")
    probe = make_router("embedding", pool, encoder=enc, cache=False, descriptions="all", probe_c=100.0)
    assert probe.name == "embedding/all+p100" and plain.name == "embedding/all"
    text = "put both the green soup and the milk on the shelf"
    a, b = plain.route(text), probe.route(text)
    assert b.scores == pytest.approx(a.scores)  # what calibrated abstention thresholds is unchanged
    assert abs(sum(b.probabilities.values()) - 1.0) < 1e-9
    assert b.expert_id == "shelf" and b.confidence == b.probabilities["shelf"]
    # Leave-one-task-out refits the probe without the hidden task's example.
    loo = probe.route(text, exclude_task="both-1")
    assert loo.expert_id == "shelf"
    assert set(probe._probes) == {None, "both-1"}


def test_probe_with_slot_substitution_routes_unseen_tasks_by_shape(enc):
    pool = shape_pool()
    probe = make_router("embedding", pool, encoder=enc, cache=False, descriptions="all", template_min_df=3,
                        probe_c=100.0, probe_augment=6)
    assert probe.name == "embedding/all+p100a6"
    for e in pool:
        for x in e.examples:  # each task's own example hidden: an unseen task of a known shape
            assert probe.route(x.instruction, exclude_task=x.task).expert_id == e.id, x.instruction


def test_probe_options_come_from_the_manifest_and_name_the_router(enc):
    pool = shape_pool(template_min_df=4, probe_c=10.0, probe_augment=2, probe_template=False, template_weight=1.0)
    r = make_router(None, pool, encoder=enc, cache=False)
    assert r.name == "embedding/all+t1+m4+p10a2s"
    assert r.template_min_df == 4 and r.probe_c == 10.0 and r.probe_augment == 2 and not r.probe_template
    assert r.route("put both the milk and the butter on the shelf").expert_id == "shelf"


def test_template_min_df_changes_the_template_vocabulary(enc):
    pool = shape_pool()
    low = make_router("embedding", pool, encoder=enc, cache=False, descriptions="all", template_weight=1.0)
    high = make_router("embedding", pool, encoder=enc, cache=False, descriptions="all", template_weight=1.0,
                       template_min_df=7)
    assert "pick" in low._vocab(None) and "pick" not in high._vocab(None)  # 6 examples use "pick"
    assert high.name == "embedding/all+t1+m7" and low.name == "embedding/all+t1"


def test_probe_is_off_without_examples_and_without_two_experts(enc):
    r = make_router("embedding", tiny_pool(), encoder=enc, cache=False, descriptions="simple", probe_c=1.0)
    assert r.probe_c is None and r.name == "embedding/simple"
    # A pool where leave-one-out leaves one expert with texts: the softmax over scores decides.
    one = ExpertPool.from_dict({"name": "one", "experts": [
        {"id": "a", "name": "A", "descriptions": {"simple": "opens the drawer", "abstract": "opens"},
         "examples": [{"instruction": "open the drawer", "task": "t"}], "tasks": ["t"]}]}, source="<one>")
    r1 = make_router("embedding", one, encoder=enc, cache=False, descriptions="all", probe_c=1.0)
    d = r1.route("open the drawer", exclude_task="t")
    assert d.expert_id == "a" and d.confidence == pytest.approx(1.0)


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"probe_c": 0.0}, "probe_c must be > 0"),
    ({"probe_c": -1.0}, "probe_c must be > 0"),
    ({"probe_augment": -2}, "probe_augment must be an integer >= 0"),
    ({"template_min_df": 0}, "template_min_df must be an integer >= 1"),
])
def test_bad_probe_options_are_refused(enc, kwargs, needle):
    with pytest.raises(InputError, match=needle):
        make_router("embedding", shape_pool(), encoder=enc, cache=False, descriptions="all", **kwargs)


@pytest.mark.parametrize("options", [{"probe_c": "10"}, {"probe_augment": 1.5}, {"template_min_df": 0},
                                     {"probe_c": 0.0}, {"probe_templat": True}])
def test_bad_probe_options_in_a_manifest_fail_at_load(options):
    with pytest.raises(Exception, match="probe|template"):
        shape_pool(**options)


@pytest.mark.parametrize("pool_name", ["libero-suites", "metaworld"])
def test_routing_table_rows_are_the_routers_they_are_labelled(pool_name):
    # A row must not borrow the pool's default options (fusion weights, probe): its label is the
    # name of the router that actually ran.
    from moira.benchmarks.routing_table import EMBEDDING_ROWS, key_name
    from moira.experts import load_pool

    pool = load_pool(pool_name)
    for row in EMBEDDING_ROWS:
        r = make_router("embedding", pool, encoder=HashingEncoder(64), cache=False, **row.config)
        assert r.name == key_name(row), row.config
