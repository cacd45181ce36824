"""Simulator throughput: one env through Gymnasium, and batched worlds of growing size.

Every step computes the full SCR sensor set (19 rangefinders, 5 focus rays, 36 opponent sectors
and the scalars). Run: ``.venv/bin/python benchmarks/sim_throughput.py [--seconds S]
[--repeats R] [--name NAME]``; writes ``benchmarks/results/NAME`` (default
``sim_throughput.json``) with the provenance of the run (``kerb.apps.provenance``) and prints
a table.
With ``--repeats R`` every case is measured R times in turn; the file keeps each repeat
(``repeats``) and, at the top level, the median of each case.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import kerb  # noqa: F401  (registers the env ids)
from kerb.apps.bench import bench_batched, bench_single_env
from kerb.apps.provenance import finish, provenance, wait_for_quiet
from kerb.fileio import atomic_write_text
from kerb.sim.layouts import DEFAULT_TRACK
from kerb.sim.track import Track
from kerb.sim.world import World


def traffic_world(seconds: float, track: str, groups: int, cars_per_group: int) -> dict:
    """Car-steps/s of a world with groups of several cars (opponent sensing and collisions)."""
    world = World(Track.load(track), num_groups=groups, cars_per_group=cars_per_group, seed=0)
    rng = np.random.default_rng(0)
    n = world.num_cars
    base = rng.uniform(0, world.track.length, groups).repeat(cars_per_group)
    offsets = np.tile(np.arange(cars_per_group) * 15.0, groups)
    world.place(np.arange(n), base + offsets, rng.uniform(-3, 3, n), rng.uniform(15, 30, n))
    actions = np.zeros((n, 5))
    actions[:, 1] = 0.4
    world.step(actions)
    steps = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(20):
            world.step(actions)
        steps += 20
    dt = time.perf_counter() - start
    return {"groups": groups, "cars_per_group": cars_per_group, "car_steps_per_s": steps * n / dt}


def measure(seconds: float, track: str) -> dict:
    """One pass over every case."""
    return {
        "single_env": {
            env_id: bench_single_env(seconds, track, env_id)["single_env_steps_per_s"]
            for env_id in ("kerb/LaneKeeping-v0", "kerb/LaneKeepingPixels-v0", "kerb/Traffic-v0")
        },
        "batched": [bench_batched(seconds, track, n) for n in (1, 64, 256, 1024, 4096, 16384)],
        "traffic": [traffic_world(seconds, track, 1024, 6)],
    }


def median_of(repeats: list[dict]) -> dict:
    """The per-case median over ``repeats`` (each a :func:`measure`), same layout."""
    first = repeats[0]
    med = {
        "single_env": {
            k: float(np.median([r["single_env"][k] for r in repeats])) for k in first["single_env"]
        },
        "batched": [],
        "traffic": [],
    }
    for i, row in enumerate(first["batched"]):
        med["batched"].append(
            {
                k: float(np.median([r["batched"][i][k] for r in repeats])) if k != "num_envs" else v
                for k, v in row.items()
            }
        )
    for i, row in enumerate(first["traffic"]):
        med["traffic"].append(
            {**row, "car_steps_per_s": float(np.median([r["traffic"][i]["car_steps_per_s"]
                                                        for r in repeats]))}
        )  # fmt: skip
    return med


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--track", default=DEFAULT_TRACK)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--name", default="sim_throughput.json", help="result file name")
    parser.add_argument(
        "--wait-quiet", type=float, default=0.0,
        help="first wait up to this many seconds for the 1-minute load to drop below 1.0",
    )  # fmt: skip
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    quiet = wait_for_quiet(timeout_s=args.wait_quiet) if args.wait_quiet > 0 else None
    prov = provenance()
    repeats = [measure(args.seconds, args.track) for _ in range(args.repeats)]
    result: dict = {"track": args.track, "seconds_per_case": args.seconds}
    result.update(median_of(repeats) if args.repeats > 1 else repeats[0])
    if args.repeats > 1:
        result["repeats"] = repeats
    print(f"{'case':<44}{'steps/s':>16}")
    for env_id, sps in result["single_env"].items():
        print(f"{'one env, gymnasium.make: ' + env_id:<44}{sps:>16,.0f}")
    for row in result["batched"]:
        label = f"batched world, {row['num_envs']} cars (car-steps/s)"
        print(f"{label:<44}{row['batched_car_steps_per_s']:>16,.0f}")
    for row in result["traffic"]:
        label = f"traffic world, {row['groups']} x {row['cars_per_group']} cars (car-steps/s)"
        print(f"{label:<44}{row['car_steps_per_s']:>16,.0f}")
    if quiet is not None:
        result["waited_for_quiet"] = quiet
    result["provenance"] = finish(prov)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / args.name, json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
