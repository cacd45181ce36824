"""Apprenticeship learning: the paper's epsilon schedule (DAgger) against behaviour cloning from
the same number of expert labels.

Per seed, both train on procedural circuits (a new one every 500 vector steps) with the
P-controller demonstrator keeping a 90 km/h limit: ``rounds`` rounds of ``round_steps`` env
transitions, every visited state labelled by the demonstrator. DAgger lowers epsilon (the
probability that the demonstrator acts) from 1 to 0, so its last round is driven by the network
alone; BC lets the demonstrator drive every round. The final networks then drive 3 laps of each
held-out track (``test``, g-track-1) alone, from the start line.

Run: ``.venv/bin/python benchmarks/apprenticeship.py --seeds 3``. Writes
``benchmarks/results/apprenticeship_<labels>labels_seeds<A>-<B>.json``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import kerb  # noqa: F401  (registers the env ids)
from kerb.apps.protocol import held_out_tracks
from kerb.apps.provenance import finish, provenance
from kerb.fileio import atomic_write_text
from kerb.train.config import make_train_config
from kerb.train.evaluate import evaluate
from kerb.train.loop import train

ENV_ID = "kerb/LaneKeeping-v0"
SPEED_LIMIT_KMH = 90.0
TRAIN_ENV: dict[str, Any] = {
    "track": "random",
    "new_track_every": 500,
    "pedal": True,
    "speed_limit_kmh": SPEED_LIMIT_KMH,
}


def run(algo: str, seed: int, rounds: int, round_steps: int, out: Path) -> dict[str, Any]:
    """Train ``algo`` (dagger or bc) and drive its network on every held-out track."""
    fields = {"steps": rounds * round_steps, "seed": seed, "num_envs": 8, "eval_every": 0}
    cfg = make_train_config(algo, ENV_ID, fields, TRAIN_ENV)
    overrides = {"rounds": str(rounds), "round_steps": str(round_steps)}
    t0 = time.perf_counter()
    summary = train(cfg, overrides, out, progress=False)
    wall = time.perf_counter() - t0
    rounds_log = [
        {
            k: m[k]
            for k in (
                "charts/round",
                "charts/epsilon",
                "charts/expert_share",
                "charts/labels",
                "losses/bc_val",
            )
        }  # fmt: skip
        for m in _metrics(out)
        if "losses/bc_val" in m
    ]
    evals = {}
    for track in held_out_tracks():
        e = evaluate(out, ENV_ID, track, episodes=1, seed=0, max_laps=3)
        rec = e["per_episode"][0]
        evals[track] = {
            "laps": rec["laps"],
            "off_track": rec["off_track"],
            "mean_speed_kmh": e["mean_speed_kmh"],
            "max_speed_kmh": e["max_speed_kmh"],
            "within_5pct_of_limit": e["max_speed_kmh"] <= 1.05 * SPEED_LIMIT_KMH,
            "mean_abs_track_pos": e["mean_abs_track_pos"],
            "steer_jerk": e["steer_jerk"],
        }
    return {
        "steps": summary["steps"],
        "wall_time_s": round(wall, 1),
        "labels": rounds * round_steps,
        "rounds": rounds_log,
        "eval": evals,
    }


def _metrics(run_dir: Path) -> list[dict[str, Any]]:
    from kerb.train.logger import read_metrics

    return list(read_metrics(run_dir))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--round-steps", type=int, default=20_000)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--keep-runs", type=Path, default=None)
    args = parser.parse_args()
    prov = provenance()
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    runs: dict[str, list[dict[str, Any]]] = {"dagger": [], "bc": []}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep_runs or Path(tmp)
        for seed in seeds:
            for algo in runs:
                row = run(algo, seed, args.rounds, args.round_steps, root / f"{algo}_seed{seed}")
                runs[algo].append({"seed": seed, **row})
                laps = {t: e["laps"] for t, e in row["eval"].items()}
                print(json.dumps({"algo": algo, "seed": seed, "laps": laps}), flush=True)
    summary = {
        algo: {
            "seeds_lapping_all_held_out_tracks": int(
                sum(
                    all(e["laps"] >= 3 and not e["off_track"] for e in r["eval"].values())
                    for r in rows
                )  # fmt: skip
            ),
            "mean_laps": float(np.mean([e["laps"] for r in rows for e in r["eval"].values()])),
        }
        for algo, rows in runs.items()
    }
    result = {
        "env_id": ENV_ID,
        "train_env": TRAIN_ENV,
        "speed_limit_kmh": SPEED_LIMIT_KMH,
        "rounds": args.rounds,
        "round_steps": args.round_steps,
        "seeds": seeds,
        "held_out_tracks": held_out_tracks(),
        "summary": summary,
        "runs": runs,
        "provenance": finish(prov),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    labels = args.rounds * args.round_steps
    name = f"apprenticeship_{labels}labels_seeds{seeds[0]}-{seeds[-1]}.json"
    atomic_write_text(args.out / name, json.dumps(result, indent=2))
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
