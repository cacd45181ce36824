"""PPO on the embedded simulator: training throughput (env steps/s as ``kerb train`` prints it,
with its time per phase) and time to drive, with the tuned defaults and nothing else.

For each seed: ``kerb train --algo ppo --env ENV --out DIR --seed S --json`` (the tuned
default of (ppo, ENV): its budget, num_envs, network and schedules), then ``kerb eval DIR
--track T --json`` on every held-out track (3 laps at most, one deterministic episode from the
start line, the checkpoint ``auto`` picks: the best validation one). A seed drives when every
held-out track is lapped 3 times without leaving the road. ``key=value`` overrides (a
candidate default) go to every ``kerb train``. Writes
``benchmarks/results/ppo_time_to_drive_<env>[_<tag>]_seeds<a>-<b>.json`` with the provenance
of the run.

Run: ``.venv/bin/python benchmarks/ppo_time_to_drive.py [--env kerb/LaneKeeping-v0]
[--seeds 5] [--first-seed 0] [--wait-quiet 1.0] [--tag NAME key=value ...]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from kerb.apps.protocol import held_out_tracks
from kerb.apps.provenance import Timer, finish, provenance, wait_for_quiet
from kerb.fileio import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results"
SRC = str(Path(__file__).resolve().parents[1] / "src")


def kerb_cli(*args: str) -> dict[str, Any]:
    """The JSON that ``kerb ARGS`` (with ``--json``) prints, run on this checkout's sources;
    SystemExit with its stderr when it fails."""
    cmd = [sys.executable, "-m", "kerb.apps.cli", *args]
    proc = subprocess.run(
        cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": SRC}
    )
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed ({proc.returncode}):\n{proc.stderr}")
    return json.loads(proc.stdout)


def eval_held_out(run_dir: Path, keys: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``kerb eval RUN_DIR --track T --json`` on every held-out track: the ``keys`` of each."""
    evals = {}
    for track in held_out_tracks():
        ev = kerb_cli("eval", str(run_dir), "--track", track, "--json")
        evals[track] = {k: ev[k] for k in keys}
    return evals


def finished_run(run_dir: Path) -> dict[str, Any]:
    """The last line of the metrics log of a run that finished before the script ran (a
    benchmark's ``--keep``); SystemExit for a run that did not reach its step budget."""
    steps = int(yaml.safe_load((run_dir / "config.yaml").read_text())["train"]["steps"])
    last = json.loads((run_dir / "metrics.jsonl").read_text().strip().splitlines()[-1])
    if last["step"] < steps:
        raise SystemExit(f"{run_dir}: trained {last['step']} of {steps} steps; finish it first")
    return last


def write_result(name: str, result: dict[str, Any]) -> Path:
    """Write ``result`` to ``benchmarks/results/NAME`` atomically and say where."""
    path = RESULTS / name
    atomic_write_text(path, json.dumps(result, indent=2))
    print(f"wrote {path}")
    return path


SPEED_LIMIT_KMH = 90.0
"""The speed limit of lane keeping's tuned defaults (recorded: a mean over it is flagged)."""
TARGET_TRAIN_S = 180.0
"""Most training wall time per seed of the target [s]."""

EVAL_KEYS = (
    "laps_mean",
    "off_track_rate",
    "mean_speed_kmh",
    "max_speed_kmh",
    "checkpoint_step",
    "collision_events",
    "collision_events_per_km",
)


def train_fields(summary: dict[str, Any], wall_time_s: float) -> dict[str, Any]:
    """What a seed's record keeps of ``kerb train --json``'s summary: the wall time around the
    command and inside training, steps, steps/s and the time per phase."""
    return {
        "wall_time_s": wall_time_s,
        "train_wall_time_s": summary["wall_time_s"],
        "steps": summary["steps"],
        "steps_per_s": summary["steps_per_s"],
        "phases_s": summary["phases_s"],
    }


def one_seed(env_id: str, seed: int, root: Path, overrides: list[str]) -> dict[str, Any]:
    out = root / f"seed{seed}"
    args = ["--algo", "ppo", "--env", env_id, "--out", str(out), "--seed", str(seed)]
    with Timer() as wall:
        summary = kerb_cli("train", *args, "--no-progress", "--json", *overrides)
    evals = eval_held_out(out, EVAL_KEYS)
    drives = all(e["laps_mean"] >= 3 and e["off_track_rate"] == 0 for e in evals.values())
    fast = all(e["mean_speed_kmh"] >= 80.0 for e in evals.values())
    within = all(e["mean_speed_kmh"] <= SPEED_LIMIT_KMH for e in evals.values())
    return {
        "seed": seed,
        "command": " ".join(
            ["kerb train --algo ppo --env", env_id, "--out DIR --seed", str(seed), *overrides]
        ),
        **train_fields(summary, wall.wall_time_s),
        "final_eval": summary["final_eval"],
        "eval": evals,
        "drives_3_laps_both": drives,
        "mean_speed_at_least_80": fast,
        "mean_speed_within_limit": within,
        "meets_target": drives and fast and within and summary["wall_time_s"] <= TARGET_TRAIN_S,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env", default="kerb/LaneKeeping-v0")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--wait-quiet", type=float, default=None, metavar="LOAD")
    parser.add_argument("--tag", default="", help="added to the result file's name")
    parser.add_argument("overrides", nargs="*", help="kerb train key=value overrides")
    args = parser.parse_args()
    quiet = wait_for_quiet(args.wait_quiet) if args.wait_quiet else None
    prov = provenance()
    runs = []
    with tempfile.TemporaryDirectory(prefix="kerb-ppo-") as tmp:
        seeds = list(range(args.first_seed, args.first_seed + args.seeds))
        for seed in seeds:
            runs.append(one_seed(args.env, seed, Path(tmp), args.overrides))
            r = runs[-1]
            print(f"seed {seed}: {r['steps']:,} steps in {r['train_wall_time_s']:.0f} s "
                  f"({r['steps_per_s']:,.0f} steps/s); " + "; ".join(
                      f"{t} {e['laps_mean']:.0f} laps, off {e['off_track_rate']:.2f}, "
                      f"{e['mean_speed_kmh']:.1f} km/h, {e['collision_events']} contacts"
                      for t, e in r["eval"].items()),
                  flush=True)  # fmt: skip
    result = {
        "benchmark": "ppo_time_to_drive",
        "env_id": args.env,
        "overrides": args.overrides,
        "tracks": list(held_out_tracks()),
        "target": "3 laps of every held-out track, never off the road, mean >= 80 km/h, <= "
        f"{TARGET_TRAIN_S:.0f} s of training wall time, every seed (mean_speed_within_limit "
        f"says whether the mean also stays under the {SPEED_LIMIT_KMH:.0f} km/h limit)",
        "seeds_driving": sum(r["drives_3_laps_both"] for r in runs),
        "seeds_driving_at_80": sum(
            r["drives_3_laps_both"] and r["mean_speed_at_least_80"] for r in runs
        ),  # fmt: skip
        "seeds_meeting_target": sum(r["meets_target"] for r in runs),
        "max_train_wall_time_s": max(r["train_wall_time_s"] for r in runs),
        "steps_per_s": [r["steps_per_s"] for r in runs],
        "runs": runs,
        "quiet": quiet,
        "provenance": finish(prov),
    }
    env_name = args.env.split("/")[-1]
    tag = f"_{args.tag}" if args.tag else ""
    write_result(f"ppo_time_to_drive_{env_name}{tag}_seeds{seeds[0]}-{seeds[-1]}.json", result)


if __name__ == "__main__":
    main()
