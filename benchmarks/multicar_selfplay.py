"""Self-play on kerb/MultiCar-v0: one shared policy trained at the wheel of 8 cars per track,
then evaluated with all 8 cars together on each held-out track.

For each seed: ``kerb train --env kerb/MultiCar-v0 --out DIR --seed S`` (the tuned default of
the recommended algorithm, or ``--algo A``'s), then ``kerb eval DIR --track T --json`` (the 8
cars on the start grid, 3 laps, cars that leave the road removed). The target of the traffic
issue: every car 3 laps, none off the road, at most 0.1 contacts per km over all cars, 5 of 5
seeds, at most 30 minutes of training per seed. Writes
``benchmarks/results/multicar_selfplay_<algo>_seeds<a>-<b>.json``.

Run: ``.venv/bin/python benchmarks/multicar_selfplay.py [--seeds 5] [--algo A]``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

from ppo_time_to_drive import eval_held_out, kerb_cli, train_fields, write_result

from kerb.apps import defaults
from kerb.apps.protocol import held_out_tracks
from kerb.apps.provenance import Timer, finish, provenance

ENV_ID = "kerb/MultiCar-v0"
KEYS = (
    "cars", "cars_lapping", "laps_completed", "off_track_rate", "mean_speed_kmh",
    "max_speed_kmh", "distance_km", "collision_events", "collision_events_per_km",
    "checkpoint_step",
)  # fmt: skip


def one_seed(seed: int, root: Path, algo: str) -> dict[str, Any]:
    out = root / f"seed{seed}"
    with Timer() as wall:
        summary = kerb_cli("train", "--algo", algo, "--env", ENV_ID, "--out", str(out),
                           "--seed", str(seed), "--no-progress", "--json")  # fmt: skip
    evals = eval_held_out(out, KEYS)
    return {
        "seed": seed,
        "command": f"kerb train --algo {algo} --env {ENV_ID} --out DIR --seed {seed}",
        **train_fields(summary, wall.wall_time_s),
        "eval": evals,
        "every_car_laps_both": all(e["cars_lapping"] == e["cars"] for e in evals.values()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--algo", default=None, help="default: the recommended algorithm")
    args = parser.parse_args()
    algo = args.algo or defaults.recommended(ENV_ID)
    prov = provenance()
    runs = []
    with tempfile.TemporaryDirectory(prefix="kerb-multicar-") as tmp:
        for seed in range(args.seeds):
            runs.append(one_seed(seed, Path(tmp), algo))
            r = runs[-1]
            print(f"seed {seed}: {r['steps']:,} steps in {r['train_wall_time_s']:.0f} s; " +
                  "; ".join(f"{t} {e['cars_lapping']} of {e['cars']} cars lap, "
                            f"{e['collision_events']} contacts, {e['mean_speed_kmh']:.1f} km/h"
                            for t, e in r["eval"].items()), flush=True)  # fmt: skip
    evals = [e for r in runs for e in r["eval"].values()]
    km = sum(e["distance_km"] for e in evals)
    contacts = sum(e["collision_events"] for e in evals)
    result = {
        "benchmark": "multicar_selfplay",
        "env_id": ENV_ID,
        "algo": algo,
        "tracks": list(held_out_tracks()),
        "target": "every car 3 laps of both held-out tracks, none off the road, <= 0.1 contacts "
        "per km over all cars, every seed, <= 30 min of training per seed",
        "seeds_every_car_lapping": sum(r["every_car_laps_both"] for r in runs),
        "cars_lapping": sum(e["cars_lapping"] for e in evals),
        "car_drives": sum(e["cars"] for e in evals),
        "distance_km": round(km, 3),
        "contacts": contacts,
        "contacts_per_km": round(contacts / km, 4) if km > 0 else None,
        "max_train_wall_time_s": max(r["train_wall_time_s"] for r in runs),
        "runs": runs,
        "provenance": finish(prov),
    }
    write_result(f"multicar_selfplay_{algo}_seeds0-{args.seeds - 1}.json", result)


if __name__ == "__main__":
    main()
