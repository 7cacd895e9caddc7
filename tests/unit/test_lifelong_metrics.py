"""LIBERO's FWT / NBT / AUC on a success matrix computed by hand (arXiv 2306.03310, section 5.1).

Three stages, three checkpoints each. Every value below is a sum of at most four numbers with a
few decimals, so float64 reproduces the hand arithmetic within 1e-12."""

import math

import numpy as np
import pytest

from moira.benchmarks.lifelong_metrics import best_checkpoint, from_checkpoints, libero_metrics, routing_forgetting
from moira.errors import InputError

NAN = math.nan
# full[t][k][e] = c(t, k, e): success on stage k's task at checkpoint e of stage t (NaN: not evaluated).
FULL = [
    [[0.2, 0.6, 0.4], [NAN] * 3, [NAN] * 3],
    # stage 1: its own curve peaks first at e=1; task 0 is 0.3 there (0.9 at the last checkpoint)
    [[0.1, 0.3, 0.9], [0.0, 0.5, 0.5], [NAN] * 3],
    # stage 2: its curve peaks at e=0; tasks 0 and 1 are scored there
    [[0.0, 0.7, 0.7], [0.25, 0.0, 1.0], [1.0, 0.0, 0.0]],
]


def test_metrics_match_the_hand_computed_values():
    curves, after, best = from_checkpoints(FULL)
    assert best == [1, 1, 0]  # first maximum: stage 1's 0.5 is reached at e=1, not e=2
    # earlier tasks at the current stage's best checkpoint, never its last one
    assert after[1, 0] == 0.3 and after[2, 0] == 0.0 and after[2, 1] == 0.25
    m = libero_metrics(curves, after)
    # FWT_k: the curve held at its peak from e*: (0.2+0.6+0.6)/3, (0+0.5+0.5)/3, (1+1+1)/3
    fwt = [1.4 / 3, 1.0 / 3, 1.0]
    # NBT_k: mean over later stages of c(k,k) - c(t,k); the last stage contributes 0, divided by K
    nbt = [((0.6 - 0.3) + (0.6 - 0.0)) / 2, 0.5 - 0.25, 0.0]
    # AUC_k = (FWT_k + sum_{t>k} c(t,k)) / (K-k+1) in 1-based stages
    auc = [(fwt[0] + 0.3 + 0.0) / 3, (fwt[1] + 0.25) / 2, fwt[2] / 1]
    for k in range(3):
        assert m["per_stage"][k]["FWT"] == pytest.approx(fwt[k], abs=1e-12)
        assert m["per_stage"][k]["NBT"] == pytest.approx(nbt[k], abs=1e-12)
        assert m["per_stage"][k]["AUC"] == pytest.approx(auc[k], abs=1e-12)
    assert m["FWT"] == pytest.approx(0.6, abs=1e-12)
    assert m["NBT"] == pytest.approx(0.7 / 3, abs=1e-12)
    assert m["AUC"] == pytest.approx((0.7666666666666667 / 3 + 0.5833333333333333 / 2 + 1.0) / 3, abs=1e-12)  # 0.515741
    assert m["c_kk"] == [0.6, 0.5, 1.0]


def test_auc_by_hand_in_plain_numbers():
    curves, after, _ = from_checkpoints(FULL)
    m = libero_metrics(curves, after)
    # AUC_0 = (0.466667 + 0.3 + 0.0) / 3 = 0.255556; AUC_1 = (0.333333 + 0.25) / 2 = 0.291667; AUC_2 = 1
    assert m["AUC"] == pytest.approx((0.7666666666666667 / 3 + 0.5833333333333333 / 2 + 1.0) / 3, abs=1e-12)


def test_forced_checkpoints_and_per_task_rows_average_to_the_family():
    curves, after, best = from_checkpoints(FULL)
    forced = libero_metrics(curves, after, best=[2, 1, 0])
    assert forced["per_stage"][0]["FWT"] == pytest.approx(1.2 / 3, abs=1e-12) and forced["c_kk"][0] == 0.4
    # two tasks per family whose rows average to FULL: metrics are linear once e* is fixed
    rng = np.random.default_rng(0)
    full = np.asarray(FULL)
    noise = np.where(np.isnan(full), 0.0, rng.uniform(-0.05, 0.05, full.shape))
    a, b = full + noise, full - noise
    rows = [libero_metrics(*from_checkpoints(x, best=best)[:2], best=best) for x in (a, b)]
    whole = libero_metrics(curves, after, best=best)
    for key in ("FWT", "NBT", "AUC"):
        assert np.mean([r[key] for r in rows]) == pytest.approx(whole[key], abs=1e-12)


def test_refusals():
    with pytest.raises(InputError, match="not evaluated"):
        from_checkpoints([[[0.5, 0.6], [NAN, NAN]], [[0.1, NAN], [0.0, 0.2]]])  # c(1,0) at e*=1 missing
    with pytest.raises(InputError, match="must be"):
        libero_metrics([[0.1, 0.2]], [[0.0, 0.0]])
    with pytest.raises(InputError):
        best_checkpoint([])


def test_routing_forgetting_counts_only_newly_lost_instructions():
    own = {"a": True, "b": True, "c": False, "d": True}
    final = {"a": True, "b": False, "c": False, "d": False}
    r = routing_forgetting(own, final)
    assert r["lost"] == 2 and r["rate"] == 0.5 and r["missed_at_own_stage"] == 1 and r["instructions_lost"] == ["b", "d"]
    assert routing_forgetting({"c": False}, {"c": True})["lost"] == 0
