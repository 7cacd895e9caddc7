"""Wilson intervals, Fisher's exact test and Welch's t-test helpers."""

import pytest

from moira.benchmarks.stats import fisher_exact_p, welch_t_p, wilson_interval
from moira.errors import InputError


def test_wilson_known_value_and_edges():
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert wilson_interval(0, 10)[0] == 0.0
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(InputError):
        wilson_interval(3, 2)


def test_fisher_detects_a_large_difference_and_not_a_null_one():
    assert fisher_exact_p(45, 50, 20, 50) < 0.001
    assert fisher_exact_p(25, 50, 25, 50) == pytest.approx(1.0)
    assert fisher_exact_p(0, 0, 3, 5) == 1.0


def test_welch():
    assert welch_t_p([0.1, 0.11, 0.09, 0.1], [0.5, 0.52, 0.49, 0.51]) < 1e-4
    assert welch_t_p([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) == pytest.approx(1.0)
    assert welch_t_p([1.0], [2.0, 3.0]) == 1.0
