"""The compute of the pixel networks: MACs and parameters per decision, and the training rate.

1. **MACs.** For ``kerb/LaneKeepingPixels-v0`` (64x64x3 uint8 image, the 28 default tiles),
   each network of the README's table is built as ``kerb train`` builds it (the tuned default
   of the pixel env plus the row's ``key=value`` overrides, untrained weights) and measured as
   ``kerb profile`` measures a run (:func:`kerb.apps.profile.profile_policy`): exact
   multiply-accumulates of one decision from torch's FLOP counter, parameters, and the median
   latency of one decision at batch 1 with one torch thread (a timing, unlike the counts).
2. **Training rate** (``--train-seconds`` > 0). ``kerb train --algo dqn --env
   kerb/LaneKeepingPixels-v0`` (the tuned default: full-image CNN, 8 sub-environments, batch
   256, one update per 4 transitions) with ``learning_starts`` lowered to ``--learning-starts``
   so that the updates start early, for at most ``--train-seconds`` of wall time; the medians of
   the logged ``charts/steps_per_s`` and ``charts/updates_per_s`` windows (``log_every``
   ``--log-every`` steps) before and after the updates start.

Run: ``.venv/bin/python benchmarks/pixel_cost.py [--train-seconds 120] [--wait-quiet 600]``;
writes ``benchmarks/results/pixel_cost.json`` (with ``provenance``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import kerb
from kerb.apps.defaults import tuned
from kerb.apps.profile import profile_policy
from kerb.apps.provenance import finish, provenance, wait_for_quiet
from kerb.fileio import atomic_write_text
from kerb.train.config import build_agent, make_run_config

ENV_ID = "kerb/LaneKeepingPixels-v0"

NETS: list[tuple[str, str, dict[str, str]]] = [
    ("CNN over the whole image, Q head (DQN)", "dqn", {"net": "cnn"}),
    ("CNN, LSTM, Q head (DRQN)", "drqn", {"net": "lstm"}),
    ("CNN map, soft attention + LSTM (DARQN)", "darqn", {"net": "soft_attention"}),
    ("3 glimpses of 8x8, LSTM (RAM), default widths", "darqn", {"net": "glimpse"}),
    ("the same, 64-wide glimpse features", "darqn", {"net": "glimpse", "hidden": "64"}),
    (
        "the same, also a 64-wide LSTM",
        "darqn",
        {"net": "glimpse", "hidden": "64", "rnn_hidden": "64"},
    ),
]


def _base(algo: str) -> dict[str, Any]:
    entry = tuned(algo, ENV_ID)
    return entry.base if entry is not None else {}


def macs_table() -> list[dict[str, Any]]:
    rows = []
    for label, algo, overrides in NETS:
        run = make_run_config(algo, ENV_ID, overrides, base=_base(algo))
        probe = kerb.make_vec(ENV_ID, 1, **run.train.env_options)
        try:
            obs_space, action_space = probe.single_observation_space, probe.single_action_space
        finally:
            probe.close()
        agent = build_agent(run.train, run.agent, obs_space, action_space, 1)
        prof = profile_policy(agent.policy(), tuple(obs_space.shape), obs_space.dtype)
        rows.append(
            {
                "network": label,
                "algo": algo,
                "overrides": overrides,
                "macs_per_decision": prof["macs_per_decision"],
                "params": prof["params"],
                "latency_ms_cpu": prof["latency_ms_cpu"],
                "recurrent": prof["recurrent"],
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


def _kerb_exe() -> str:
    exe = Path(sys.executable).parent / "kerb"
    return str(exe) if exe.is_file() else "kerb"


def training_rate(seconds: float, learning_starts: int, log_every: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="kerb-pixel-rate-") as tmp:
        out = Path(tmp) / "run"
        cmd = [
            _kerb_exe(), "train", "--algo", "dqn", "--env", ENV_ID, "--steps", "1000000",
            "--out", str(out), "--no-progress", "--json", "eval_every=0", "keep_best=false",
            f"learning_starts={learning_starts}", f"log_every={log_every}",
            f"time_limit_s={seconds}",
        ]  # fmt: skip
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
        summary = json.loads(proc.stdout)
        rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        config = (out / "config.yaml").read_text()
    windows = [r for r in rows if "charts/steps_per_s" in r]
    before = [r for r in windows if r["step"] <= learning_starts]
    # The first window after the start mixes collection-only steps in; skip it.
    after = [r for r in windows if r["step"] > learning_starts + log_every]

    def med(rs: list[dict[str, Any]], key: str) -> float | None:
        vals = [r[key] for r in rs if key in r]
        return round(float(np.median(vals)), 2) if vals else None

    return {
        "command": "kerb " + " ".join(cmd[1:-4]) + " " + " ".join(cmd[-4:]),
        "wall_time_s": round(wall, 1),
        "steps_done": summary.get("steps"),
        "learning_starts": learning_starts,
        "log_every": log_every,
        "collection_only": {
            "windows": len(before),
            "median_steps_per_s": med(before, "charts/steps_per_s"),
        },
        "with_updates": {
            "windows": len(after),
            "median_steps_per_s": med(after, "charts/steps_per_s"),
            "median_updates_per_s": med(after, "charts/updates_per_s"),
        },
        "windows": [
            {k: r.get(k) for k in ("step", "charts/steps_per_s", "charts/updates_per_s")}
            for r in windows
        ],
        "config_yaml": config,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--train-seconds", type=float, default=120.0, help="0: no training")
    parser.add_argument("--learning-starts", type=int, default=800)
    parser.add_argument("--log-every", type=int, default=100)
    parser.add_argument("--wait-quiet", type=float, default=0.0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--name", default="pixel_cost.json")
    args = parser.parse_args()
    quiet = wait_for_quiet(timeout_s=args.wait_quiet) if args.wait_quiet > 0 else None
    prov = provenance()
    result: dict[str, Any] = {"env_id": ENV_ID, "macs": macs_table()}
    if args.train_seconds > 0:
        result["training_rate"] = training_rate(
            args.train_seconds, args.learning_starts, args.log_every
        )
        print(json.dumps({k: v for k, v in result["training_rate"].items()
                          if k not in ("windows", "config_yaml")}), flush=True)  # fmt: skip
    if quiet is not None:
        result["waited_for_quiet"] = quiet
    result["provenance"] = finish(prov)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / args.name, json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
