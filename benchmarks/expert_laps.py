"""The P-controller expert on kerb's tracks: laps, lap times, speed, and contact in traffic.

1. ``kerb drive --expert --track T --laps 3 --speed-limit 90`` (:func:`kerb.train.rollout.
   expert_drive`) on every built-in layout and, when TORCS's track data is installed, on
   g-track-1: laps completed, off-track steps, lap times, mean and max speed, mean |trackPos|.
2. The same controller for one lap of the built-in ``training`` circuit among 5 scripted
   opponents (``kerb/Traffic-v0``'s traffic, ``num_opponents=5``; the controller ignores them):
   laps, contacts (``collision_events``) and off-track steps.
3. Every track of the installed torcs-data (``kerb.torcs.bridge.find_torcs().tracks()``) read
   with ``Track.load``: whether it imports, its category and centreline length.

Run: ``.venv/bin/python benchmarks/expert_laps.py``; writes
``benchmarks/results/expert_laps.json`` (with ``provenance``). Under a minute.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from kerb.agents.experts import PController, PControllerConfig
from kerb.apps.protocol import held_out_tracks
from kerb.apps.provenance import finish, provenance
from kerb.envs.driving_env import DrivingEnv
from kerb.fileio import atomic_write_text
from kerb.sim.layouts import builtin_names
from kerb.sim.track import Track
from kerb.train.rollout import drive, expert_drive

KEEP = (
    "laps", "lap_times_s", "off_track", "off_track_steps", "mean_speed_kmh", "max_speed_kmh",
    "mean_abs_track_pos", "steer_jerk", "steps", "collisions", "collision_events",
)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--laps", type=int, default=3)
    parser.add_argument("--speed-limit", type=float, default=90.0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    prov = provenance()
    tracks = builtin_names() + [t for t in held_out_tracks() if t not in builtin_names()]
    drives: dict[str, Any] = {}
    for track in tracks:
        summary, _ = expert_drive(track, args.laps, args.speed_limit, None)
        drives[track] = {k: summary.get(k) for k in KEEP}
        print(track, json.dumps(drives[track]), flush=True)
    env = DrivingEnv(
        track="training",
        start="start_line",
        max_laps=1,
        max_steps=20000,
        speed_limit_kmh=args.speed_limit,
        num_opponents=5,
    )
    expert = PController(PControllerConfig(speed_limit_kmh=args.speed_limit))
    try:
        rec = drive(
            env, lambda _o, e: expert.act(e.scr_sensors()), speed_limit_kmh=args.speed_limit
        )
    finally:
        env.close()
    traffic = {k: rec.summary().get(k) for k in KEEP}
    print("traffic", json.dumps(traffic), flush=True)
    torcs_tracks: dict[str, Any] = {}
    try:
        from kerb.torcs.bridge import find_torcs

        installed = find_torcs().tracks()
    except Exception as err:  # noqa: BLE001
        installed = {}
        torcs_tracks["error"] = f"{type(err).__name__}: {err}"
    for name, category in sorted(installed.items()):
        try:
            length = round(Track.load(name).length, 2)
            torcs_tracks[name] = {"category": category, "imports": True, "length_m": length}
        except Exception as err:  # noqa: BLE001
            torcs_tracks[name] = {"category": category, "imports": False, "error": str(err)}
    ok = sum(1 for v in torcs_tracks.values() if isinstance(v, dict) and v.get("imports"))
    print(f"torcs-data: {ok} of {len(installed)} tracks import", flush=True)
    result = {
        "controller": f"PController, {args.speed_limit:g} km/h limit, from the start line",
        "laps_asked": args.laps,
        "drives": drives,
        "traffic_training_5_opponents_1_lap": traffic,
        "builtin_tracks": builtin_names(),
        "torcs_tracks_installed": len(installed),
        "torcs_tracks_importing": ok,
        "torcs_tracks": torcs_tracks,
        "provenance": finish(prov),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "expert_laps.json", json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
