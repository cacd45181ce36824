"""The main job of ``make demo``: train DDAC on lane keeping, evaluate it on held-out tracks, and
write a short report (metrics, learning curve, a GIF of the drive).

Everything in the report is measured by the run that writes it. A killed demo resumes from its
last checkpoint when started again with the same output directory.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Any

from kerb.apps.protocol import HELD_OUT_TRACK, VALIDATION_TRACK, held_out_tracks
from kerb.apps.provenance import finish, provenance
from kerb.fileio import atomic_write_text

ENV_ID = "kerb/LaneKeeping-v0"
ALGO = "ddac"
DEMO_TIME_LIMIT_S = 540.0
"""Training stops after 9 minutes of wall time even if the step budget is not spent."""


def demo_run_config(steps: int | None = None, seed: int = 0) -> Any:
    """The demo's run: ``kerb train --algo ddac --env kerb/LaneKeeping-v0`` with its tuned
    defaults (:mod:`kerb.apps.defaults`), capped at :data:`DEMO_TIME_LIMIT_S`."""
    from kerb.apps import defaults
    from kerb.train.config import make_run_config

    tuned = defaults.tuned(ALGO, ENV_ID)
    assert tuned is not None, "the tuned defaults hold the demo's pair"
    overrides = [f"seed={seed}", f"time_limit_s={DEMO_TIME_LIMIT_S}"]
    if steps is not None:
        overrides.append(f"steps={steps}")
    return make_run_config(ALGO, ENV_ID, overrides, base=tuned.base)


def run_demo(out: str | Path, *, steps: int | None = None, seed: int = 0) -> dict[str, Any]:
    """Train (or resume), evaluate for 3 laps on each held-out track, plot, render, report."""
    from kerb.train.config import read_run_config, to_plain
    from kerb.train.evaluate import evaluate, render_episode
    from kerb.train.loop import train
    from kerb.train.plot import plot_curves

    out = Path(out)
    run_dir = out / "run"
    out.mkdir(parents=True, exist_ok=True)
    prov = provenance()
    t0 = time.perf_counter()
    if (run_dir / "config.yaml").exists():
        print(f"Resuming the demo's training run in {run_dir} ...")
        summary = train(None, None, run_dir, resume=True)
    else:
        run = demo_run_config(steps, seed)
        print(f"Training DDAC on {ENV_ID} (procedural circuits) for {run.train.steps:,} steps ...")
        summary = train(run, None, run_dir)
    train_s = time.perf_counter() - t0
    if summary["interrupted"]:
        return {"interrupted": summary["interrupted"], "run_dir": str(run_dir)}
    evaluations = {}
    for track in held_out_tracks():
        print(f"Evaluating on the held-out track {track!r} (3 laps) ...")
        evaluations[track] = evaluate(
            run_dir, ENV_ID, track, episodes=1, seed=0, max_laps=3, checkpoint="best"
        )
    curve = out / "learning_curve.png"
    plot_curves([run_dir], curve, title="DDAC on kerb/LaneKeeping-v0: episode return")
    gif = out / "drive.gif"
    render_episode(run_dir, gif, track=HELD_OUT_TRACK, max_laps=1, checkpoint="best")
    report = {
        "env_id": ENV_ID,
        "algo": "ddac",
        "train_env": to_plain(read_run_config(run_dir).train.env_options),
        "steps": summary["steps"],
        "best_checkpoint_step": _best_step(run_dir),
        "validation_track": VALIDATION_TRACK,
        "train_wall_time_s": round(train_s, 1),
        "steps_per_s": summary["steps_per_s"],
        "seed": seed,
        "held_out": {t: _headline(e) for t, e in evaluations.items()},
        "learning_curve": str(curve),
        "gif": str(gif),
        "expert": {t: _expert_reference(t) for t in evaluations},
        "machine": f"{platform.machine()}, {_cores()} cores, Python {platform.python_version()}",
    }
    report["provenance"] = finish(prov)
    atomic_write_text(out / "report.json", json.dumps(report, indent=2))
    atomic_write_text(out / "report.md", _markdown(report))
    return report


def _best_step(run_dir: Path) -> int:
    from kerb.train.checkpoint import load_checkpoint

    return load_checkpoint(run_dir, "best", with_buffer=False).step


def _cores() -> int:
    import os

    return os.cpu_count() or 1


def _expert_reference(track: str) -> dict[str, Any]:
    """The P-controller's 3 laps of ``track`` (the same metrics, for comparison)."""
    from kerb.train.rollout import expert_drive

    summary, _ = expert_drive(track, 3, 90.0, None)
    return summary


def _headline(ev: dict[str, Any]) -> dict[str, Any]:
    keys = (
        "laps_mean",
        "off_track_rate",
        "mean_abs_track_pos",
        "mean_speed_kmh",
        "steer_jerk",
        "mean_return",
    )
    return {k: ev[k] for k in keys}


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


def _markdown(r: dict[str, Any]) -> str:
    rows = "\n".join(
        f"| {t} | {e['laps_mean']:.0f} | {_yes(e['off_track_rate'] > 0)} | "
        f"{e['mean_speed_kmh']:.1f} | "
        f"{e['mean_abs_track_pos']:.3f} | {e['steer_jerk']:.4f} |"
        for t, e in r["held_out"].items()
    )
    expert_rows = "\n".join(
        f"| {t} | {e['laps']} | {_yes(e['off_track_steps'] > 0)} | {e['mean_speed_kmh']:.1f} | "
        f"{e['mean_abs_track_pos']:.3f} | {e['steer_jerk']:.4f} |"
        for t, e in r["expert"].items()
    )
    return f"""# kerb demo: DDAC lane keeping

Trained `{r["algo"]}` on `{r["env_id"]}` with {r["train_env"]} for {r["steps"]:,} env steps
(seed {r["seed"]}) in {r["train_wall_time_s"]:.0f} s of wall time
({r["steps_per_s"]:,.0f} env steps/s) on {r["machine"]}. Evaluations on the validation track
`{r["validation_track"]}` during training picked the checkpoint of step
{r["best_checkpoint_step"]:,}; the held-out tracks below were never trained or validated on.
Each evaluation is one deterministic episode from the start line, up to 3 laps.

| held-out track | laps | off track | mean speed [km/h] | mean abs trackPos | steer jerk |
|---|---|---|---|---|---|
{rows}

For reference, the P-controller demonstrator (90 km/h limit) on the same tracks:

| track | laps | off track | mean speed [km/h] | mean abs trackPos | steer jerk |
|---|---|---|---|---|---|
{expert_rows}

Learning curve: `{Path(r["learning_curve"]).name}`.
A lap of `{HELD_OUT_TRACK}`: `{Path(r["gif"]).name}`.

Rerun: `kerb demo --out DIR` (or `make demo`).
"""
