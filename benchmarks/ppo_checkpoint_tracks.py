"""Would ranking PPO's checkpoints on several circuits pick a faster policy than ranking them on
one validation layout? For each seed: ``kerb train --algo ppo --env ENV --out DIR --seed S``
with the tuned default, keeping a checkpoint at every evaluation (``checkpoint_every`` =
``eval_every``, nothing else changed: the same steps, the same policy), then every kept
checkpoint driven on the validation layout, the held-out tracks and ``--circuits`` procedural
circuits (``random:101``, ``random:102``, ...; one deterministic episode from the start line, 3
laps at most). Writes ``benchmarks/results/ppo_checkpoint_tracks_<env>_seeds<a>-<b>.json``.

Run: ``.venv/bin/python benchmarks/ppo_checkpoint_tracks.py --seeds 3 4 [--circuits 4]``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

from ppo_time_to_drive import kerb_cli, train_fields, write_result

from kerb.apps import defaults
from kerb.apps.protocol import VALIDATION_TRACK, held_out_tracks
from kerb.apps.provenance import Timer, finish, provenance
from kerb.train.evaluate import evaluate

KEYS = ("laps_mean", "off_track_rate", "mean_speed_kmh")


def checkpoint_steps(run_dir: Path) -> list[int]:
    """The steps of a run's ``step_*`` checkpoints, in order."""
    names = (p.name for p in (run_dir / "checkpoints").glob("step_*"))
    return sorted(int(n.removeprefix("step_")) for n in names)


def one_seed(env_id: str, seed: int, root: Path, tracks: list[str]) -> dict[str, Any]:
    tuned = defaults.tuned("ppo", env_id)
    if tuned is None:
        raise SystemExit(f"no tuned PPO default for {env_id}")
    every = int(tuned.train["eval_every"])
    out = root / f"seed{seed}"
    keep = tuned.steps // every + 2
    overrides = [f"checkpoint_every={every}", f"keep_checkpoints={keep}", "checkpoint_every_s=0"]
    with Timer() as wall:
        summary = kerb_cli("train", "--algo", "ppo", "--env", env_id, "--out", str(out),
                           "--seed", str(seed), "--no-progress", "--json", *overrides)  # fmt: skip
    checkpoints = []
    for step in checkpoint_steps(out):
        evals = {}
        for track in tracks:
            ev = evaluate(out, checkpoint=step, track=track, episodes=1, max_laps=3)
            evals[track] = {k: ev[k] for k in KEYS}
        drives = [e["laps_mean"] >= 3 and e["off_track_rate"] == 0 for e in evals.values()]
        print(f"seed {seed} step {step:,}: " + ", ".join(
            f"{t} {e['laps_mean']:.0f} laps {e['mean_speed_kmh']:.0f} km/h"
            + (" off" if e["off_track_rate"] else "") for t, e in evals.items()
        ), flush=True)  # fmt: skip
        checkpoints.append({"step": step, "tracks_driven": sum(drives), "eval": evals})
    return {
        "seed": seed,
        "command": f"kerb train --algo ppo --env {env_id} --out DIR --seed {seed} "
        + " ".join(overrides),
        **train_fields(summary, wall.wall_time_s),
        "checkpoints": checkpoints,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="kerb/LaneKeeping-v0")
    parser.add_argument("--seeds", type=int, nargs="+", default=[3, 4])
    parser.add_argument("--circuits", type=int, default=4)
    args = parser.parse_args()
    tracks = [VALIDATION_TRACK, *held_out_tracks()]
    tracks += [f"random:{101 + i}" for i in range(args.circuits)]
    prov = provenance()
    with tempfile.TemporaryDirectory(prefix="kerb-ckpt-tracks-") as tmp:
        runs = [one_seed(args.env, s, Path(tmp), tracks) for s in args.seeds]
    result = {
        "benchmark": "ppo_checkpoint_tracks",
        "env_id": args.env,
        "tracks": tracks,
        "question": "does any kept checkpoint drive fast on every track (ranking on several "
        "circuits could pick it), or are all slow (the seed learnt to crawl)?",
        "runs": runs,
        "provenance": finish(prov),
    }
    name = args.env.split("/")[-1]
    write_result(f"ppo_checkpoint_tracks_{name}_seeds{args.seeds[0]}-{args.seeds[-1]}.json", result)


if __name__ == "__main__":
    main()
