"""Latency of one pixel decision at batch 1: the full-image CNN, soft attention and glimpses,
in PyTorch and in ONNX Runtime, with ONNX Runtime's time per operator.

Each student is built as ``kerb train --algo dagger --env kerb/LaneKeepingPixels-v0`` builds
it (the tuned default plus the overrides of :data:`STUDENTS`, ``glimpse_narrow`` a glimpse
network with fewer parameters than the CNN; or the latest checkpoint of a trained run given
with ``--run NAME=DIR``): its deterministic policy (:meth:`kerb.agents.base.Agent.policy`), the
observation a mid-grey image, a recurrent policy's state the zero state. Latency is the median
and p90 of ``--repeats`` timed calls after 20 untimed ones, one thread (``torch`` with one
intra-op thread; onnxruntime's session of :func:`kerb.apps.export.graph.ort_session`). The
MACs are torch's FLOP counter's, as ``kerb profile`` counts them.

``onnx_nodes`` counts the graph's nodes as exported and after onnxruntime's graph
optimisations; ``onnxruntime_dispatch`` is what one more node costs at batch 1 whatever it
computes (a chain of 61 tiny additions against one, unoptimised). The operator profile is
onnxruntime's own (``SessionOptions.enable_profiling``): every node's
kernel time over ``--repeats`` runs, summed by operator type, as a share of the total kernel
time and as microseconds per decision, in a session of its own (profiling slows it);
``overhead_us`` is that session's mean decision time less the summed kernel time (the
session's own work between kernels).

Run: ``.venv/bin/python benchmarks/pixel_latency.py [--repeats 2000] [--students ...]
[--run glimpse=DIR ...]``;
writes ``benchmarks/results/pixel_latency.json``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from ppo_time_to_drive import write_result

from kerb.apps.defaults import tuned
from kerb.apps.export.graph import example_inputs, export_graph, ort_session, policy_signature
from kerb.apps.profile import decision_inputs
from kerb.apps.provenance import finish, provenance
from kerb.envs.vector_env import env_spaces
from kerb.nets.macs import count_macs, count_params, latency_ms
from kerb.train.config import build_agent, make_run_config
from kerb.train.evaluate import load_agent

ENV_ID = "kerb/LaneKeepingPixels-v0"
STUDENTS: dict[str, tuple[str, ...]] = {
    "cnn": ("net=cnn",),
    "soft_attention": ("net=soft_attention",),
    "glimpse": ("net=glimpse",),
    "glimpse_narrow": ("net=glimpse", "rnn_hidden=32", "regression.hidden=[32]"),
}
"""The students measured, by name: ``kerb train`` overrides on the tuned default."""
WARMUP = 20


def student(name: str, run_dir: str | None) -> tuple[torch.nn.Module, Any, str]:
    """(the deterministic policy, the observation space, where its weights came from)."""
    if run_dir:
        agent, cfg = load_agent(run_dir, "latest", device="cpu")
        space, _ = env_spaces(cfg.env_id, **cfg.env_options)
        return agent.policy().eval(), space, f"{run_dir} (latest checkpoint)"
    base = tuned("dagger", ENV_ID).base
    run = make_run_config("dagger", ENV_ID, list(STUDENTS[name]), base=base)
    space, actions = env_spaces(ENV_ID, **run.train.env_options)
    agent = build_agent(run.train, run.agent, space, actions, 1)
    return agent.policy().eval(), space, "untrained weights of the tuned default"


def operator_profile(path: Path, feed: dict[str, np.ndarray], repeats: int) -> dict[str, Any]:
    """Kernel time by operator type of ``repeats`` runs of the ONNX model at ``path``."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    opts.enable_profiling = True
    opts.profile_file_prefix = str(path.with_suffix(""))
    session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    for _ in range(WARMUP):
        session.run(None, feed)
    t0 = time.perf_counter()
    for _ in range(repeats):
        session.run(None, feed)
    wall_us = (time.perf_counter() - t0) * 1e6 / repeats
    events = json.loads(Path(session.end_profiling()).read_text())
    nodes = [e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
    per_op: dict[str, float] = defaultdict(float)
    counts: dict[str, int] = defaultdict(int)
    for event in nodes[-len(nodes) * repeats // (WARMUP + repeats) :]:
        op = event.get("args", {}).get("op_name", "?")
        per_op[op] += event["dur"]
        counts[op] += 1
    total = sum(per_op.values())
    ops = sorted(per_op, key=per_op.get, reverse=True)
    return {
        "profiled_us_per_decision": round(wall_us, 2),
        "kernel_us_per_decision": round(total / repeats, 2),
        "overhead_us": round(wall_us - total / repeats, 2),
        "operators": [
            {
                "op": op,
                "nodes": counts[op] // repeats,
                "us_per_decision": round(per_op[op] / repeats, 2),
                "share": round(per_op[op] / total, 4),
            }
            for op in ops
        ],
    }


def node_counts(path: Path) -> dict[str, int]:
    """Nodes of the exported graph and of onnxruntime's optimised one (extended level)."""
    import onnx
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
    opts.optimized_model_filepath = str(path.with_suffix(".opt.onnx"))
    opts.log_severity_level = 3
    ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    return {
        "exported": len(onnx.load(str(path)).graph.node),
        "optimised": len(onnx.load(opts.optimized_model_filepath).graph.node),
    }


class _AddChain(torch.nn.Module):
    """``nodes`` element-wise additions in a row on a (1, 128) vector."""

    def __init__(self, nodes: int) -> None:
        super().__init__()
        self.nodes = nodes

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i in range(self.nodes):
            x = x + float(i + 1)
        return x


def dispatch_cost(repeats: int, nodes: tuple[int, int] = (1, 61)) -> dict[str, float]:
    """onnxruntime's cost of one more node [us]: the latency of a chain of ``nodes[1]`` tiny
    additions less that of ``nodes[0]``, over the difference in nodes."""
    import onnxruntime as ort

    times = []
    with tempfile.TemporaryDirectory(prefix="kerb-latency-") as tmp:
        for n in nodes:
            path = Path(tmp) / f"chain{n}.onnx"
            x = torch.zeros(1, 128)
            torch.onnx.export(_AddChain(n), (x,), str(path), dynamo=False, input_names=["x"])
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = 1
            opts.inter_op_num_threads = 1
            # No optimisation: the additions would be folded into one.
            opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
            session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
            feed = {"x": x.numpy()}
            times.append(latency_ms(lambda s=session, f=feed: s.run(None, f), repeats, WARMUP))
    low, high = (t["median"] * 1e3 for t in times)
    return {
        "nodes": list(nodes),
        "median_us": [round(low, 2), round(high, 2)],
        "us_per_node": round((high - low) / (nodes[1] - nodes[0]), 3),
    }


def measure(name: str, run_dir: str | None, repeats: int) -> dict[str, Any]:
    policy, space, source = student(name, run_dir)
    inputs = decision_inputs(policy, tuple(space.shape), space.dtype)
    macs = count_macs(policy, *inputs)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            torch_ms = latency_ms(lambda: policy(*inputs), repeats=repeats, warmup=WARMUP)
        sig = policy_signature(policy, tuple(space.shape), space.dtype, False)
        feed = dict(
            zip(sig.input_names, [x.numpy() for x in example_inputs(sig, batch=1)], strict=True)
        )
        with tempfile.TemporaryDirectory(prefix="kerb-latency-") as tmp:
            path = Path(tmp) / f"{name}.onnx"
            export_graph(policy, path, sig)
            session = ort_session(path, threads=1)
            ort_ms = latency_ms(lambda: session.run(None, feed), repeats=repeats, warmup=WARMUP)
            profile = operator_profile(path, feed, repeats)
            nodes = node_counts(path)
    finally:
        torch.set_num_threads(threads)
    return {
        "student": name,
        "overrides": list(STUDENTS[name]),
        "weights": source,
        "macs_per_decision": int(macs),
        "params": int(count_params(policy)),
        "torch_ms": {k: round(v, 4) for k, v in torch_ms.items()},
        "onnxruntime_ms": {k: round(v, 4) for k, v in ort_ms.items()},
        "onnx_nodes": nodes,
        "onnxruntime_profile": profile,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=2000)
    parser.add_argument("--students", nargs="+", default=list(STUDENTS), choices=list(STUDENTS))
    parser.add_argument(
        "--run", action="append", default=[], metavar="NET=DIR", help="a trained run for NET"
    )
    parser.add_argument("--name", default="pixel_latency.json")
    args = parser.parse_args()
    runs = dict(item.split("=", 1) for item in args.run)
    prov = provenance()
    rows = []
    for name in args.students:
        rows.append(measure(name, runs.get(name), args.repeats))
        r = rows[-1]
        top = ", ".join(
            f"{o['op']} {o['us_per_decision']:.1f}"
            for o in r["onnxruntime_profile"]["operators"][:4]
        )
        torch_ms, ort_ms = r["torch_ms"]["median"], r["onnxruntime_ms"]["median"]
        print(
            f"{name}: {r['macs_per_decision']:,} MACs; torch {torch_ms:.4f} ms, "
            f"ORT {ort_ms:.4f} ms ({top} us)",
            flush=True,
        )
    result = {
        "benchmark": "pixel_latency",
        "env_id": ENV_ID,
        "batch": 1,
        "threads": 1,
        "repeats": args.repeats,
        "students": rows,
        "onnxruntime_dispatch": dispatch_cost(args.repeats),
        "provenance": finish(prov),
    }
    write_result(args.name, result)


if __name__ == "__main__":
    main()
