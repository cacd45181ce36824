"""Statistics over seeds for honest comparisons: bootstrap confidence intervals of a mean and
of a difference of means, and Welch's t-test (scipy.stats), all seeded. Over several runs and
tasks: the interquartile mean (IQM), stratified bootstrap intervals, per-arm aggregates and the
probability of improvement of Agarwal et al. 2021 (rliable's estimators).

With 5 seeds a percentile bootstrap interval is wide and slightly too narrow; it is reported
beside the raw per-seed values, never instead of them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from scipy import stats

CONFIDENCE = 0.95
RESAMPLES = 10_000


def _values(x: Sequence[float], name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64).reshape(-1)
    if arr.size < 2:
        raise ValueError(f"{name}: need at least 2 values (seeds), got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: values must be finite, got {arr.tolist()}")
    return arr


def mean_ci(x: Sequence[float], confidence: float = CONFIDENCE, seed: int = 0) -> dict[str, Any]:
    """Mean of ``x`` and its percentile-bootstrap confidence interval."""
    arr = _values(x, "mean_ci")
    if np.all(arr == arr[0]):
        low = high = float(arr[0])
    else:
        res = stats.bootstrap(
            (arr,), np.mean, confidence_level=confidence, n_resamples=RESAMPLES,
            method="percentile", rng=np.random.default_rng(seed),
        )  # fmt: skip
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return {"mean": float(arr.mean()), "ci_low": low, "ci_high": high, "n": int(arr.size),
            "confidence": confidence, "values": arr.tolist()}  # fmt: skip


def compare(
    a: Sequence[float], b: Sequence[float], confidence: float = CONFIDENCE, seed: int = 0
) -> dict[str, Any]:
    """``a`` against ``b`` (independent seeds): each mean with its interval, the difference of
    means ``a - b`` with its two-sample bootstrap interval, and Welch's t-test p-value.

    Where both arms are constant (zero variance) Welch's t statistic is undefined (0 / 0, or
    d / 0): ``welch_p_value`` is None ("n/a" in a report), not 0 or 1, and the interval of the
    difference collapses to the difference. So is it where scipy gives no finite p-value."""
    x, y = _values(a, "compare a"), _values(b, "compare b")
    diff = float(x.mean() - y.mean())
    p_value: float | None
    if np.all(x == x[0]) and np.all(y == y[0]):
        low = high = diff
        p_value = None
    else:
        res = stats.bootstrap(
            (x, y), lambda u, v: np.mean(u) - np.mean(v), confidence_level=confidence,
            n_resamples=RESAMPLES, method="percentile", rng=np.random.default_rng(seed),
        )  # fmt: skip
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
        p_value = float(stats.ttest_ind(x, y, equal_var=False).pvalue)
        if not np.isfinite(p_value):
            p_value = None
    return {
        "a": mean_ci(x, confidence, seed),
        "b": mean_ci(y, confidence, seed),
        "difference": diff,
        "difference_ci_low": low,
        "difference_ci_high": high,
        "welch_p_value": p_value,
        "a_better_clearly": bool(low > 0),
    }


# --- Aggregates over runs and tasks (Agarwal et al. 2021, "Deep RL at the edge of the statistical
# precipice"; the same estimators as the ``rliable`` package, reimplemented because it does not
# import here). A score matrix has shape (runs, tasks); a 1-D vector is one task.

_CHUNK_ELEMENTS = 4_000_000  # resampled values held at once (float64: 32 MB)


def _matrix(scores: Any, name: str, min_runs: int = 2) -> np.ndarray:
    try:
        arr = np.asarray(scores, dtype=np.float64)
    except ValueError as err:  # ragged nested lists
        msg = f"{name}: scores must be a rectangular (runs, tasks) array: {err}"
        raise ValueError(msg) from err
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ValueError(
            f"{name}: scores must be a (runs, tasks) matrix or a 1-D vector of runs, "
            f"got shape {arr.shape}"
        )
    if arr.shape[0] < min_runs:
        raise ValueError(f"{name}: need at least {min_runs} runs (rows), got {arr.shape[0]}")
    if arr.shape[1] < 1:
        raise ValueError(f"{name}: need at least 1 task (column), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise ValueError(f"{name}: values must be finite, got {bad} NaN/inf of {arr.size}")
    return arr


def iqm(scores: Any) -> float:
    """Interquartile mean of all values of a (runs, tasks) score matrix (or a 1-D vector):
    ``scipy.stats.trim_mean(flat, 0.25)``, as ``rliable.metrics.aggregate_iqm``. It drops
    ``int(0.25 * n)`` values from each end, so below 4 values it is the plain mean and at 4 it
    is the mean of the middle two."""
    return float(stats.trim_mean(_matrix(scores, "iqm", min_runs=1).reshape(-1), 0.25))


def mean(scores: Any) -> float:
    """Mean of all values of a (runs, tasks) score matrix (or a 1-D vector), as
    ``rliable.metrics.aggregate_mean`` when every task has the same number of runs."""
    return float(_matrix(scores, "mean", min_runs=1).mean())


# Vectorised forms over a batch of resampled matrices (batch, runs, tasks) -> (batch,).
_BATCHED: dict[Callable[[Any], float], Callable[[np.ndarray], np.ndarray]] = {
    iqm: lambda b: stats.trim_mean(b.reshape(b.shape[0], -1), 0.25, axis=1),
    mean: lambda b: b.mean(axis=(1, 2)),
}


def stratified_bootstrap_ci(
    scores: Any,
    statistic: Callable[[Any], float] = iqm,
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    seed: int = 0,
    *,
    paired_tasks: bool = False,
) -> dict[str, Any]:
    """``statistic`` of a (runs, tasks) score matrix and its percentile-bootstrap confidence
    interval, resampling runs with replacement independently within each task (stratified over
    tasks, as rliable's ``StratifiedBootstrap``): every resample keeps each task's column
    drawn from that task's own runs. That assumes the runs of different tasks are independent
    (a separate training per task). With ``paired_tasks`` a run's row is one policy scored on
    every task, so whole rows are redrawn instead: resampling the columns apart would treat
    correlated scores as independent and give too narrow an interval. ``statistic`` maps a
    (runs, tasks) matrix to a float; :func:`iqm` and :func:`mean` are vectorised, any other
    callable is applied per resample.
    Where every column is constant each resample equals the original and the interval collapses
    to the value."""
    arr = _matrix(scores, "stratified_bootstrap_ci")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"stratified_bootstrap_ci: confidence must be in (0, 1), got {confidence}")
    if int(resamples) != resamples or resamples < 1:
        raise ValueError(f"stratified_bootstrap_ci: resamples must be >= 1, got {resamples}")
    resamples = int(resamples)
    runs, tasks = arr.shape
    value = float(statistic(arr))
    if np.all(arr == arr[0]):
        low = high = value
    else:
        rng = np.random.default_rng(seed)
        batched = _BATCHED.get(statistic)
        cols = np.arange(tasks)
        chunk = max(1, _CHUNK_ELEMENTS // arr.size)
        dist = np.empty(resamples, dtype=np.float64)
        for start in range(0, resamples, chunk):
            n = min(chunk, resamples - start)
            if paired_tasks:
                batch = arr[rng.integers(0, runs, size=(n, runs))]  # (n, runs, tasks)
            else:
                batch = arr[rng.integers(0, runs, size=(n, runs, tasks)), cols]
            if batched is not None:
                dist[start : start + n] = batched(batch)
            else:
                dist[start : start + n] = [float(statistic(m)) for m in batch]
        alpha = (1.0 - confidence) / 2.0
        low, high = (float(q) for q in np.quantile(dist, [alpha, 1.0 - alpha]))
    return {
        "value": value,
        "ci_low": low,
        "ci_high": high,
        "n_runs": int(runs),
        "n_tasks": int(tasks),
        "confidence": confidence,
        "statistic": getattr(statistic, "__name__", repr(statistic)),
        "resampled": "runs" if paired_tasks else "runs within each task",
    }


def aggregate(
    scores_by_arm: Mapping[str, Any],
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    seed: int = 0,
    *,
    paired_tasks: bool = False,
) -> dict[str, dict[str, Any]]:
    """Per arm (method / configuration) of (runs, tasks) score matrices: the IQM and the mean,
    each with its bootstrap interval (:func:`stratified_bootstrap_ci`, ``paired_tasks`` as
    there, same seed for every arm), ``per_run`` (each run's mean over tasks) and ``scores``
    (the matrix as lists): a row of a report table, raw values beside the intervals."""
    if not scores_by_arm:
        raise ValueError("aggregate: scores_by_arm is empty")
    out: dict[str, dict[str, Any]] = {}
    for arm, scores in scores_by_arm.items():
        arr = _matrix(scores, f"aggregate[{arm!r}]")
        out[arm] = {
            "iqm": stratified_bootstrap_ci(
                arr, iqm, confidence, resamples, seed, paired_tasks=paired_tasks
            ),
            "mean": stratified_bootstrap_ci(
                arr, mean, confidence, resamples, seed, paired_tasks=paired_tasks
            ),
            "per_run": arr.mean(axis=1).tolist(),
            "scores": arr.tolist(),
        }
    return out


def probability_of_improvement(x: Any, y: Any) -> float:
    """P(X > Y) of Agarwal et al. 2021: for each task the probability that a run of ``x`` beats
    a run of ``y`` (ties count half; the Mann-Whitney U statistic over ``n_x * n_y``), averaged
    over tasks. ``x`` (runs_x, tasks) and ``y`` (runs_y, tasks) share their tasks; a point
    estimate, without an interval."""
    a = _matrix(x, "probability_of_improvement x", min_runs=1)
    b = _matrix(y, "probability_of_improvement y", min_runs=1)
    if a.shape[1] != b.shape[1]:
        raise ValueError(
            f"probability_of_improvement: x and y must have the same tasks (columns), "
            f"got {a.shape[1]} and {b.shape[1]}"
        )
    gt = (a[:, None, :] > b[None, :, :]).mean(axis=(0, 1))
    eq = (a[:, None, :] == b[None, :, :]).mean(axis=(0, 1))
    return float(np.mean(gt + 0.5 * eq))
