"""The main job of ``make demo``: train the recommended algorithm of lane keeping (PPO over a
batch of 4,096 cars) for several seeds, evaluate each on held-out tracks, and write a short
report (metrics per seed, learning curves, a GIF of the drive).

PPO trains in about 2 minutes, so the demo's 9 minutes of training buy :data:`SEEDS` seeds
instead of one: the report shows how many of them drive, not one lucky run. Everything in the
report is measured by the run that writes it. A killed demo resumes from its last checkpoints
when started again with the same output directory.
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
DEMO_TIME_LIMIT_S = 540.0
"""Training stops after 9 minutes of wall time in all (split evenly between the seeds) even if
the step budget is not spent."""
SEEDS = {"ppo": 3}
"""Seeds the demo trains per algorithm (1 for one not listed: DDAC needs 8-10 minutes)."""


def demo_algo() -> str:
    """The algorithm the demo trains: the one ``kerb train --env kerb/LaneKeeping-v0`` picks."""
    from kerb.apps import defaults

    return defaults.recommended(ENV_ID)


def demo_seeds(first: int = 0) -> list[int]:
    """The seeds the demo trains, from ``first``."""
    return [first + i for i in range(SEEDS.get(demo_algo(), 1))]


def demo_run_config(steps: int | None = None, seed: int = 0) -> Any:
    """One of the demo's runs: ``kerb train --algo A --env kerb/LaneKeeping-v0`` with A's tuned
    defaults (:mod:`kerb.apps.defaults`), capped at its share of :data:`DEMO_TIME_LIMIT_S`."""
    from kerb.apps import defaults
    from kerb.train.config import make_run_config

    algo = demo_algo()
    tuned = defaults.tuned(algo, ENV_ID)
    assert tuned is not None, "the tuned defaults hold the demo's pair"
    limit = DEMO_TIME_LIMIT_S / len(demo_seeds())
    overrides = [f"seed={seed}", f"time_limit_s={limit}"]
    if steps is not None:
        overrides.append(f"steps={steps}")
    return make_run_config(algo, ENV_ID, overrides, base=tuned.base)


def _run_dirs(out: Path, seeds: list[int]) -> dict[int, Path]:
    if len(seeds) == 1:
        return {seeds[0]: out / "run"}
    return {s: out / "run" / f"seed{s}" for s in seeds}


def run_demo(out: str | Path, *, steps: int | None = None, seed: int = 0) -> dict[str, Any]:
    """Train (or resume) every seed, evaluate each for 3 laps on each held-out track, plot,
    render the first seed's drive, report."""
    from kerb.train.config import read_run_config, to_plain
    from kerb.train.evaluate import evaluate, render_episode
    from kerb.train.loop import train
    from kerb.train.plot import plot_curves

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    algo = demo_algo()
    seeds = demo_seeds(seed)
    dirs = _run_dirs(out, seeds)
    prov = provenance()
    t0 = time.perf_counter()
    summaries: dict[int, dict[str, Any]] = {}
    for s, run_dir in dirs.items():
        if (run_dir / "config.yaml").exists():
            print(f"Resuming the demo's training run in {run_dir} ...")
            summaries[s] = train(None, None, run_dir, resume=True)
        else:
            run = demo_run_config(steps, s)
            print(f"Training {algo.upper()} on {ENV_ID} (procedural circuits), seed {s}, for "
                  f"{run.train.steps:,} steps ...")  # fmt: skip
            run_dir.parent.mkdir(parents=True, exist_ok=True)
            summaries[s] = train(run, None, run_dir)
        if summaries[s]["interrupted"]:
            return {"interrupted": summaries[s]["interrupted"], "run_dir": str(run_dir)}
    train_s = time.perf_counter() - t0
    per_seed = []
    for s, run_dir in dirs.items():
        held_out = {}
        for track in held_out_tracks():
            print(f"Evaluating seed {s} on the held-out track {track!r} (3 laps) ...")
            ev = evaluate(
                run_dir,
                ENV_ID,
                track,
                episodes=1,
                seed=0,
                max_laps=3,
                checkpoint="best",
            )
            held_out[track] = _headline(ev)
        summary = summaries[s]
        per_seed.append({
            "seed": s,
            "run_dir": str(run_dir),
            "steps": summary["steps"],
            "train_wall_time_s": summary["wall_time_s"],
            # Over the whole training (a resumed run's summary covers only its last session).
            "steps_per_s": round(summary["steps"] / max(summary["wall_time_s"], 1e-9), 1),
            "best_checkpoint_step": _best_step(run_dir),
            "held_out": held_out,
            "drives": all(e["laps_mean"] >= 3 and e["off_track_rate"] == 0
                          for e in held_out.values()),
        })  # fmt: skip
    first = dirs[seeds[0]]
    curve: Path | None = out / "learning_curve.png"
    try:
        plot_curves(list(dirs.values()), curve, labels=[_seeds_label(algo, seeds)] * len(seeds),
                    title=f"{algo.upper()} on {ENV_ID}: episode return")  # fmt: skip
    except ValueError:  # no episode ended yet (a tiny --steps): nothing to draw
        curve = None
    gif = out / "drive.gif"
    render_episode(first, gif, track=HELD_OUT_TRACK, max_laps=1, checkpoint="best")
    report = {
        "env_id": ENV_ID,
        "algo": algo,
        "train_env": to_plain(read_run_config(first).train.env_options),
        "seeds": per_seed,
        "seeds_driving": sum(r["drives"] for r in per_seed),
        "validation_track": VALIDATION_TRACK,
        "train_wall_time_s": round(train_s, 1),
        "learning_curve": str(curve) if curve else None,
        "gif": str(gif),
        "expert": {t: _expert_reference(t) for t in held_out_tracks()},
        "machine": f"{platform.machine()}, {_cores()} cores, Python {platform.python_version()}",
    }
    report["provenance"] = finish(prov)
    atomic_write_text(out / "report.json", json.dumps(report, indent=2))
    atomic_write_text(out / "report.md", _markdown(report))
    return report


def _seeds_label(algo: str, seeds: list[int]) -> str:
    """The curve's legend: the seeds are one configuration, drawn as a mean with its band."""
    names = f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {seeds[0]}-{seeds[-1]}"
    return f"{algo.upper()}, {names}"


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
        f"| {s['seed']} | {t} | {e['laps_mean']:.0f} | {_yes(e['off_track_rate'] > 0)} | "
        f"{e['mean_speed_kmh']:.1f} | {e['mean_abs_track_pos']:.3f} | {e['steer_jerk']:.4f} |"
        for s in r["seeds"]
        for t, e in s["held_out"].items()
    )
    runs = "\n".join(
        f"| {s['seed']} | {s['steps']:,} | {s['train_wall_time_s']:.0f} | "
        f"{s['steps_per_s']:,.0f} | {s['best_checkpoint_step']:,} | {_yes(s['drives'])} |"
        for s in r["seeds"]
    )
    expert_rows = "\n".join(
        f"| {t} | {e['laps']} | {_yes(e['off_track_steps'] > 0)} | {e['mean_speed_kmh']:.1f} | "
        f"{e['mean_abs_track_pos']:.3f} | {e['steer_jerk']:.4f} |"
        for t, e in r["expert"].items()
    )
    n = len(r["seeds"])
    curves = (
        f"Learning curves: `{Path(r['learning_curve']).name}`."
        if r["learning_curve"]
        else "No episode ended within the budget: no learning curve."
    )
    return f"""# kerb demo: {r["algo"].upper()} lane keeping, {n} seed{"s" if n > 1 else ""}

Trained `{r["algo"]}` on `{r["env_id"]}` with {r["train_env"]} on {r["machine"]}:
{r["train_wall_time_s"]:.0f} s of training in all. Evaluations on the validation track
`{r["validation_track"]}` during training picked each run's checkpoint; the held-out tracks
below were never trained or validated on. Each evaluation is one deterministic episode from the
start line, up to 3 laps. **{r["seeds_driving"]} of {n}** seeds drove 3 laps of every held-out
track without leaving the road.

| seed | env steps | training wall time [s] | env steps/s | best checkpoint | drives |
|---|---|---|---|---|---|
{runs}

| seed | held-out track | laps | off track | mean speed [km/h] | mean abs trackPos | steer jerk |
|---|---|---|---|---|---|---|
{rows}

For reference, the P-controller demonstrator (90 km/h limit) on the same tracks:

| track | laps | off track | mean speed [km/h] | mean abs trackPos | steer jerk |
|---|---|---|---|---|---|
{expert_rows}

{curves}
A lap of `{HELD_OUT_TRACK}` by seed {r["seeds"][0]["seed"]}: `{Path(r["gif"]).name}`.

Rerun: `kerb demo --out DIR` (or `make demo`).
"""
