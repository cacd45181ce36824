"""kerb's learnt racer against TORCS's own robots, in real TORCS, in the same car.

In one run: every installed TORCS robot driver that drives car1-stock1 (Debian's TORCS: berniw
1 and 2, bt 1 and 2) does one time trial of ``--robot-laps`` laps alone on each track (headless
``torcs -r``; TORCS and its robots are deterministic, ``benchmarks/torcs_robot_laps.py`` showed
5 of 5 trials alike); its flying lap is its fastest after the first. Then for each seed:
``kerb train --env kerb/Racing-v0 --out DIR --seed S`` (the tuned default and nothing else:
trained only in kerb's simulator, on procedural circuits, never on a TORCS track), then on each
track ``kerb eval DIR --track T`` (kerb's simulator, from the start line) and ``kerb torcs race
--policy DIR --track T --opponents "" --laps 3 --json`` (a time trial in real TORCS through the
SCR bridge, from TORCS's grid). The racer's flying lap is its fastest lap after the first.

The racing issue's target: on g-track-1 within 10% of the fastest robot's flying lap, never off
the road and with damage 0; within 15% on two other tracks; at least 3 seeds, each trained in at
most 60 minutes on 2 cores. Writes ``benchmarks/results/torcs_racer_seeds<a>-<b>.json``.

Run: ``.venv/bin/python benchmarks/torcs_racer.py [--seeds 3] [--tracks g-track-1,...]
[--keep DIR]``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

from ppo_time_to_drive import finished_run, kerb_cli, write_result
from torcs_robot_laps import TRACKS, trial_record

from kerb.apps.provenance import finish, provenance
from kerb.torcs.bridge import find_torcs
from kerb.torcs.robots import STOCK_CAR, installed_robots, run_robot_race

ENV_ID = "kerb/Racing-v0"
TARGETS = {"g-track-1": 0.10}
"""Largest lap-time gap to the fastest robot on the named track; :data:`OTHER_TARGET` on the
others, of which :data:`OTHER_TRACKS_NEEDED` must meet it."""
OTHER_TARGET = 0.15
OTHER_TRACKS_NEEDED = 2


def robot_laps(tracks: list[str], laps: int) -> dict[str, Any]:
    """Per track: every car1-stock1 robot's time trial and the fastest flying lap."""
    install = find_torcs()
    robots = [r for r in installed_robots(install) if r.car == STOCK_CAR]
    if not robots:
        raise SystemExit(f"no installed TORCS robot drives {STOCK_CAR}")
    out = {}
    for track in tracks:
        rows = {
            r.name: trial_record(run_robot_race(track, [r], laps, install=install)[0])
            for r in robots
        }
        timed = {n: row for n, row in rows.items() if row.get("flying_lap_s") is not None}
        best = min(timed, key=lambda n: timed[n]["flying_lap_s"]) if timed else None
        out[track] = {
            "fastest_robot": best,
            "fastest_flying_lap_s": timed[best]["flying_lap_s"] if best else None,
            "robots": rows,
        }
        print(f"{track}: fastest robot {best} {out[track]['fastest_flying_lap_s']} s", flush=True)
    return out


def flying_lap(lap_times: list[float]) -> float | None:
    """The fastest lap after the first (None with fewer than 2 laps)."""
    return min(lap_times[1:]) if len(lap_times) >= 2 else None


def training_wall_s(run_dir: Path) -> float:
    """The run's training wall time [s], as its metrics log recorded it (also for a run trained
    before this script, with ``--keep``); SystemExit for a run that did not finish."""
    return float(finished_run(run_dir)["wall_time_s"])


def one_seed(seed: int, root: Path, tracks: list[str], port: int) -> dict[str, Any]:
    out = root / f"seed{seed}"
    if not (out / "checkpoints" / "latest").is_file():
        kerb_cli("train", "--env", ENV_ID, "--out", str(out), "--seed", str(seed),
                 "--no-progress", "--json")  # fmt: skip
    train_wall_s = training_wall_s(out)
    per_track = {}
    for track in tracks:
        sim = kerb_cli("eval", str(out), "--track", track, "--json")
        episode = sim["per_episode"][0]
        race = kerb_cli("torcs", "race", "--policy", str(out), "--track", track, "--laps", "3",
                        "--opponents", "", "--port", str(port), "--json")  # fmt: skip
        car = race["cars"][0]
        per_track[track] = {
            "kerb": {
                "laps": episode["laps"],
                "lap_times_s": episode["lap_times_s"],
                "flying_lap_s": flying_lap(episode["lap_times_s"]),
                "off_track": episode["off_track"],
                "end": episode.get("end"),
                "end_at_m": episode.get("end_at_m"),
                "mean_speed_kmh": episode["mean_speed_kmh"],
            },
            "torcs": {
                "end": race["end"],
                "laps": car["laps"],
                "lap_times_s": car["lap_times_s"],
                "flying_lap_s": flying_lap(car["lap_times_s"] or []),
                "off_track_s": car["off_track_s"],
                "damage": car["damage"],
                "mean_speed_kmh": car["mean_speed_kmh"],
            },
        }
        t = per_track[track]["torcs"]
        print(f"seed {seed} {track}: kerb {per_track[track]['kerb']['flying_lap_s']} s, TORCS "
              f"{t['flying_lap_s']} s ({t['end']}, off {t['off_track_s']} s, damage "
              f"{t['damage']})", flush=True)  # fmt: skip
    return {
        "seed": seed,
        "commands": [
            f"kerb train --env {ENV_ID} --out DIR --seed {seed}",
            "kerb eval DIR --track T --json",
            'kerb torcs race --policy DIR --track T --laps 3 --opponents "" --json',
        ],
        "train_wall_time_s": train_wall_s,
        "tracks": per_track,
    }


def judge(run: dict[str, Any], robots: dict[str, Any]) -> dict[str, Any]:
    """The gap of the flying lap to the fastest robot's per track (wherever the racer did a
    flying lap in TORCS), whether its 3 laps were clean (on the road, damage 0), and whether
    the seed meets the target (gaps of clean laps only)."""
    gaps: dict[str, float | None] = {}
    clean: dict[str, bool] = {}
    for track, res in run["tracks"].items():
        ref = robots[track]["fastest_flying_lap_s"]
        t = res["torcs"]
        clean[track] = bool(t["laps"] >= 3 and t["off_track_s"] == 0 and t["damage"] == 0)
        lap = t["flying_lap_s"]
        gaps[track] = round(lap / ref - 1.0, 4) if (lap and ref) else None

    def within(track: str, limit: float) -> bool:
        gap = gaps.get(track)
        return clean[track] and gap is not None and gap <= limit

    main_ok = all(within(t, lim) for t, lim in TARGETS.items() if t in gaps)
    others = [t for t in gaps if t not in TARGETS and within(t, OTHER_TARGET)]
    return {
        "gap_to_fastest_robot": gaps,
        "clean_laps": clean,
        "other_tracks_within_15pct": others,
        "met": bool(main_ok and len(others) >= OTHER_TRACKS_NEEDED),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--tracks", default=",".join(TRACKS))
    parser.add_argument("--robot-laps", type=int, default=4)
    parser.add_argument("--port", type=int, default=3301)
    parser.add_argument("--keep", type=Path, default=None, help="keep (and reuse) the run dirs")
    args = parser.parse_args()
    tracks = [t.strip() for t in args.tracks.split(",") if t.strip()]
    prov = provenance()
    robots = robot_laps(tracks, args.robot_laps)
    runs = []
    with tempfile.TemporaryDirectory(prefix="kerb-torcs-racer-") as tmp:
        root = args.keep or Path(tmp)
        for seed in range(args.seeds):
            run = one_seed(seed, root, tracks, args.port)
            run.update(judge(run, robots))
            print(f"seed {seed}: gaps {run['gap_to_fastest_robot']}, met {run['met']}", flush=True)
            runs.append(run)
    result = {
        "benchmark": "torcs_racer",
        "env_id": ENV_ID,
        "car": STOCK_CAR,
        "tracks": tracks,
        "target": "real TORCS: g-track-1 within 10% of the fastest built-in robot's flying lap, "
        "3 laps without leaving the road and damage 0; within 15% on two other tracks",
        "seeds_met": sum(r["met"] for r in runs),
        "seeds": len(runs),
        "robots": robots,
        "runs": runs,
        "provenance": finish(prov),
    }
    write_result(f"torcs_racer_seeds0-{args.seeds - 1}.json", result)


if __name__ == "__main__":
    main()
