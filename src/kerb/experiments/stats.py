"""Statistics over seeds for honest comparisons: bootstrap confidence intervals of a mean and
of a difference of means, and Welch's t-test (scipy.stats), all seeded.

With 5 seeds a percentile bootstrap interval is wide and slightly too narrow; it is reported
beside the raw per-seed values, never instead of them.
"""

from __future__ import annotations

from collections.abc import Sequence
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
    means ``a - b`` with its two-sample bootstrap interval, and Welch's t-test p-value."""
    x, y = _values(a, "compare a"), _values(b, "compare b")
    diff = float(x.mean() - y.mean())
    if np.all(x == x[0]) and np.all(y == y[0]):
        low = high = diff
        p_value = 0.0 if diff != 0 else 1.0
    else:
        res = stats.bootstrap(
            (x, y), lambda u, v: np.mean(u) - np.mean(v), confidence_level=confidence,
            n_resamples=RESAMPLES, method="percentile", rng=np.random.default_rng(seed),
        )  # fmt: skip
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
        p_value = float(stats.ttest_ind(x, y, equal_var=False).pvalue)
    return {
        "a": mean_ci(x, confidence, seed),
        "b": mean_ci(y, confidence, seed),
        "difference": diff,
        "difference_ci_low": low,
        "difference_ci_high": high,
        "welch_p_value": p_value,
        "a_better_clearly": bool(low > 0),
    }
