"""IQM, stratified bootstrap intervals, per-arm aggregates and the probability of improvement
(Agarwal et al. 2021, the estimators of rliable)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from kerb.apps.experiments.stats import (
    aggregate,
    iqm,
    mean,
    probability_of_improvement,
    stratified_bootstrap_ci,
)


def test_iqm_is_the_trimmed_mean_of_all_values() -> None:
    assert iqm(np.arange(1.0, 9.0)) == 4.5  # middle half 3, 4, 5, 6
    assert iqm(np.arange(8.0, 0.0, -1.0).reshape(4, 2)) == 4.5  # order and shape do not matter
    m = np.random.default_rng(0).normal(size=(7, 5))
    assert iqm(m) == pytest.approx(stats.trim_mean(m.reshape(-1), 0.25))
    # n = 4 cuts int(0.25 * 4) = 1 from each end: the mean of the middle two, not the mean.
    assert iqm([1.0, 2.0, 3.0, 10.0]) == 2.5
    # n < 4 cuts nothing: the plain mean.
    assert iqm([1.0, 2.0, 9.0]) == pytest.approx(4.0)
    assert mean(m) == pytest.approx(m.mean())


def test_stratified_resampling_keeps_each_task_column() -> None:
    # Column 0 all 0, column 1 all 1: every stratified resample is the original matrix, so the
    # interval of the mean is exactly 0.5 (a pooled bootstrap would mix the columns).
    m = np.column_stack([np.zeros(6), np.ones(6)])
    r = stratified_bootstrap_ci(m, statistic=mean, resamples=500)
    assert r["value"] == r["ci_low"] == r["ci_high"] == 0.5
    assert (r["n_runs"], r["n_tasks"], r["statistic"]) == (6, 2, "mean")
    # The same collapse through the generic (per-resample) path of another callable.
    g = stratified_bootstrap_ci(m, statistic=lambda s: float(np.median(s)), resamples=50)
    assert g["ci_low"] == g["ci_high"] == g["value"] == 0.5


def test_constant_scores_collapse_and_same_seed_same_interval() -> None:
    c = stratified_bootstrap_ci(np.full((5, 3), 2.5))
    assert c["value"] == c["ci_low"] == c["ci_high"] == 2.5
    m = np.random.default_rng(1).normal(size=(5, 4))
    a = stratified_bootstrap_ci(m, seed=7, resamples=2000)
    assert a == stratified_bootstrap_ci(m, seed=7, resamples=2000)
    assert a != stratified_bootstrap_ci(m, seed=8, resamples=2000)
    assert a["ci_low"] < a["value"] < a["ci_high"] and a["statistic"] == "iqm"


def test_generic_statistic_matches_the_vectorised_one() -> None:
    m = np.random.default_rng(2).normal(size=(6, 3))
    fast = stratified_bootstrap_ci(m, statistic=mean, resamples=300, seed=4)
    slow = stratified_bootstrap_ci(m, statistic=lambda s: float(np.mean(s)), resamples=300, seed=4)
    assert slow["ci_low"] == pytest.approx(fast["ci_low"])
    assert slow["ci_high"] == pytest.approx(fast["ci_high"])


def test_interval_of_the_mean_covers_about_95_percent() -> None:
    rng = np.random.default_rng(3)
    hits = 0
    for i in range(200):
        x = rng.normal(1.0, 2.0, size=(30, 1))
        r = stratified_bootstrap_ci(x, statistic=mean, resamples=400, seed=i)
        hits += r["ci_low"] <= 1.0 <= r["ci_high"]
    # Binomial(200, ~0.94): the percentile interval runs slightly narrow at n = 30.
    assert 0.86 <= hits / 200 <= 0.99


def test_aggregate_per_arm() -> None:
    rng = np.random.default_rng(5)
    arms = {"a": rng.normal(1.0, 0.1, size=(5, 3)), "b": rng.normal(0.0, 0.1, size=5)}
    out = aggregate(arms, resamples=500)
    assert set(out) == {"a", "b"}
    for name, r in out.items():
        assert set(r) == {"iqm", "mean", "per_run", "scores"}
        assert r["iqm"]["statistic"] == "iqm" and r["mean"]["statistic"] == "mean"
        assert r["mean"]["value"] == pytest.approx(np.mean(arms[name]))
        assert len(r["per_run"]) == 5
    assert out["b"]["iqm"]["n_tasks"] == 1 and out["a"]["iqm"]["n_tasks"] == 3
    assert out["a"]["per_run"] == pytest.approx(arms["a"].mean(axis=1).tolist())
    assert out["a"]["mean"]["ci_low"] > out["b"]["mean"]["ci_high"]


def test_probability_of_improvement() -> None:
    x = np.array([[3.0, 1.0], [4.0, 1.0]])
    y = np.array([[1.0, 1.0], [2.0, 1.0], [0.0, 1.0]])
    # Task 0: x always beats y (1.0); task 1: all ties (0.5).
    assert probability_of_improvement(x, y) == pytest.approx(0.75)
    assert probability_of_improvement(y, x) == pytest.approx(0.25)
    # The Mann-Whitney U statistic of each task over n_x * n_y, averaged over tasks.
    rng = np.random.default_rng(6)
    a, b = rng.integers(0, 4, size=(5, 3)).astype(float), rng.integers(0, 4, size=(4, 3))
    u = [stats.mannwhitneyu(a[:, t], b[:, t]).statistic / 20 for t in range(3)]
    assert probability_of_improvement(a, b) == pytest.approx(np.mean(u))
    with pytest.raises(ValueError, match="same tasks"):
        probability_of_improvement(x, y[:, :1])


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match="finite"):
        stratified_bootstrap_ci([[1.0, 2.0], [float("nan"), 1.0]])
    with pytest.raises(ValueError, match="finite"):
        iqm([1.0, float("inf")])
    with pytest.raises(ValueError, match="at least 2 runs"):
        stratified_bootstrap_ci([[1.0, 2.0, 3.0]])
    with pytest.raises(ValueError, match="shape"):
        stratified_bootstrap_ci(np.zeros((3, 2, 2)))
    with pytest.raises(ValueError, match="rectangular"):
        stratified_bootstrap_ci([[1.0, 2.0], [3.0]])
    with pytest.raises(ValueError, match="confidence"):
        stratified_bootstrap_ci(np.eye(3), confidence=95)
    with pytest.raises(ValueError, match="empty"):
        aggregate({})
    with pytest.raises(ValueError, match="'b'"):
        aggregate({"a": np.eye(3), "b": [1.0]})


def test_paired_tasks_redraw_whole_runs() -> None:
    """One policy per run scored on two tasks: duplicating a task adds no information, so the
    paired interval is the one of the single task, while the stratified one shrinks."""
    x = np.array([0.0, 3.0, 0.0, 3.0, 1.0])
    one = stratified_bootstrap_ci(x[:, None], mean)
    twice = np.stack([x, x], axis=1)
    paired = stratified_bootstrap_ci(twice, mean, paired_tasks=True)
    stratified = stratified_bootstrap_ci(twice, mean)
    assert (paired["ci_low"], paired["ci_high"]) == (one["ci_low"], one["ci_high"])
    assert stratified["ci_high"] - stratified["ci_low"] < paired["ci_high"] - paired["ci_low"]
    assert paired["resampled"] == "runs"
    agg = aggregate({"a": twice}, paired_tasks=True)["a"]
    assert agg["mean"]["ci_low"] == paired["ci_low"]
