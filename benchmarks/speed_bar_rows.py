"""How many rows of speed bar a pixel student needs to read its speed: the CNN of ``net=cnn``
fit to the P-controller's actions on the same states, with the bar drawn over 2 or 6 rows.

A 64 x 64 ego view shows no speed; the demonstrator's pedal is 0.1 x (target - speed) clipped to
[-1, 1], so a student that cannot read the bar cannot keep the limit. The states: 32 cars on
procedural circuits (a new one every 500 steps, 90 km/h limit, one pedal axis) driven by the
P-controller with Gaussian noise (sigma 0.15) on its actions, seeded; the first 90% of every
variant's fit is its training split, the rest (the same states for all) its validation. For each
variant: the validation error per action dimension and the pedal's by speed band.
Writes ``benchmarks/results/speed_bar_rows.json``.

Run: ``.venv/bin/python benchmarks/speed_bar_rows.py [--steps 1000] [--epochs 6]
[--rows 2 6]``.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from ppo_time_to_drive import write_result

import kerb
from kerb.agents.dagger import DAggerAgent, DAggerConfig, expert_source
from kerb.agents.imitation import BCConfig, train_regression
from kerb.apps.provenance import Timer, finish, provenance
from kerb.envs.core import COL, SPEED_BAR_FULL_KMH, draw_speed_bar

ENV = {"track": "random", "new_track_every": 500, "pedal": True, "speed_limit_kmh": 90.0}
NUM_ENVS = 32
NOISE = 0.15


def collect(steps: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(images without a bar (N, 64, 64, 3), labels (N, 2), speeds (N,) [km/h])."""
    venv = kerb.make_vec("kerb/LaneKeepingPixels-v0", NUM_ENVS, **ENV)
    expert = expert_source("pcontroller", venv)
    obs, _ = venv.reset(seed=seed)
    rng = np.random.default_rng(seed)
    images, labels, speeds = [], [], []
    for _ in range(steps):
        action = expert()
        images.append(obs)
        labels.append(action)
        speeds.append(venv.scr_sensors()[:, COL["speedX"]].copy())
        noisy = action + rng.normal(0.0, NOISE, action.shape).astype(np.float32)
        obs, *_ = venv.step(np.clip(noisy, -1.0, 1.0))
    return np.concatenate(images), np.concatenate(labels), np.concatenate(speeds)


def fit(
    images: np.ndarray, labels: np.ndarray, speeds: np.ndarray, rows: int, epochs: int, seed: int
) -> dict:
    """Fit a fresh ``net=cnn`` student to the states with a bar of ``rows`` rows drawn."""
    drawn = images.copy()
    draw_speed_bar(drawn, speeds, rows=rows)
    venv = kerb.make_vec("kerb/LaneKeepingPixels-v0", 1, **ENV)
    config = DAggerConfig(net="cnn", device="cpu", seed=seed)
    agent = DAggerAgent(venv.single_observation_space, venv.single_action_space, config, 1)
    fit_config = BCConfig(epochs=epochs, patience=3, seed=seed)
    with Timer() as wall:
        model, history = train_regression(
            drawn, labels, fit_config, agent.low, agent.high, init_model=agent.model
        )
    val = history.val_index
    with torch.no_grad():
        chunks = [
            model(torch.as_tensor(drawn[val[i : i + 1024]])) for i in range(0, len(val), 1024)
        ]
        pred = torch.cat(chunks).numpy()
    err = (pred - labels[val]) ** 2
    bands = []
    for low in range(0, 100, 20):
        sel = (speeds[val] >= low) & (speeds[val] < low + 20)
        if sel.any():
            bands.append(
                {
                    "speed_kmh": [low, low + 20],
                    "states": int(sel.sum()),
                    "pedal_label_mean": float(labels[val][sel, 1].mean()),
                    "pedal_pred_mean": float(pred[sel, 1].mean()),
                    "pedal_mse": float(err[sel, 1].mean()),
                }
            )
    return {
        "rows": rows,
        "val_mse_per_dim": {"steer": float(err[:, 0].mean()), "pedal": float(err[:, 1].mean())},
        "val_loss_per_epoch": history.val_loss,
        "fit_wall_time_s": wall.wall_time_s,
        "pedal_by_speed": bands,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=1000, help="vector steps of 32 cars")
    parser.add_argument("--epochs", type=int, default=6)
    parser.add_argument("--rows", type=int, nargs="+", default=[2, 6])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    prov = provenance()
    images, labels, speeds = collect(args.steps, args.seed)
    variants = []
    for rows in args.rows:
        variants.append(fit(images, labels, speeds, rows, args.epochs, args.seed))
        v = variants[-1]["val_mse_per_dim"]
        print(f"{rows} rows: steer {v['steer']:.4f}, pedal {v['pedal']:.4f}", flush=True)
    result = {
        "benchmark": "speed_bar_rows",
        "env_id": "kerb/LaneKeepingPixels-v0",
        "env": ENV,
        "states": int(len(labels)),
        "label_variance": {"steer": float(labels[:, 0].var()), "pedal": float(labels[:, 1].var())},
        "bar_full_scale_kmh": SPEED_BAR_FULL_KMH,
        "variants": variants,
        "provenance": finish(prov),
    }
    write_result("speed_bar_rows.json", result)


if __name__ == "__main__":
    main()
