"""The learnt traffic driver: ``kerb train --env kerb/Traffic-v0 --out DIR --seed S`` with its
tuned default and nothing else, judged among traffic and on the empty road.

For each seed: train (the recommended algorithm of ``kerb/Traffic-v0`` and its budget), then
``kerb eval DIR --track T --json`` on every held-out track among the 5 opponents of the
run's env (target speeds in 54-72 km/h, 60-80% of the 90 km/h limit), and the same policy on
the same tracks with no opponent (``num_opponents=0``, the opponents sensor then reads empty
road) for the speed comparison. The target of the traffic issue: every drive 3 laps and never
off the road; at most 0.05 contacts (``collision_events``) per km over all drives, a drive
that stands still counting as failed; the mean speed among traffic within 10% of the same
policy's on the empty road; at most 30 minutes of training per seed on 2 cores. Writes
``benchmarks/results/traffic_driver_<algo>_seeds<a>-<b>.json``.

Run: ``.venv/bin/python benchmarks/traffic_driver.py [--seeds 5]``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

from ppo_time_to_drive import eval_held_out, kerb_cli, write_result

from kerb.apps import defaults
from kerb.apps.protocol import held_out_tracks
from kerb.apps.provenance import Timer, finish, provenance
from kerb.train.evaluate import evaluate

ENV_ID = "kerb/Traffic-v0"
KEYS = (
    "laps_mean", "off_track_rate", "mean_speed_kmh", "max_speed_kmh", "distance_km",
    "collision_events", "collision_events_per_km", "overtakes_per_lap", "positions_gained",
    "headway_below_1s_share", "checkpoint_step",
)  # fmt: skip


def one_seed(seed: int, root: Path) -> dict[str, Any]:
    out = root / f"seed{seed}"
    with Timer() as wall:
        summary = kerb_cli("train", "--env", ENV_ID, "--out", str(out), "--seed", str(seed),
                           "--no-progress", "--json")  # fmt: skip
    traffic = eval_held_out(out, KEYS)
    empty = {}
    for track in traffic:
        alone = evaluate(out, track=track, checkpoint="auto",
                         env_kwargs={**_env_options(out), "num_opponents": 0})  # fmt: skip
        empty[track] = {k: alone[k] for k in ("laps_mean", "off_track_rate", "mean_speed_kmh")}
    drives = all(e["laps_mean"] >= 3 and e["off_track_rate"] == 0 for e in traffic.values())
    return {
        "seed": seed,
        "command": f"kerb train --env {ENV_ID} --out DIR --seed {seed}",
        "wall_time_s": wall.wall_time_s,
        "train_wall_time_s": summary["wall_time_s"],
        "steps": summary["steps"],
        "traffic": traffic,
        "empty_road": empty,
        "drives_3_laps_both": drives,
    }


def _env_options(run_dir: Path) -> dict[str, Any]:
    from kerb.train.config import read_run_config

    return read_run_config(run_dir).train.env_options


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=5)
    args = parser.parse_args()
    prov = provenance()
    algo = defaults.recommended(ENV_ID)
    runs = []
    with tempfile.TemporaryDirectory(prefix="kerb-traffic-") as tmp:
        for seed in range(args.seeds):
            runs.append(one_seed(seed, Path(tmp)))
            r = runs[-1]
            print(f"seed {seed}: {r['train_wall_time_s']:.0f} s; " + "; ".join(
                f"{t} {e['laps_mean']:.0f} laps, off {e['off_track_rate']:.2f}, "
                f"{e['mean_speed_kmh']:.1f} km/h "
                f"(alone {r['empty_road'][t]['mean_speed_kmh']:.1f}), "
                f"{e['collision_events']} contacts, {e['overtakes_per_lap']} overtakes/lap"
                for t, e in r["traffic"].items()), flush=True)  # fmt: skip
    drives = [e for r in runs for e in r["traffic"].values()]
    km = sum(e["distance_km"] for e in drives)
    contacts = sum(e["collision_events"] for e in drives)
    ratios = [
        r["traffic"][t]["mean_speed_kmh"] / r["empty_road"][t]["mean_speed_kmh"]
        for r in runs
        for t in r["traffic"]
        if r["empty_road"][t]["mean_speed_kmh"] > 0
    ]
    result = {
        "benchmark": "traffic_driver",
        "env_id": ENV_ID,
        "algo": algo,
        "tracks": list(held_out_tracks()),
        "target": "every drive 3 laps on the road; <= 0.05 contacts per km over all drives; "
        "mean speed in traffic within 10% of the same policy's on the empty road; <= 30 min "
        "of training per seed",
        "seeds_driving": sum(r["drives_3_laps_both"] for r in runs),
        "drives_standing_still": sum(e["distance_km"] <= 0 for e in drives),
        "distance_km": round(km, 3),
        "contacts": contacts,
        "contacts_per_km": round(contacts / km, 4) if km > 0 else None,
        "speed_in_traffic_over_empty_road": {
            "min": round(min(ratios), 4) if ratios else None,
            "mean": round(sum(ratios) / len(ratios), 4) if ratios else None,
        },
        "max_train_wall_time_s": max(r["train_wall_time_s"] for r in runs),
        "runs": runs,
        "provenance": finish(prov),
    }
    write_result(f"traffic_driver_{algo}_seeds0-{args.seeds - 1}.json", result)


if __name__ == "__main__":
    main()
