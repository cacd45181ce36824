"""Pixel policies distilled from a privileged teacher: ``kerb train --env
kerb/LaneKeepingPixels-v0 --out DIR --seed S`` with the tuned default (DAgger: the student sees
only the 64x64 image, the P-controller demonstrator reading the SCR sensors labels the student's
own states), judged from pixels alone.

For each seed: train, then ``kerb eval DIR --track T --json`` on every held-out track (3 laps
at most, one deterministic episode from the start line). The pixel issue's target: every seed
laps both held-out tracks 3 times without leaving the road, with at most 30 minutes of training
per seed on 2 cores (the teacher, a scripted controller, needs no training). Writes
``benchmarks/results/pixel_dagger_<net>_seeds<a>-<b>.json`` with the time per phase.

Run: ``.venv/bin/python benchmarks/pixel_dagger.py [--seeds 5] [--net cnn] [--keep DIR] [key=value
...]`` (with ``--keep``, a seed whose run already finished there is evaluated, not retrained).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

from ppo_time_to_drive import (
    EVAL_KEYS,
    eval_held_out,
    finished_run,
    kerb_cli,
    train_fields,
    write_result,
)

from kerb.apps.protocol import held_out_tracks
from kerb.apps.provenance import Timer, finish, provenance, wait_for_quiet

ENV_ID = "kerb/LaneKeepingPixels-v0"
TARGET_TRAIN_S = 1800.0
"""Most training wall time per seed of the pixel issue's target [s]."""


def finished_summary(run_dir: Path) -> dict[str, Any]:
    """The training summary of a run that finished before this script ran (``--keep``), from
    its metrics log: steps, training wall time and steps/s (no time per phase)."""
    last = finished_run(run_dir)
    wall = float(last["wall_time_s"])
    return {"wall_time_s": wall, "steps": last["step"], "steps_per_s": last["step"] / wall,
            "phases_s": None}  # fmt: skip


def one_seed(seed: int, root: Path, overrides: list[str]) -> dict[str, Any]:
    out = root / f"seed{seed}"
    args = ["train", "--algo", "dagger", "--env", ENV_ID, "--out", str(out), "--seed",
            str(seed), "--no-progress", "--json", *overrides]  # fmt: skip
    reused = (out / "checkpoints" / "latest").is_file()
    if reused:
        summary, wall_s = finished_summary(out), None
    else:
        with Timer() as wall:
            summary = kerb_cli(*args)
        wall_s = wall.wall_time_s
    evals = eval_held_out(out, (*EVAL_KEYS, "episode_ends"))
    drives = all(e["laps_mean"] >= 3 and e["off_track_rate"] == 0 for e in evals.values())
    return {
        "seed": seed,
        "command": " ".join(["kerb", *args[:5], "--out DIR", "--seed", str(seed), *overrides]),
        **train_fields(summary, wall_s),
        "reused": reused,
        "eval": evals,
        "drives_3_laps_both": drives,
        "meets_target": drives and summary["wall_time_s"] <= TARGET_TRAIN_S,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--net", default="cnn")
    parser.add_argument("--wait-quiet", type=float, default=None, metavar="LOAD")
    parser.add_argument("--tag", default="", help="added to the result file's name")
    parser.add_argument(
        "--keep", type=Path, default=None, help="keep the run dirs here (a finished one is reused)"
    )
    parser.add_argument("overrides", nargs="*", help="kerb train key=value overrides")
    args = parser.parse_args()
    quiet = wait_for_quiet(args.wait_quiet) if args.wait_quiet else None
    overrides = [f"net={args.net}", *args.overrides]
    prov = provenance()
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    runs = []
    with tempfile.TemporaryDirectory(prefix="kerb-pixel-dagger-") as tmp:
        root = args.keep or Path(tmp)
        for seed in seeds:
            runs.append(one_seed(seed, root, overrides))
            r = runs[-1]
            print(f"seed {seed}: {r['steps']:,} steps in {r['train_wall_time_s']:.0f} s; "
                  + "; ".join(f"{t} {e['laps_mean']:.0f} laps, off {e['off_track_rate']:.2f}, "
                              f"{e['mean_speed_kmh']:.1f} km/h" for t, e in r["eval"].items()),
                  flush=True)  # fmt: skip
    result = {
        "benchmark": "pixel_dagger",
        "env_id": ENV_ID,
        "net": args.net,
        "overrides": overrides,
        "teacher": "the P-controller demonstrator (SCR sensors, the env's 90 km/h limit); "
        "no training",
        "tracks": list(held_out_tracks()),
        "target": "3 laps of every held-out track from pixels, never off the road, <= "
        f"{TARGET_TRAIN_S:.0f} s of training per seed, every seed",
        "seeds_driving": sum(r["drives_3_laps_both"] for r in runs),
        "seeds_meeting_target": sum(r["meets_target"] for r in runs),
        "max_train_wall_time_s": max(r["train_wall_time_s"] for r in runs),
        "runs": runs,
        "quiet": quiet,
        "provenance": finish(prov),
    }
    tag = f"_{args.tag}" if args.tag else ""
    name = f"pixel_dagger_{args.net}{tag}_seeds{seeds[0]}-{seeds[-1]}.json"
    write_result(name, result)


if __name__ == "__main__":
    main()
