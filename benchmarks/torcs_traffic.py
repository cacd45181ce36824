"""The learnt traffic driver in real TORCS among 4 slower SCR cars.

For each seed: ``kerb train --env kerb/Traffic-v0 --out DIR --seed S`` (the tuned default and
nothing else, trained only in kerb's simulator), then ``kerb torcs race --policy DIR --laps 3
--opponents pcontroller:4 --seed S --json`` on g-track-1: the learnt car starts last on the
grid behind 4 P-controllers holding lanes at +-W/4 with speed limits drawn in 60-80% of its
90 km/h limit.
The target of the traffic issue: 3 laps, never off the road, TORCS's damage at 0 for every car.
Writes ``benchmarks/results/torcs_traffic_seeds<a>-<b>.json``.

Run: ``.venv/bin/python benchmarks/torcs_traffic.py [--seeds 5] [--keep DIR]``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

from ppo_time_to_drive import kerb_cli, write_result

from kerb.apps.provenance import Timer, finish, provenance
from kerb.torcs import bridge

ENV_ID = "kerb/Traffic-v0"
TRACK = "g-track-1"


def one_seed(seed: int, root: Path, port: int) -> dict[str, Any]:
    out = root / f"seed{seed}"
    with Timer() as wall:
        if not (out / "checkpoints" / "latest").is_file():
            kerb_cli("train", "--env", ENV_ID, "--out", str(out), "--seed", str(seed),
                     "--no-progress", "--json")  # fmt: skip
        race = kerb_cli("torcs", "race", "--policy", str(out), "--track", TRACK, "--laps", "3",
                        "--opponents", "pcontroller:4", "--seed", str(seed), "--port", str(port),
                        "--json")  # fmt: skip
    learnt = race["cars"][0]
    return {
        "seed": seed,
        "commands": [
            f"kerb train --env {ENV_ID} --out DIR --seed {seed}",
            f"kerb torcs race --policy DIR --track {TRACK} --laps 3 --opponents pcontroller:4 "
            f"--seed {seed} --json",
        ],
        "wall_time_s": wall.wall_time_s,
        "race": race,
        "met": bool(
            learnt["laps"] >= 3 and learnt["off_track_steps"] == 0 and race["every_car_undamaged"]
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--port", type=int, default=3201)
    parser.add_argument("--keep", type=Path, default=None, help="keep (and reuse) the run dirs")
    args = parser.parse_args()
    bridge.find_torcs()
    prov = provenance()
    runs = []
    with tempfile.TemporaryDirectory(prefix="kerb-torcs-traffic-") as tmp:
        root = args.keep or Path(tmp)
        for seed in range(args.seeds):
            runs.append(one_seed(seed, root, args.port))
            learnt = runs[-1]["race"]["cars"][0]
            print(f"seed {seed}: {learnt['laps']} laps {learnt['lap_times_s']}, "
                  f"{learnt['mean_speed_kmh']} km/h, damage "
                  f"{[c['damage'] for c in runs[-1]['race']['cars']]}, "
                  f"position {learnt['race_pos_start']} -> {learnt['race_pos_end']}",
                  flush=True)  # fmt: skip
    cars = [c for r in runs for c in r["race"]["cars"]]
    result = {
        "benchmark": "torcs_traffic",
        "env_id": ENV_ID,
        "track": TRACK,
        "target": "the learnt car drives 3 laps of g-track-1 in real TORCS among 4 slower SCR "
        "P-controllers (60-80% of its limit), never off the road, TORCS's damage 0 for every car",
        "seeds_met": sum(r["met"] for r in runs),
        "seeds": len(runs),
        "cars_damaged": sum(c["damage"] > 0 for c in cars),
        "learnt_laps": [r["race"]["cars"][0]["laps"] for r in runs],
        "learnt_overtakes": [r["race"]["cars"][0]["overtakes"] for r in runs],
        "learnt_mean_speed_kmh": [r["race"]["cars"][0]["mean_speed_kmh"] for r in runs],
        "learnt_nearest_opponent_m": [r["race"]["cars"][0]["nearest_opponent_m"] for r in runs],
        "runs": runs,
        "provenance": finish(prov),
    }
    write_result(f"torcs_traffic_seeds0-{args.seeds - 1}.json", result)


if __name__ == "__main__":
    main()
