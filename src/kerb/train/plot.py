"""Learning curves of runs from their ``metrics.jsonl`` (matplotlib's Agg renderer, no pyplot).

Runs whose ``config.yaml`` agree on everything but the seed (and the step budget) form one group
and are drawn as their mean with a +-1 standard deviation band; a group of one run is drawn as
its rolling mean with a +-1 rolling standard deviation band over the raw values.
"""

from __future__ import annotations

import textwrap
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from kerb.errors import ConfigError
from kerb.fileio import atomic_path
from kerb.train.config import CONFIG_FILE
from kerb.train.logger import read_metrics

GRID_POINTS = 200


LABEL_CHARS = 70
"""Legend labels (the config differences of a run) are shortened to this many characters."""


def _flat(values: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in values.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def _changed(train: dict[str, Any], agent: dict[str, Any]) -> dict[str, Any]:
    """The agent fields a run's config.yaml holds with other values than its class's defaults
    (the run's seed and the env's observation layout left out: every run has its own)."""
    from kerb.agents.registry import ALGOS
    from kerb.typed_config import defaults_of

    entry = ALGOS.get(str(train.get("algo")))
    if entry is None:
        return {}
    defaults = _flat(defaults_of(entry[0]))
    return {
        k: v
        for k, v in _flat(agent).items()
        if k not in ("seed", "obs_keys") and defaults.get(k, object()) != v
    }


def _run_identity(run_dir: Path) -> tuple[str, str]:
    """(group key, label) of a run from its config.yaml (the directory name without one)."""
    path = run_dir / CONFIG_FILE
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError):
        return str(run_dir.resolve()), run_dir.name
    if not isinstance(doc, dict):
        return str(run_dir.resolve()), run_dir.name
    train = dict(doc.get("train") or {})
    agent = dict(doc.get("agent") or {})
    overrides = dict(doc.get("agent_overrides") or {})
    for d in (train, agent):
        d.pop("seed", None)
    train.pop("steps", None)
    key = yaml.safe_dump({"train": train, "agent": agent}, sort_keys=True)
    env = str(train.get("env_id", "")).removeprefix("kerb/")
    extras = [f"{k}={v}" for k, v in sorted((overrides or _changed(train, agent)).items())]
    extras += [f"env.{k}={v}" for k, v in sorted((train.get("env_kwargs") or {}).items())]
    label = " ".join([str(train.get("algo", run_dir.name)), env, *extras]).strip()
    return key, label


def _series(run_dir: Path, metric: str, x: str) -> tuple[np.ndarray, np.ndarray]:
    rows = read_metrics(run_dir)
    pts = [(r[x], r[metric]) for r in rows if r.get(metric) is not None and x in r]
    if not pts:
        return np.zeros(0), np.zeros(0)
    arr = np.asarray(pts, dtype=np.float64)
    return arr[:, 0], arr[:, 1]


def _rolling(y: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Trailing rolling mean and standard deviation (shorter windows at the start)."""
    c1 = np.concatenate([[0.0], np.cumsum(y)])
    c2 = np.concatenate([[0.0], np.cumsum(y * y)])
    idx = np.arange(1, y.size + 1)
    lo = np.maximum(idx - window, 0)
    count = idx - lo
    mean = (c1[idx] - c1[lo]) / count
    var = np.maximum((c2[idx] - c2[lo]) / count - mean**2, 0.0)
    return mean, np.sqrt(var)


def plot_curves(
    run_dirs: Sequence[str | Path],
    out_png: str | Path,
    metric: str = "charts/episode_return",
    x: str = "step",
    *,
    window: int | None = None,
    title: str | None = None,
    labels: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Draw ``metric`` against ``x`` (``step`` or ``wall_time_s``) for each run (grouped as in
    the module docstring) into ``out_png``, written atomically; a summary of what was drawn.

    ``window`` is the rolling-mean length in logged points (default: a twentieth of the run).
    ``labels`` names each run (one per run directory) instead of its config differences.
    """
    if labels is not None and len(labels) != len(run_dirs):
        raise ConfigError(f"labels: {len(labels)} given for {len(run_dirs)} run directories")
    if x not in ("step", "wall_time_s"):
        raise ValueError(f"x must be 'step' or 'wall_time_s', got {x!r}")
    if not run_dirs:
        raise ValueError("plot_curves needs at least one run directory")
    groups: dict[str, dict[str, Any]] = {}
    runs = []
    for i, rd in enumerate(map(Path, run_dirs)):
        xs, ys = _series(rd, metric, x)
        key, label = _run_identity(rd)
        label = labels[i] if labels is not None else label
        runs.append({"run_dir": str(rd), "label": label, "points": int(xs.size)})
        if xs.size:
            groups.setdefault(key, {"label": label, "curves": []})["curves"].append((xs, ys))
    if not groups:
        raise ValueError(f"no run has logged {metric!r} (runs: {', '.join(map(str, run_dirs))})")

    fig = Figure(figsize=(8.0, 4.8), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    colours = [f"C{i}" for i in range(10)]
    summary_groups = []
    for i, group in enumerate(groups.values()):
        colour = colours[i % len(colours)]
        curves = group["curves"]
        smoothed = []
        for xs, ys in curves:
            w = window or max(1, xs.size // 20)
            mean, std = _rolling(ys, w)
            smoothed.append((xs, mean, std))
        n = len(curves)
        label = textwrap.shorten(group["label"], LABEL_CHARS, placeholder=" ...")
        label = f"{label} ({n} run{'s' if n > 1 else ''})"
        if n == 1:
            xs, mean, std = smoothed[0]
            ax.plot(xs, mean, color=colour, lw=1.6, label=label)
            ax.fill_between(xs, mean - std, mean + std, color=colour, alpha=0.2, lw=0)
        else:
            lo = max(s[0][0] for s in smoothed)
            hi = min(s[0][-1] for s in smoothed)
            if hi <= lo:
                lo = min(s[0][0] for s in smoothed)
                hi = max(s[0][-1] for s in smoothed)
            grid = np.linspace(lo, hi, GRID_POINTS)
            stack = np.stack(
                [
                    np.where((grid >= xs[0]) & (grid <= xs[-1]), np.interp(grid, xs, m), np.nan)
                    for xs, m, _ in smoothed
                ]
            )
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(stack, axis=0)
                std = np.nanstd(stack, axis=0)
            ax.plot(grid, mean, color=colour, lw=1.6, label=label)
            ax.fill_between(grid, mean - std, mean + std, color=colour, alpha=0.2, lw=0)
        summary_groups.append({"label": group["label"], "runs": n})
    ax.set_xlabel("env steps" if x == "step" else "wall time [s]")
    ax.set_ylabel(metric)
    ax.set_title(title or metric)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png")
    return {"out": str(out_png), "metric": metric, "x": x, "runs": runs, "groups": summary_groups}
