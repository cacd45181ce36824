"""The lap times of TORCS's own robots in real TORCS: the reference a kerb racer is judged by.

Every robot driver that drives ``--car`` (Debian's TORCS: berniw 1 and 2, bt 1 and 2 drive
car1-stock1, the SCR car) runs ``--repeats`` time trials alone on each track (``--laps`` laps
from a standing start, headless ``torcs -r``: TORCS's simulation at 500 Hz, as fast as the CPU
goes). A trial's flying lap is its fastest lap after the first; its damage is TORCS's at the
end. Repeats show whether TORCS and its robots give the same lap every time (the race length
changes a robot's fuel load, so a trial's laps are part of its setting): the file keeps every
trial and per robot the mean, standard deviation and best of the flying laps. Writes
``benchmarks/results/torcs_robot_laps.json``.

Run: ``.venv/bin/python benchmarks/torcs_robot_laps.py [--tracks g-track-1,aalborg,...]
[--laps 4] [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
from typing import Any

from ppo_time_to_drive import write_result

from kerb.apps.provenance import finish, provenance
from kerb.torcs.bridge import find_torcs
from kerb.torcs.robots import STOCK_CAR, installed_robots, run_robot_race

TRACKS = ("g-track-1", "aalborg", "e-track-2", "alpine-1", "forza")
"""Five road tracks: the three the P-controller's fidelity was measured on, alpine-1 (where
kerb's simulator differed) and forza."""


def torcs_package_version() -> str | None:
    """The installed Debian package's version of TORCS (None off Debian)."""
    try:
        out = subprocess.run(["dpkg-query", "-W", "-f=${Version}", "torcs"], capture_output=True,
                             text=True, check=True)  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip() or None


def trial_record(row: dict[str, Any]) -> dict[str, Any]:
    """One time trial: TORCS's result row and its flying lap, the fastest lap after the first
    (from the standing start): TORCS's best lap to the millisecond where it kept one and the
    leader lines (10 ms) agree, else the leader lines' (``flying_lap_from`` says which)."""
    laps = row["lap_times_s"] or []
    flying, source = None, None
    if len(laps) > 1:
        flying, source = min(laps[1:]), "leader lines"
        best = row["best_lap_s"]
        if best is not None and abs(flying - best) <= 0.02:
            flying, source = best, "best lap"
    return {**row, "flying_lap_s": flying, "flying_lap_from": source}


def summary(trials: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean, standard deviation and best of the trials' flying laps; damage and laps done."""
    flying = [t["flying_lap_s"] for t in trials if t["flying_lap_s"] is not None]
    return {
        "trials": len(trials),
        "flying_lap_mean_s": round(statistics.fmean(flying), 3) if flying else None,
        "flying_lap_std_s": round(statistics.stdev(flying), 3) if len(flying) > 1 else None,
        "flying_lap_best_s": min(flying) if flying else None,
        "damage_max": max(t["damage"] for t in trials),
        "laps_min": min(t["laps"] for t in trials),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tracks", default=",".join(TRACKS))
    parser.add_argument("--car", default=STOCK_CAR)
    parser.add_argument("--laps", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    prov = provenance()
    install = find_torcs()
    robots = [r for r in installed_robots(install) if r.car == args.car]
    if not robots:
        raise SystemExit(f"no installed TORCS robot drives {args.car}")
    per_track = {}
    for track in [t.strip() for t in args.tracks.split(",") if t.strip()]:
        rows = {}
        for robot in robots:
            trials = [
                trial_record(run_robot_race(track, [robot], args.laps, install=install)[0])
                for _ in range(args.repeats)
            ]
            rows[robot.name] = {"robot": robot.spec, **summary(trials), "runs": trials}
            print(f"{track}: {robot.name}: flying lap {rows[robot.name]['flying_lap_mean_s']} s "
                  f"+- {rows[robot.name]['flying_lap_std_s']}, damage <= "
                  f"{rows[robot.name]['damage_max']}", flush=True)  # fmt: skip
        timed = {n: r for n, r in rows.items() if r["flying_lap_best_s"] is not None}
        fastest = min(timed, key=lambda n: timed[n]["flying_lap_mean_s"]) if timed else None
        per_track[track] = {"fastest_robot": fastest, "robots": rows}
    result = {
        "benchmark": "torcs_robot_laps",
        "car": args.car,
        "laps": args.laps,
        "repeats": args.repeats,
        "torcs": str(install.launcher),
        "torcs_version": torcs_package_version(),
        "tracks": per_track,
        "provenance": finish(prov),
    }
    write_result("torcs_robot_laps.json", result)


if __name__ == "__main__":
    main()
