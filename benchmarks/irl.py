"""IRL (Abbeel and Ng 2004, projection method) over DDAC: the margin per iteration, the weights
learnt, and how every iteration's policy drives the held-out tracks.

``kerb.train.irl_driver.irl_train`` runs (or continues) the IRL loop into ``--run``: a run
directory of an earlier, shorter IRL run is continued, its finished iterations reused (training
is deterministic per seed, so they are the iterations a longer run would have made). Each
iteration's DDAC policy then drives 3 laps of each held-out track from the start line, next to
the demonstrator (the P-controller at the same speed limit).

Run: ``.venv/bin/python benchmarks/irl.py --run DIR --iterations 6`` (about 5 minutes per
iteration on one core). Writes ``benchmarks/results/irl_<N>iterations_<steps>steps.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

import kerb  # noqa: F401  (registers the env ids)
from kerb.apps.protocol import TRAINING_ENV, held_out_tracks
from kerb.apps.provenance import finish, provenance
from kerb.fileio import atomic_write_text
from kerb.train.config import make_train_config
from kerb.train.evaluate import evaluate
from kerb.train.irl_driver import (
    WARM_STARTS,
    IRLConfig,
    irl_train,
    reward_weights,
    train_to_end,
)
from kerb.train.rollout import expert_drive

ENV_ID = "kerb/LaneKeeping-v0"
TRAIN_ENV = {k: v for k, v in TRAINING_ENV.items() if k != "reward_weights"}
"""The demo's env without its reward: IRL supplies the reward weights."""


DRIVE_KEYS = ("laps", "off_track", "mean_speed_kmh", "max_speed_kmh", "mean_abs_track_pos")


def _drive(run_dir: str, track: str) -> dict[str, Any]:
    ev = evaluate(run_dir, ENV_ID, track, episodes=1, seed=0, max_laps=3)
    rec = ev["per_episode"][0]
    return {k: rec[k] for k in DRIVE_KEYS}


def _reward_check(args: argparse.Namespace, log: dict[str, Any], tracks: list[str]) -> dict:
    """A fresh DDAC trained on the weights whose policy came nearest the demonstrator (no warm
    start, so it learns nothing of the demonstrator but that reward), and how it drives the
    held-out tracks."""
    best = log["closest_iteration"]
    w = np.asarray(log["iterations"][best]["weights"])
    run_dir = args.run / "reward_check"
    env = {**TRAIN_ENV, "reward_weights": reward_weights(w)}
    fields = {"steps": args.check_steps, "seed": args.seed, "num_envs": 8, "eval_every": 0}
    train_to_end(make_train_config("ddac", ENV_ID, fields, env), {}, run_dir, progress=False)
    return {
        "iteration": best,
        "weights": dict(zip(log["features"], w.tolist(), strict=True)),
        "steps": args.check_steps,
        "held_out": {t: _drive(str(run_dir), t) for t in tracks},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--run", type=Path, required=True, help="IRL run directory (continued)")
    parser.add_argument("--iterations", type=int, default=6)
    parser.add_argument("--iteration-steps", type=int, default=200_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--warm-start", choices=WARM_STARTS, default="clone", help="IRLConfig.warm_start"
    )
    parser.add_argument(
        "--check-steps",
        type=int,
        default=0,
        help="then train a fresh DDAC (no warm start) this many steps on the weights of the "
        "policy nearest the demonstrator into RUN/reward_check and drive it (0: skip)",
    )
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    fields = {"steps": 1, "seed": args.seed, "num_envs": 8, "eval_every": 0}
    cfg = make_train_config("irl", ENV_ID, fields, TRAIN_ENV)
    irl = IRLConfig(
        iterations=args.iterations, iteration_steps=args.iteration_steps, warm_start=args.warm_start
    )
    prov = provenance()
    t0 = time.perf_counter()
    log = irl_train(cfg, irl, args.run, progress=False)
    wall = time.perf_counter() - t0
    limit = float(TRAIN_ENV["speed_limit_kmh"])
    tracks = held_out_tracks()
    expert = {}
    for track in tracks:
        summary, _ = expert_drive(track, 3, limit, None)
        expert[track] = {k: summary[k] for k in DRIVE_KEYS}
    iterations = []
    for i, it in enumerate(log["iterations"]):
        iterations.append(
            {
                "iteration": i,
                "weights": dict(zip(log["features"], it["weights"], strict=True)),
                "distance_to_expert": it["distance_to_expert"],
                "warm_start_from": it["warm_start_from"],
                "value": float(np.dot(it["weights"], it["mu"])),
                "expert_value": float(np.dot(it["weights"], log["mu_expert"])),
                "held_out": {t: _drive(it["run_dir"], t) for t in tracks},
            }
        )
    extra: dict[str, Any] = {}
    if "clone_run_dir" in log:
        extra["clone_held_out"] = {t: _drive(log["clone_run_dir"], t) for t in tracks}
    if args.check_steps:
        extra["reward_check"] = _reward_check(args, log, tracks)
    result = {
        "env_id": ENV_ID,
        "train_env": TRAIN_ENV,
        "irl": {"iterations": irl.iterations, "iteration_steps": irl.iteration_steps,
                "tolerance": irl.tolerance, "gamma": irl.gamma, "tracks": list(irl.tracks),
                "warm_start": irl.warm_start, "actor_warmup": irl.actor_warmup},
        "wall_time_s_this_session": round(wall, 1),
        "features": log["features"],
        "mu_expert": log["mu_expert"],
        "margins": log["margins"],
        "converged": log["converged"],
        "stalled": log["stalled"],
        "mixture": log["mixture"],
        "closest_iteration": log["closest_iteration"],
        "expert_held_out": expert,
        "iterations": iterations,
        **extra,
        "provenance": finish(prov),
    }  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    warm = {"none": "", "nearest": "_warm", "clone": "_clone"}[args.warm_start]
    name = f"irl_{args.iterations}iterations_{args.iteration_steps // 1000}ksteps{warm}.json"
    atomic_write_text(args.out / name, json.dumps(result, indent=2))
    keys = ("margins", "converged", "stalled", "closest_iteration")
    print(json.dumps({k: result[k] for k in keys}))


if __name__ == "__main__":
    main()
