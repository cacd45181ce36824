"""The report of ``kerb reproduce paper``: every number is computed here from the units' own
``result.json`` and ``metrics.jsonl`` files, never typed in.

Per cell and metric, the score of a unit is a (seed x held-out track) matrix, aggregated as the
interquartile mean and the mean, each with a 95% stratified-bootstrap interval
(:mod:`kerb.apps.experiments.stats`) that redraws whole seeds: one seed's policy drives every track,
so its scores are not independent runs per track. The first two arms are compared head to head
on per-seed means (bootstrap interval of the difference, Welch's t-test, probability of
improvement).
"""

from __future__ import annotations

import json
import platform
import time
import warnings
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from kerb.apps.experiments.jobs import DEMONSTRATOR, RUN_DIR, JobSpec, Unit, unit_dir
from kerb.apps.experiments.paper_cells import CELLS, SPEED_LIMIT_KMH, Cell, Metric
from kerb.apps.experiments.stats import aggregate, compare, probability_of_improvement
from kerb.fileio import atomic_write_text

REPORT_MD = "report.md"
REPORT_JSON = "report.json"
FIGURES = "figures"
PACKAGES = ("torch", "numpy", "gymnasium", "scipy", "onnxruntime", "numba")


def machine() -> dict[str, Any]:
    """What ran the experiment."""
    import os

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = {"python": platform.python_version()}
    for pkg in ("kerb", *PACKAGES):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    return {
        "platform": platform.platform(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "versions": versions,
    }


def _score(result: Mapping[str, Any], track: str, metric: Metric) -> float:
    ev = result["eval"][track]
    if metric.key == "over_limit":
        return max(0.0, float(ev["max_speed_kmh"]) / SPEED_LIMIT_KMH - 1.0)
    value = ev.get(metric.key)
    return float("nan") if value is None else float(value)


def score_matrix(
    results: Mapping[Unit, Mapping[str, Any]],
    job: str,
    seeds: list[int],
    tracks: tuple[str, ...],
    metric: Metric,
) -> np.ndarray:
    """(finished seeds x tracks) scores of ``job`` under ``metric`` (NaN where undefined)."""
    rows = [
        [_score(results[(job, s)], t, metric) for t in tracks] for s in seeds if (job, s) in results
    ]
    return np.asarray(rows, dtype=np.float64).reshape(-1, len(tracks))


def first_reach(run_dir: Path, key: str, target: float) -> int | None:
    """The first logged step at which ``key`` reached ``target`` (None: never)."""
    from kerb.train.logger import read_metrics

    for row in read_metrics(run_dir):
        value = row.get(key)
        if value is not None and value >= target:
            return int(row["step"])
    return None


def _fmt(x: float | None, digits: int = 3) -> str:
    if x is None or not np.isfinite(x):
        return "n/a"
    return f"{x:.{digits}g}" if abs(x) < 1000 else f"{x:,.0f}"


def _ci(stat: Mapping[str, Any]) -> str:
    return f"{_fmt(stat['value'])} [{_fmt(stat['ci_low'])}, {_fmt(stat['ci_high'])}]"


def _metric_section(
    cell: Cell,
    metric: Metric,
    jobs: Mapping[str, JobSpec],
    results: Mapping[Unit, Mapping[str, Any]],
    seeds: list[int],
    tracks: tuple[str, ...],
) -> tuple[list[str], dict[str, Any]]:
    lines = [f"**{metric.label}** ({'higher' if metric.higher_is_better else 'lower'} is better)"]
    lines += ["", "| arm | seeds | IQM [95% CI] | mean [95% CI] | per seed (mean over tracks) |"]
    lines += ["|---|---|---|---|---|"]
    data: dict[str, Any] = {}
    matrices = {}
    dropped: list[str] = []
    for arm in cell.arms:
        m = score_matrix(results, arm, seeds, tracks, metric)
        keep = np.all(np.isfinite(m), axis=1) if m.size else np.zeros(0, dtype=bool)
        finished = [s for s in seeds if (arm, s) in results]
        if not keep.all():
            lost = [str(s) for s, k in zip(finished, keep, strict=True) if not k]
            dropped.append(f"{jobs[arm].title}: seed {', '.join(lost)}")
        finite = m[keep] if m.size else m
        matrices[arm] = finite
        if len(finite) >= 2:
            agg = aggregate({arm: finite}, paired_tasks=True)[arm]
            data[arm] = agg
            per_seed = ", ".join(_fmt(v) for v in agg["per_run"])
            lines.append(
                f"| {jobs[arm].title} | {len(finite)} | {_ci(agg['iqm'])} | {_ci(agg['mean'])} "
                f"| {per_seed} |"
            )
        else:
            values = ", ".join(_fmt(v) for v in finite.mean(axis=1)) if len(finite) else ""
            lines.append(f"| {jobs[arm].title} | {len(finite)} | n/a | n/a | {values} |")
    if dropped:
        data["dropped_seeds"] = dropped
        lines += ["", "Failed drives, left out of the statistics: a drive that stood still "
                  "(no distance driven) has no rate and counts as a failure, not as 0: "
                  + "; ".join(dropped) + "."]  # fmt: skip
    if len(cell.arms) >= 2:
        a, b = cell.arms[:2]
        x, y = matrices[a], matrices[b]
        if len(x) >= 2 and len(y) >= 2:
            with warnings.catch_warnings():
                # scipy warns on (nearly) identical seeds; the table shows the values anyway.
                warnings.simplefilter("ignore", RuntimeWarning)
                cmp = compare(x.mean(axis=1), y.mean(axis=1))
            sign = 1.0 if metric.higher_is_better else -1.0
            poi = probability_of_improvement(sign * x, sign * y)
            # compare() reads "better" as higher; for a lower-is-better metric a is clearly
            # better when the whole interval of a - b is below 0.
            clearly = (
                cmp["a_better_clearly"]
                if metric.higher_is_better
                else (cmp["difference_ci_high"] < 0)
            )
            data["comparison"] = {**cmp, "a_better_clearly": bool(clearly), "arms": [a, b],
                                  "probability_of_improvement": poi}  # fmt: skip
            # Welch's test is undefined without variance: "n/a", never a p of 0 or 1.
            p_text = _fmt(cmp["welch_p_value"], 2)
            if (
                cmp["welch_p_value"] is None
                and np.ptp(x.mean(axis=1)) == np.ptp(y.mean(axis=1)) == 0
            ):
                p_text += " (every seed alike in both arms)"
            lines += [
                "",
                f"{jobs[a].title} - {jobs[b].title}: {_fmt(cmp['difference'])} "
                f"[{_fmt(cmp['difference_ci_low'])}, {_fmt(cmp['difference_ci_high'])}] "
                f"(95% bootstrap CI of the difference of seed means), Welch p = "
                f"{p_text}; P({jobs[a].title} better) = {_fmt(poi, 2)}.",
            ]
    return lines, data


def _profile_section(
    cell: Cell, jobs: Mapping[str, JobSpec], profiles: Mapping[str, tuple[int, dict[str, Any]]]
) -> tuple[list[str], dict[str, Any]]:
    lines = ["**Compute per decision** (batch 1, one CPU thread, measured after training)", ""]
    lines += ["| arm | unit | MACs | params | latency PyTorch [ms] | latency ONNX Runtime [ms] |"]
    lines += ["|---|---|---|---|---|---|"]
    data: dict[str, Any] = {}
    for arm in cell.arms:
        if arm not in profiles:
            lines.append(f"| {jobs[arm].title} | none finished | n/a | n/a | n/a | n/a |")
            continue
        seed, prof = profiles[arm]
        data[arm] = {**prof, "seed": seed}
        lines.append(
            f"| {jobs[arm].title} | seed {seed} | {prof['macs_per_decision']:,} | "
            f"{prof['params']:,} | {_fmt(prof['latency_ms_cpu'])} | "
            f"{_fmt(prof.get('latency_ms_onnx'))} |"
        )
    first = cell.arms[0]
    if first in data:
        for other in cell.arms[1:]:
            if other in data:
                ratio = data[other]["macs_per_decision"] / data[first]["macs_per_decision"]
                data[f"macs_{other}_over_{first}"] = ratio
                a, b = jobs[first].title, jobs[other].title
                lines.append(
                    f"\n{a} needs {ratio:.2f}x fewer MACs than {b}."
                    if ratio >= 1
                    else f"\n{a} needs {1 / ratio:.2f}x more MACs than {b}."
                )
    return lines, data


def _reach_section(
    cell: Cell,
    jobs: Mapping[str, JobSpec],
    results: Mapping[Unit, Mapping[str, Any]],
    out: Path,
    target: float,
) -> tuple[list[str], dict[str, Any]]:
    lines = [f"**Convergence**: first training step whose validation evaluation reached "
             f"{target:g} laps (`{cell.first_reach}`)", ""]  # fmt: skip
    data: dict[str, Any] = {}
    for arm in cell.arms:
        steps = [
            first_reach(unit_dir(out, j, s) / RUN_DIR, cell.first_reach or "", target)
            for (j, s) in sorted(results)
            if j == arm
        ]
        data[arm] = steps
        shown = ", ".join("never" if s is None else f"{s:,}" for s in steps)
        lines.append(f"- {jobs[arm].title}: {shown}")
    return lines, data


def _curves(
    cell: Cell,
    jobs: Mapping[str, JobSpec],
    results: Mapping[Unit, Mapping[str, Any]],
    out: Path,
    figures: Path,
) -> str | None:
    from kerb.train.plot import plot_curves

    # A demonstrator trains nothing: it has no curve.
    units = [
        (j, s) for (j, s) in sorted(results) if j in cell.arms and jobs[j].algo != DEMONSTRATOR
    ]
    if not units:
        return None
    dirs = [unit_dir(out, j, s) / RUN_DIR for j, s in units]
    png = figures / f"{cell.key}.png"
    try:
        plot_curves(
            dirs, png, metric=cell.curve, title=cell.title,
            labels=[jobs[j].title for j, _ in units],
        )  # fmt: skip
    except (ValueError, FileNotFoundError):
        return None
    return f"{FIGURES}/{png.name}"


def _wall(results: Mapping[Unit, Mapping[str, Any]], arms: tuple[str, ...]) -> float:
    return float(sum(r.get("unit_wall_time_s", 0.0) for (j, _), r in results.items() if j in arms))


def write_report(
    out: Path,
    cells: tuple[Cell, ...],
    jobs: Mapping[str, JobSpec],
    results: Mapping[Unit, Mapping[str, Any]],
    *,
    tier: str,
    seeds: list[int],
    tracks: tuple[str, ...],
    session_wall_s: float | None,
    failures: Mapping[str, str],
    profiles: Mapping[str, tuple[int, dict[str, Any]]] | None = None,
) -> dict[str, Any]:
    """Write ``report.md``, ``report.json`` and the figures of ``cells`` into ``out``
    (``session_wall_s`` None: a report of finished units only, nothing ran)."""
    figures = out / FIGURES
    figures.mkdir(parents=True, exist_ok=True)
    env = machine()
    keys = ",".join(c.key for c in cells)
    command = f"kerb reproduce paper --out {out} --seeds {len(seeds)} --cells {keys}"
    if tier == "quick":
        command += " --quick"
    lines = [
        "# kerb reproduce paper",
        "",
        f"El Sallab et al., *Deep Reinforcement Learning framework for Autonomous Driving*: each "
        f"claim of its results section as a measured experiment. Budget tier **{tier}**"
        + (" (a smoke test: its policies are not expected to drive)." if tier == "quick" else "."),
        "",
        f"- Written {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} by `{command}`.",
        f"- Machine: {env['cpu']}, {env['cores']} cores, {env['platform']}.",
        "- Versions: " + ", ".join(f"{k} {v}" for k, v in env["versions"].items() if v) + ".",
        f"- Seeds {seeds}; held-out tracks {list(tracks)} (never trained on); every evaluation "
        "is a separate deterministic episode from the start line.",
        "- Aggregates: interquartile mean (IQM) and mean over (seed x track) scores, with 95% "
        "percentile-bootstrap intervals (10,000 resamples) that redraw whole seeds: one seed's "
        "policy drives every track, so a track's score is not an independent run (rliable's "
        "per-track stratified resampling would give too narrow intervals here).",
        (
            "- Regenerated from the finished units (`--report-only`): nothing ran."
            if session_wall_s is None
            else f"- Wall time of this session: {session_wall_s / 60:.1f} min."
        )
        + " A cell's compute is the sum of its units' wall times (units ran in parallel; DQN "
        "and DDAC serve cells 1 to 3).",
    ]
    missing = [c for c in CELLS if c.key not in {cell.key for cell in cells}]
    if missing:
        lines.append(
            "- Cells not in this run: "
            + "; ".join(f"{c.title} (`--cells {c.key}`)" for c in missing)
            + "."
        )
    if failures:
        lines += ["", "**Failed units** (see their error.txt):", ""]
        lines += [f"- {name}: {msg}" for name, msg in sorted(failures.items())]
    report: dict[str, Any] = {
        "tier": tier,
        "seeds": seeds,
        "tracks": list(tracks),
        "machine": env,
        "command": command,
        "failures": dict(failures),
        "cells_not_run": [c.key for c in missing],
        "cells": {},
    }
    for cell in cells:
        done = {u: r for u, r in results.items() if u[0] in cell.arms}
        expected = len(cell.arms) * len(seeds)
        lines += ["", f"## {cell.title}", "", f"*Claim:* {cell.claim}", ""]
        lines.append(
            f"Units finished: {len(done)} of {expected}; compute {_wall(done, cell.arms) / 60:.1f} "
            f"min. Rerun: `kerb reproduce paper --out DIR --cells {cell.key} --seeds {len(seeds)}"
            + (" --quick" if tier == "quick" else "")
            + "`."
        )
        cell_data: dict[str, Any] = {"finished_units": len(done), "expected_units": expected}
        lines += ["", "Jobs (seed 0; `--seed k` for the others):", ""]
        for arm in cell.arms:
            lines.append(f"- {jobs[arm].title}: `{jobs[arm].command(0, 'RUN')}`")
        for metric in cell.metrics:
            section, data = _metric_section(cell, metric, jobs, done, seeds, tracks)
            lines += ["", *section]
            cell_data[metric.key] = data
        if cell.profile:
            section, data = _profile_section(cell, jobs, profiles or {})
            lines += ["", *section]
            cell_data["profile"] = data
        if cell.first_reach:
            laps = float(dict(jobs[cell.arms[0]].train).get("eval_max_laps", 3))
            section, data = _reach_section(cell, jobs, done, out, laps)
            lines += ["", *section]
            cell_data["first_reach"] = data
        fig = _curves(cell, jobs, done, out, figures)
        if fig:
            lines += ["", f"![{cell.key} learning curves]({fig})"]
            cell_data["figure"] = fig
        report["cells"][cell.key] = cell_data
    atomic_write_text(out / REPORT_MD, "\n".join(lines) + "\n")
    atomic_write_text(out / REPORT_JSON, json.dumps(report, indent=2, default=_plain))
    return report


def _plain(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
