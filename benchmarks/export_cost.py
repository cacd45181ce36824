"""What ``kerb export`` costs and gives: ONNX sizes, parity with PyTorch, int8 error, latency.

For a DDAC run and a DQN run of ``kerb/LaneKeeping-v0`` (by default short trainings made here
with the tuned configuration, ``kerb train --algo A --env kerb/LaneKeeping-v0 --steps N
eval_every=0 keep_best=false``; or existing runs with ``--ddac-run`` / ``--dqn-run``), the
latest checkpoint is exported three ways, as ``kerb export DIR --json`` does
(:func:`kerb.apps.export.export_run`, its parity rollout of 12 steps x 8 envs, seed 0):

- float: file size and the parity check's largest difference (each output against PyTorch);
- ``--int8``: file size and what quantisation moved (actions: max and mean abs difference;
  DQN: the share of decisions whose greedy tile changed and the largest Q difference);
- ``--int8-float-first``: the same with the first matrix product kept in float.

Latency of one decision at batch 1 (median and p90 of 200 calls, one thread): PyTorch and
onnxruntime as ``kerb profile DIR`` reports them, and the two int8 files in onnxruntime.

The weights of short runs are not those of a trained policy: sizes are the architecture's
(2x128 networks), the parity and int8 errors those of these weights.

Run: ``.venv/bin/python benchmarks/export_cost.py [--steps 50000]``; writes
``benchmarks/results/export_cost.json`` (with ``provenance``).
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

from kerb.apps.provenance import finish, provenance
from kerb.fileio import atomic_write_text

ENV_ID = "kerb/LaneKeeping-v0"


def _kerb_exe() -> str:
    exe = Path(sys.executable).parent / "kerb"
    return str(exe) if exe.is_file() else "kerb"


def train_run(algo: str, steps: int, out: Path, seed: int) -> dict[str, Any]:
    cmd = [
        _kerb_exe(), "train", "--algo", algo, "--env", ENV_ID, "--steps", str(steps),
        "--seed", str(seed), "--out", str(out), "--no-progress", "--json",
        "eval_every=0", "keep_best=false",
    ]  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
    summary = json.loads(proc.stdout) if proc.stdout.strip() else {}
    return {
        "command": "kerb " + " ".join(cmd[1:]),
        "wall_time_s": round(wall, 1),
        "steps": summary.get("steps"),
        "steps_per_s": summary.get("steps_per_s"),
    }


def _ms(timing: dict[str, float]) -> dict[str, float]:
    return {"median": round(timing["median"], 4), "p90": round(timing["p90"], 4)}


def int8_latency(path: str, sig: Any) -> dict[str, float]:
    from kerb.apps.export.graph import example_inputs, ort_session
    from kerb.nets.macs import latency_ms

    session = ort_session(path, threads=1)
    inputs = [x.numpy() for x in example_inputs(sig, batch=1)]
    feed = dict(zip(sig.input_names, inputs, strict=True))
    return _ms(latency_ms(lambda: session.run(None, feed), repeats=200, warmup=10))


def measure(run_dir: Path, work: Path) -> dict[str, Any]:
    from kerb.apps.export import export_run
    from kerb.apps.export.graph import policy_signature
    from kerb.apps.profile import profile_run
    from kerb.train.evaluate import load_agent

    out: dict[str, Any] = {}
    for mode, kw in (
        ("int8", {"int8": True}),
        ("int8_float_first", {"int8": True, "int8_float_first": True}),
    ):
        path = work / f"{run_dir.name}_{mode}.onnx"
        rep = export_run(run_dir, path, "latest", **kw)
        q = rep.pop("int8")
        if "float" not in out:
            out["float"] = {
                "size_bytes": rep["size_bytes"],
                "parity": rep["parity"],
                "checkpoint_step": rep["checkpoint_step"],
                "exporter": rep["exporter"],
                "opset": rep["opset"],
            }
        q.pop("onnx", None)
        out[mode] = q
        out[mode]["_path"] = q_path = str(path.with_name(path.stem + ".int8.onnx"))
        assert Path(q_path).is_file(), q_path
    prof = profile_run(run_dir, "latest")
    out["latency_ms"] = {
        "pytorch": {"median": prof["latency_ms_cpu"], "p90": prof["latency_ms_cpu_p90"]},
        "onnx_float": {"median": prof["latency_ms_onnx"], "p90": prof["latency_ms_onnx_p90"]},
    }
    agent, cfg = load_agent(run_dir, "latest")
    import kerb

    probe = kerb.make_vec(cfg.env_id, 1, **cfg.env_options)
    space = probe.single_observation_space
    probe.close()
    sig = policy_signature(agent.policy(), space.shape, space.dtype, agent.discrete)
    for mode in ("int8", "int8_float_first"):
        out["latency_ms"][f"onnx_{mode}"] = int8_latency(out[mode].pop("_path"), sig)
    out["macs_per_decision"] = prof["macs_per_decision"]
    out["params"] = prof["params"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=50_000, help="per training run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ddac-run", type=Path, default=None)
    parser.add_argument("--dqn-run", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--name", default="export_cost.json")
    args = parser.parse_args()
    prov = provenance()
    result: dict[str, Any] = {"env_id": ENV_ID, "parity_rollout": "12 steps x 8 envs, seed 0"}
    with tempfile.TemporaryDirectory(prefix="kerb-export-cost-") as tmp:
        work = Path(tmp)
        for algo, given in (("ddac", args.ddac_run), ("dqn", args.dqn_run)):
            if given is None:
                run_dir = work / algo
                training = train_run(algo, args.steps, run_dir, args.seed)
            else:
                run_dir, training = given, {"run_dir": str(given)}
            row = {"training": training, **measure(run_dir, work)}
            result[algo] = row
            print(algo, json.dumps(row, default=float), flush=True)
    result["provenance"] = finish(prov)
    args.out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(result, indent=2, default=lambda o: float(o) if np.isscalar(o) else str(o))
    atomic_write_text(args.out / args.name, text)


if __name__ == "__main__":
    main()
