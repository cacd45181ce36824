"""The CUDA path: PPO on ``kerb/LaneKeeping-v0`` and the pixel DQN on
``kerb/LaneKeepingPixels-v0``, each trained for a few minutes with its tuned default on
``device=cuda``; env steps/s and seconds per phase as ``kerb train --json`` reports them, and
the GPU named.

Each job is ``kerb train --algo A --env E --out DIR --seed 0 --no-progress --json device=cuda
time_limit_s=S``: the tuned default of (A, E) (``src/kerb/apps/defaults/``) and nothing else
but the device and a time limit that stops it before its budget. ``--cpu-baseline`` runs the
same jobs again with ``device=cpu`` on the same machine, so the two rates compare.
``steps_per_s`` is the closing line's rate (evaluations and the final one included);
``steps_per_s_without_other`` leaves out the ``other`` phase.

The phases are host wall time (``sim``, ``observation``, ``env_other``, ``inference``,
``observe``, ``update``, ``other``: evaluations, checkpoints, logging). CUDA runs
asynchronously, so GPU work is counted in the phase that waits for it: an action's copy back
to the host ends ``inference``, the metrics read at the end of an update end ``update``.

Writes ``benchmarks/results/cuda_phases.json`` with the provenance of the run. Without CUDA it
says so and writes nothing. ``--device cpu`` runs the same script on the CPU (a smoke test;
it writes only where ``--out`` says).

Run: ``.venv/bin/python benchmarks/cuda_phases.py [--minutes 3] [--cpu-baseline]
[--jobs ppo,dqn] [--device cuda] [--out PATH]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import torch
from ppo_time_to_drive import kerb_cli

from kerb.apps.provenance import Timer, finish, provenance
from kerb.fileio import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results"
RESULT = RESULTS / "cuda_phases.json"
SRC = str(Path(__file__).resolve().parents[1] / "src")
JOBS = {
    "ppo": ("ppo", "kerb/LaneKeeping-v0"),
    "dqn": ("dqn", "kerb/LaneKeepingPixels-v0"),
}
"""Job name -> (algorithm, env): the tuned defaults measured."""


def gpu() -> dict[str, Any]:
    """The CUDA device kerb's ``device=cuda`` picks (device 0 of the visible ones)."""
    props = torch.cuda.get_device_properties(0)
    return {
        "name": torch.cuda.get_device_name(0),
        "capability": list(torch.cuda.get_device_capability(0)),
        "memory_gib": round(props.total_memory / 2**30, 1),
        "visible_devices": torch.cuda.device_count(),
        "torch_cuda": torch.version.cuda,
        "cudnn": torch.backends.cudnn.version(),
    }


def one_job(
    name: str, device: str, seconds: float, root: Path, evaluate: bool = True
) -> dict[str, Any]:
    algo, env_id = JOBS[name]
    out = root / f"{name}-{device.replace(':', '')}"
    args = ["train", "--algo", algo, "--env", env_id, "--out", str(out), "--seed", "0",
            "--no-progress", "--json", f"device={device}", f"time_limit_s={seconds:g}"]  # fmt: skip
    if not evaluate:
        args.append("eval_every=0")
    with Timer() as wall:
        summary = kerb_cli(*args)
    phases = summary.get("phases_s") or {}
    total = sum(phases.values())
    other = phases.get("other", 0.0)  # evaluations, checkpoints, logging
    return {
        "job": name,
        "algo": algo,
        "env_id": env_id,
        "device": device,
        "command": "kerb " + " ".join(a if not a.startswith(str(root)) else "DIR" for a in args),
        "wall_time_s": wall.wall_time_s,
        "train_wall_time_s": summary["wall_time_s"],
        "steps": summary["steps"],
        "target_steps": summary.get("target_steps"),
        "steps_per_s": summary["steps_per_s"],
        "steps_per_s_without_other": round(summary["steps"] / (total - other), 1)
        if total - other > 0
        else None,
        "phases_s": phases,
        "phases_share": {k: round(v / total, 4) for k, v in phases.items()} if total else {},
        "episodes": summary.get("episodes"),
        "mean_return_recent": summary.get("mean_return_recent"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=3.0, help="training time per job")
    parser.add_argument("--device", default="cuda", help="cuda (default), cuda:N or cpu")
    parser.add_argument("--cpu-baseline", action="store_true", help="the jobs on cpu too")
    parser.add_argument("--jobs", default=",".join(JOBS), help="of " + ", ".join(JOBS))
    parser.add_argument("--out", type=Path, default=None, help=f"result file ({RESULT})")
    parser.add_argument("--no-eval", action="store_true", help="eval_every=0 (a smoke test)")
    args = parser.parse_args()
    jobs = [j.strip() for j in args.jobs.split(",") if j.strip()]
    unknown = sorted(set(jobs) - set(JOBS))
    if unknown or not jobs:
        raise SystemExit(f"--jobs: unknown {', '.join(unknown) or '(none given)'}; of "
                         f"{', '.join(JOBS)}")  # fmt: skip
    if not args.minutes > 0:
        raise SystemExit(f"--minutes must be > 0, got {args.minutes}")
    cuda = args.device.startswith("cuda")
    if cuda and not torch.cuda.is_available():
        built = torch.version.cuda
        why = "built without CUDA" if built is None else f"built with CUDA {built}, no GPU found"
        raise SystemExit(
            f"cuda_phases: torch.cuda.is_available() is False (torch {torch.__version__}, "
            f"{why}): the CUDA path cannot be measured here, nothing written. Run it on a "
            "machine with a GPU (or --device cpu for a smoke test of the script)."
        )
    out = args.out if args.out is not None else (RESULT if cuda else None)
    seconds = args.minutes * 60.0
    devices = [args.device] + (["cpu"] if args.cpu_baseline and args.device != "cpu" else [])
    prov = provenance()
    runs = []
    with tempfile.TemporaryDirectory(prefix="kerb-cuda-phases-") as tmp:
        for device in devices:
            for name in jobs:
                runs.append(one_job(name, device, seconds, Path(tmp), not args.no_eval))
                r = runs[-1]
                shares = ", ".join(f"{k} {v:.0%}" for k, v in r["phases_share"].items())
                print(f"{name} on {device}: {r['steps']:,} steps in "
                      f"{r['train_wall_time_s']:.0f} s ({r['steps_per_s']:,.0f} steps/s); "
                      f"{shares}", flush=True)  # fmt: skip
    result = {
        "benchmark": "cuda_phases",
        "what": "env steps/s and seconds per phase of kerb train with the tuned defaults, "
        "device=cuda (and device=cpu with --cpu-baseline), stopped by time_limit_s",
        "minutes_per_job": args.minutes,
        "evaluations": not args.no_eval,
        "device": args.device,
        "gpu": gpu() if cuda else None,
        "runs": runs,
        "provenance": finish(prov),
    }
    if out is None:
        print(json.dumps(result, indent=2))
        print("nothing written (--device cpu writes only with --out)")
        return
    atomic_write_text(out, json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
