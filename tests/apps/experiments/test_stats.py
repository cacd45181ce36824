"""Bootstrap intervals and the comparison of two sets of seeds."""

from __future__ import annotations

import numpy as np
import pytest

from kerb.apps.experiments.stats import compare, mean_ci


def test_mean_ci_brackets_the_mean_and_shrinks_with_more_seeds() -> None:
    rng = np.random.default_rng(0)
    few = mean_ci(rng.normal(10.0, 2.0, 5))
    many = mean_ci(rng.normal(10.0, 2.0, 200))
    for r in (few, many):
        assert r["ci_low"] < r["mean"] < r["ci_high"]
    assert many["ci_high"] - many["ci_low"] < few["ci_high"] - few["ci_low"]
    # 200 draws of N(10, 2): the 95% interval of the mean is about +-0.28 around it.
    assert many["ci_low"] < 10.0 < many["ci_high"]
    assert many["ci_high"] - many["ci_low"] == pytest.approx(2 * 1.96 * 2 / np.sqrt(200), rel=0.2)


def test_same_seed_same_interval_and_constant_values() -> None:
    x = [1.0, 3.0, 2.0, 5.0, 4.0]
    assert mean_ci(x, seed=3) == mean_ci(x, seed=3)
    const = mean_ci([3.0, 3.0, 3.0])
    assert const["ci_low"] == const["ci_high"] == const["mean"] == 3.0


def test_compare_separated_and_overlapping_groups() -> None:
    clear = compare([3.0, 3.1, 2.9, 3.0, 3.2], [0.0, 0.5, 0.2, 0.1, 0.4])
    assert clear["a_better_clearly"] and clear["difference_ci_low"] > 0
    assert clear["difference"] == pytest.approx(3.04 - 0.24)
    assert clear["welch_p_value"] < 1e-4
    mixed = compare([1.0, 2.0, 3.0, 0.0, 2.5], [1.5, 2.2, 0.5, 3.0, 1.0])
    assert not mixed["a_better_clearly"] and mixed["welch_p_value"] > 0.3


@pytest.mark.parametrize("b", [[2.0, 2.0, 2.0], [5.0, 5.0, 5.0]])
def test_welch_p_is_undefined_when_both_arms_are_constant(b: list[float]) -> None:
    same = compare([2.0, 2.0, 2.0], b)
    assert same["welch_p_value"] is None
    assert same["difference"] == same["difference_ci_low"] == same["difference_ci_high"]
    assert same["a_better_clearly"] is False
    # One constant arm is enough for Welch's test (the other carries the variance).
    one = compare([2.0, 2.0, 2.0], [1.0, 2.0, 3.0])
    assert one["welch_p_value"] == pytest.approx(1.0)
    # t = 3 / sqrt(1 / 3) with Welch's 2 degrees of freedom: p = 1 - t / sqrt(t^2 + 2).
    lower = compare([5.0, 5.0, 5.0], [1.0, 2.0, 3.0])
    t = 3.0 / np.sqrt(1.0 / 3.0)
    assert lower["welch_p_value"] == pytest.approx(1.0 - t / np.sqrt(t * t + 2.0), rel=1e-9)


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match="at least 2"):
        mean_ci([1.0])
    with pytest.raises(ValueError, match="finite"):
        compare([1.0, float("nan")], [1.0, 2.0])
