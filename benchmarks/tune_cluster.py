"""``kerb tune`` on one machine and on a two-node Ray cluster on the same machine: the same
search (algorithm, env, trials, budget, seeds, sampler seed) run twice, its wall time and trial
table recorded for each.

The cluster is started the way users start one (``ray get-auth-token --generate``, ``ray start
--head`` and ``ray start --address`` on loopback, one CPU per node, token authentication on)
in a private HOME, and stopped after. Locally the search runs one rung at a time
(``--workers 1``: one training at a time on this machine); on the cluster one rung per node.
Writes ``benchmarks/results/tune_cluster_<algo>_<env>.json``.

Run: ``.venv/bin/python benchmarks/tune_cluster.py [--algo ppo] [--env kerb/LaneKeeping-v0]
[--trials 4] [--budget 4000000] [--seeds 1]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

from kerb.apps.provenance import Timer, finish, provenance
from kerb.fileio import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results"
SRC = str(Path(__file__).resolve().parents[1] / "src")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run(cmd: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return done


def search(args: argparse.Namespace, out: Path, env: dict[str, str], ray: str | None) -> dict:
    """One ``kerb tune`` run into ``out``: its wall time and what its record says."""
    cmd = [sys.executable, "-m", "kerb.apps.cli", "tune", "--algo", args.algo, "--env",
           args.env, "--out", str(out), "--trials", str(args.trials), "--budget",
           str(args.budget), "--seeds", str(args.seeds), "--seed", str(args.seed)]  # fmt: skip
    cmd += ["--ray", ray] if ray else ["--workers", "1"]
    with Timer() as wall:
        done = _run(cmd, env)
    record = json.loads((out / "search.json").read_text())
    nodes = {r.get("ray_node") for t in json.loads((out / "trials.json").read_text())
             for rungs in t["rungs"].values() for r in rungs}  # fmt: skip
    return {
        "where": f"Ray cluster at {ray}" if ray else "this machine, --workers 1",
        "command": " ".join(["kerb", *cmd[3:]]),
        "wall_time_s": wall.wall_time_s,
        "train_wall_time_s": record["train_wall_time_s"],
        "ray_nodes_used": len(nodes - {None}),
        "trials": [
            {k: t[k] for k in ("number", "state", "score", "overrides")} for t in record["trials"]
        ],  # fmt: skip
        "best": record["best"] and {k: record["best"][k] for k in ("number", "score")},
        "log_tail": done.stdout.strip().splitlines()[-3:],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--algo", default="ppo")
    parser.add_argument("--env", default="kerb/LaneKeeping-v0")
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--budget", type=int, default=4_000_000)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    ray_cli = shutil.which("ray", path=str(Path(sys.executable).parent))
    if ray_cli is None:
        raise SystemExit("the ray command is not installed (pip install 'kerb[ray]')")
    prov = provenance()
    runs = []
    with tempfile.TemporaryDirectory(prefix="kerb-tune-cluster-") as tmp:
        root = Path(tmp)
        env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
        env.update(HOME=str(root / "home"), PYTHONPATH=SRC)
        runs.append(search(args, root / "local", env, None))
        print(f"local: {runs[-1]['wall_time_s']:.0f} s", flush=True)
        _run([ray_cli, "get-auth-token", "--generate"], env)
        port = _free_port()
        common = ["--node-ip-address=127.0.0.1", "--num-cpus=1", "--disable-usage-stats"]
        try:
            _run([ray_cli, "start", "--head", f"--port={port}", "--include-dashboard=false",
                  *common], env)  # fmt: skip
            # A joining node authenticates only when told to (as a client given an address).
            _run([ray_cli, "start", f"--address=127.0.0.1:{port}", *common],
                 {**env, "RAY_AUTH_MODE": "token"})  # fmt: skip
            runs.append(search(args, root / "cluster", env, f"127.0.0.1:{port}"))
            print(f"cluster: {runs[-1]['wall_time_s']:.0f} s", flush=True)
        finally:
            subprocess.run([ray_cli, "stop", "--force"], env=env, capture_output=True)
    points = [[t["overrides"] for t in run["trials"]] for run in runs]
    result = {
        "benchmark": "tune_cluster",
        "algo": args.algo,
        "env_id": args.env,
        "trials": args.trials,
        "budget": args.budget,
        "seeds": args.seeds,
        "cluster": "two Ray nodes on this machine (ray start --head, ray start --address), "
        "1 CPU each, token authentication",
        "runs": runs,
        "same_points_drawn": points[0] == points[1],
        "speedup_cluster_over_local": round(runs[0]["wall_time_s"] / runs[1]["wall_time_s"], 2),
        "provenance": finish(prov),
    }
    name = f"tune_cluster_{args.algo}_{args.env.split('/')[-1]}.json"
    atomic_write_text(RESULTS / name, json.dumps(result, indent=2))
    print(f"wrote {RESULTS / name}")


if __name__ == "__main__":
    main()
