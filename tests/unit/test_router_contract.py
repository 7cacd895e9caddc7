"""The router contract, for every registered router, on the in-library test doubles.

Parametrised over ``router_names()`` (as the regime tests are over ``regime_names()``), so a new
router gets these checks for free: a ``RouteDecision`` over the pool's experts, probabilities that
are a distribution sorted best first, ``route_batch`` equal to ``route`` one by one, refused
inputs, leave-one-out, abstention to the fallback, and a recorded latency.
"""

from __future__ import annotations

import math
import typing

import pytest

from moira.errors import InputError
from moira.routers import Router, router_names
from moira.routers.embedding import EmbeddingRouter
from moira.schemas import ROUTER_OPTIONS
from moira.testing import tiny_pool
from moira.testing.routers import make_test_router
from moira.types import RouteDecision

INSTRUCTIONS = ["open the top drawer", "put the black bowl on the plate", "close the bottom drawer",
                "tidy up the kitchen", "pick up the bowl"]
# Shares no word with any description of the tiny pool: no router should be certain of it.
VAGUE = "zzz qqq"


def _choices(name: str, option: str) -> list[str | None]:
    """The values a ``Literal`` option of router ``name`` takes (from its declared options), or
    [None] when it has no such option."""
    field = ROUTER_OPTIONS[name].model_fields.get(option)
    return list(typing.get_args(field.annotation)) if field is not None else [None]


def _configs(name: str) -> list[dict[str, str]]:
    """Every description kind × mode the router declares (modes use the examples differently)."""
    # A short generation budget: the tiny random LM would otherwise write 48 tokens per rotation.
    short = {"max_new_tokens": 3} if "max_new_tokens" in ROUTER_OPTIONS[name].model_fields else {}
    return [{**short, **{k: v for k, v in (("descriptions", d), ("mode", m)) if v is not None}}
            for d in _choices(name, "descriptions") for m in _choices(name, "mode")]


def _tolerances(router: Router) -> tuple[float, float]:
    """(score, probability) tolerances within which ``route_batch`` and ``route`` may differ on any CPU.

    An embedding stage's cosines are rows of one float32 matrix product, (B, D) queries against the
    expert texts. BLAS sums each row's D products in an order that depends on B (a matrix-vector
    kernel for one instruction, a blocked matrix-matrix kernel for several) and on the CPU's kernels
    (AVX2, AVX-512, NEON, scalar), so the last bits differ between the two calls. For unit vectors,
    any summation order is within gamma_D = D*u / (1 - D*u) of the exact dot product (u = 2**-24;
    Higham, *Accuracy and Stability of Numerical Algorithms*, 2nd ed., eq. 3.5, with
    sum |x_i y_i| <= 1), so two orders differ by at most 2 * gamma_D per cosine; a fused score adds
    up to 1 + description_weight + template_weight of them. The probabilities are a softmax of
    score / T: to first order dp_i = p_i (dz_i - sum_j p_j dz_j), so |dp_i| <= 2 p_i (1 - p_i) max|dz|
    <= max|dz| / 2 with max|dz| = score tolerance / T; we allow twice that for the second-order terms.

    LM stages score one instruction at a time with the same tensor shapes in both calls (batches run
    over experts, never over instructions), so they add nothing: the same kernels on the same shapes
    give the same bits. (A cascade's product p_emb * p_lm ** lambda, renormalised, moves each
    probability by at most what p_emb's error moves it.)
    """
    stage = router if isinstance(router, EmbeddingRouter) else getattr(router, "embedding", None)
    if stage is None:
        return 0.0, 0.0
    d = stage.encoder.dim
    u = 2.0 ** -24
    gamma = d * u / (1 - d * u)
    score = 2 * gamma * (1 + stage.description_weight + stage.template_weight)
    return score, score / stage.temperature


def _same(a: RouteDecision, b: RouteDecision, tol: tuple[float, float] = (0.0, 0.0)) -> None:
    score_tol, prob_tol = tol
    assert (a.expert_id, a.predicted_id, a.abstained, a.flags) == (b.expert_id, b.predicted_id, b.abstained, b.flags)
    assert list(a.probabilities) == list(b.probabilities)
    assert list(a.scores) == list(b.scores)
    assert list(a.scores.values()) == pytest.approx(list(b.scores.values()), abs=score_tol, rel=0)
    assert list(a.probabilities.values()) == pytest.approx(list(b.probabilities.values()), abs=prob_tol, rel=0)
    assert a.confidence == pytest.approx(b.confidence, abs=prob_tol, rel=0)


@pytest.fixture(scope="module")
def pool():
    return tiny_pool()


@pytest.mark.parametrize("name", router_names())
def test_route_returns_a_ranked_distribution_over_the_pool(pool, name):
    router = make_test_router(name, pool)
    assert isinstance(router, Router) and router.pool is pool
    assert router.name.split("/")[0] == name
    for text in INSTRUCTIONS:
        d = router.route(text)
        assert isinstance(d, RouteDecision)
        assert d.expert_id in pool and d.predicted_id in pool
        assert d.instruction == text and d.router == router.name
        assert set(d.probabilities) == set(pool.ids) == set(d.scores)
        probs = list(d.probabilities.values())
        assert sum(probs) == pytest.approx(1.0, abs=1e-6)
        assert all(0.0 <= p <= 1.0 + 1e-12 for p in probs)
        assert probs == sorted(probs, reverse=True), "best first"
        assert next(iter(d.probabilities)) == d.predicted_id
        assert d.confidence == pytest.approx(probs[0])
        # latency is recorded (a value, never a timing assertion)
        assert isinstance(d.latency_ms, float) and math.isfinite(d.latency_ms) and d.latency_ms >= 0.0


@pytest.mark.parametrize("name", router_names())
def test_route_batch_equals_route_one_by_one(pool, name):
    router = make_test_router(name, pool)
    batch = router.route_batch(INSTRUCTIONS)
    assert len(batch) == len(INSTRUCTIONS)
    tol = _tolerances(router)
    for text, d in zip(INSTRUCTIONS, batch, strict=True):
        _same(d, router.route(text), tol)
    excl = ["open-drawer", None, "close-drawer", "bowl-plate", "bowl-plate"]
    for text, task, d in zip(INSTRUCTIONS, excl, router.route_batch(INSTRUCTIONS, excl), strict=True):
        _same(d, router.route(text, exclude_task=task), tol)
    assert router.route_batch([]) == []


@pytest.mark.parametrize("name", router_names())
@pytest.mark.parametrize("bad", ["", "   ", "\n\t", None, 3, ["open the drawer"]])
def test_empty_blank_and_non_string_instructions_are_refused(pool, name, bad):
    router = make_test_router(name, pool)
    with pytest.raises(InputError):
        router.route(bad)
    with pytest.raises(InputError):
        router.route_batch(["open the drawer", bad])


@pytest.mark.parametrize("name", router_names())
def test_exclude_tasks_must_match_the_instructions(pool, name):
    router = make_test_router(name, pool)
    with pytest.raises(InputError, match="exclude_tasks"):
        router.route_batch(["open the drawer", "put the bowl on the plate"], ["open-drawer"])


@pytest.mark.parametrize("name", router_names())
def test_exclude_task_routes_as_if_the_task_had_no_examples(pool, name):
    """Leave-one-out: excluding a task gives the decision of a pool without that task's examples."""
    for config in _configs(name):
        router = make_test_router(name, pool, **config)
        for task, text in [("open-drawer", "open the top drawer"), ("bowl-plate", "put the black bowl on the plate")]:
            experts = [e.model_copy(update={"examples": [x for x in e.examples if x.task != task]}) for e in pool]
            without = make_test_router(name, pool.with_experts(experts, name="tiny"), **config)
            # the two routers' text matrices differ in size: another product shape, other last bits
            _same(router.route(text, exclude_task=task), without.route(text), _tolerances(router))


@pytest.mark.parametrize("name", router_names())
def test_threshold_one_abstains_to_the_pools_fallback(pool, name):
    router = make_test_router(name, pool, threshold=1.0)
    d = router.route(VAGUE)
    assert d.confidence < 1.0
    assert d.abstained and d.expert_id == pool.fallback == "generalist"
    assert "abstained" in d.flags and "fallback" in d.flags
    assert d.predicted_id in pool and next(iter(d.probabilities)) == d.predicted_id
    # without a fallback the router's own pick stands, flagged
    d2 = make_test_router(name, tiny_pool(fallback=None), threshold=1.0).route(VAGUE)
    assert d2.abstained and d2.expert_id == d2.predicted_id and "fallback" not in d2.flags
    # the default threshold (the pool's, 0.0) never abstains
    assert not make_test_router(name, pool).route(VAGUE).abstained


@pytest.mark.parametrize("name", router_names())
def test_threshold_outside_unit_interval_is_refused(pool, name):
    with pytest.raises(InputError, match="threshold"):
        make_test_router(name, pool, threshold=1.5)


def test_manifest_options_apply_only_to_the_routing_default_they_were_tuned_for(tmp_path):
    from moira.routers import make_router
    from moira.testing import hashing_encoder, tiny_pool

    pool = tiny_pool(routing={"router": "embedding", "descriptions": "all", "options": {"temperature": 0.2}})
    enc = hashing_encoder(64)
    assert make_router(None, pool, encoder=enc, cache=False).temperature == 0.2
    assert make_router("embedding", pool, encoder=enc, cache=False).temperature == 0.2
    other = make_router("embedding", pool, descriptions="examples", encoder=enc, cache=False)
    assert other.descriptions == "examples" and other.temperature == 0.05  # the router's own default
