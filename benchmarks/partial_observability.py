"""Partial observability: DRQN (LSTM) against DQN, both with one frame, on the flickering
lane-keeping POMDP (``kerb/LaneKeepingFlicker-v0``: each observation is blanked to zeros with
probability 0.5), as DRQN against DQN on Flickering Pong (Hausknecht and Stone 2015).

Per seed, each algorithm trains for the same number of env steps on procedural circuits (the
demo's training env, tiled actions), keeps the checkpoint that drives best on the validation
layout, and is scored on the held-out tracks (``test`` and g-track-1) over ``--episodes``
evaluation episodes each (every episode blanks other steps): the score is the mean number of
laps completed out of 3. Seeds are compared with bootstrap confidence intervals and Welch's
t-test (:mod:`kerb.apps.experiments.stats`).

Run: ``.venv/bin/python benchmarks/partial_observability.py --seeds 5 --steps 400000``
(about 2 x seeds x 6 minutes on 2 cores). Writes
``benchmarks/results/partial_observability_<steps>steps_seeds<A>-<B>.json``.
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
from kerb.apps.experiments.stats import compare, mean_ci
from kerb.apps.protocol import TRAINING_ENV, VALIDATION_TRACK, held_out_tracks
from kerb.apps.provenance import finish, provenance
from kerb.fileio import atomic_write_text
from kerb.train.config import make_train_config
from kerb.train.evaluate import evaluate
from kerb.train.loop import train

ENV_ID = "kerb/LaneKeepingFlicker-v0"
ALGOS = ("drqn", "dqn")


def flicker_env() -> dict[str, Any]:
    """The demo's training env without the pedal axis (tiled actions keep throttle and brake
    apart); the env id adds the blanking."""
    return {k: v for k, v in TRAINING_ENV.items() if k != "pedal"}


def run(algo: str, seed: int, steps: int, episodes: int, out: Path) -> dict[str, Any]:
    """Train ``algo`` for ``steps`` env steps; its best checkpoint on every held-out track."""
    fields = {
        "steps": steps,
        "seed": seed,
        "num_envs": 8,
        "eval_every": 50_000,
        "eval_track": VALIDATION_TRACK,
        "keep_best": True,
    }
    cfg = make_train_config(algo, ENV_ID, fields, flicker_env())
    t0 = time.perf_counter()
    summary = train(cfg, {}, out, progress=False)
    wall = time.perf_counter() - t0
    if summary["interrupted"]:
        raise SystemExit(f"{algo} seed {seed} was interrupted by {summary['interrupted']}")
    evals = {
        t: evaluate(out, ENV_ID, t, episodes=episodes, seed=1000, max_laps=3, checkpoint="best")
        for t in held_out_tracks()
    }
    laps = [lap for e in evals.values() for lap in e["laps_completed"]]
    return {
        "steps": summary["steps"],
        "wall_time_s": round(wall, 1),
        "steps_per_s": summary["steps_per_s"],
        "score_laps": float(np.mean(laps)),
        "eval": {
            t: {
                k: e[k]
                for k in (
                    "laps_completed",
                    "off_track_rate",
                    "mean_speed_kmh",
                    "mean_abs_track_pos",
                    "mean_return",
                )
            }  # fmt: skip
            for t, e in evals.items()
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=400_000)
    parser.add_argument("--episodes", type=int, default=5, help="per held-out track")
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--keep-runs", type=Path, default=None)
    parser.add_argument(
        "--combine", nargs="+", type=Path, default=None,
        help="merge result files of the same budget (seeds run in parallel) instead of training",
    )  # fmt: skip
    args = parser.parse_args()
    prov = provenance()
    runs: dict[str, list[dict[str, Any]]] = {a: [] for a in args.algos}
    if args.combine:
        for path in args.combine:
            part = json.loads(path.read_text())
            if part["steps"] != args.steps:
                raise SystemExit(f"{path}: budget {part['steps']} steps, not {args.steps}")
            for algo, rows in part["runs"].items():
                runs.setdefault(algo, []).extend(rows)
        seeds = sorted({r["seed"] for rows in runs.values() for r in rows})
    else:
        seeds = list(range(args.first_seed, args.first_seed + args.seeds))
        with tempfile.TemporaryDirectory() as tmp:
            root = args.keep_runs or Path(tmp)
            for seed in seeds:
                for algo in args.algos:
                    row = run(algo, seed, args.steps, args.episodes, root / f"{algo}_seed{seed}")
                    runs[algo].append({"seed": seed, **row})
                    line = {"algo": algo, "seed": seed, "score_laps": row["score_laps"]}
                    print(json.dumps({**line, "wall_time_s": row["wall_time_s"]}), flush=True)
    scores = {a: [r["score_laps"] for r in rows] for a, rows in runs.items()}
    result: dict[str, Any] = {
        "env_id": ENV_ID,
        "train_env": flicker_env(),
        "steps": args.steps,
        "seeds": seeds,
        "held_out_tracks": held_out_tracks(),
        "episodes_per_track": args.episodes,
        "score": "mean laps completed out of 3 over held-out tracks and episodes",
        "per_algo": {a: mean_ci(s) if len(s) > 1 else {"values": s} for a, s in scores.items()},
        "runs": runs,
    }
    if set(args.algos) == set(ALGOS) and len(seeds) > 1:
        result["drqn_vs_dqn"] = compare(scores["drqn"], scores["dqn"])
    args.out.mkdir(parents=True, exist_ok=True)
    result["provenance"] = finish(prov)
    name = f"partial_observability_{args.steps}steps_seeds{seeds[0]}-{seeds[-1]}.json"
    atomic_write_text(args.out / name, json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result.items() if k != "runs"}, indent=2))


if __name__ == "__main__":
    main()
