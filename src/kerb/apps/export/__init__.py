"""``kerb export DIR --onnx policy.onnx``: a run's deterministic policy as an ONNX model.

The graph is the policy of :meth:`kerb.agents.base.Agent.policy` with a dynamic batch
dimension, under fixed tensor names:

- feed-forward continuous (ddac, bc, dagger): ``obs`` -> ``action`` (B, A), inside the box;
- feed-forward discrete (dqn): ``obs`` -> ``q_values`` (B, n) and ``action`` (B,) int64, the
  greedy tile (the first of tied maxima, as ``torch.argmax``);
- recurrent (drqn / darqn ``lstm``, ``gru``, ``soft_attention``, ``glimpse``; ddac
  ``net=lstm``...): ``obs`` and ``state`` (B, S) -> the outputs above and ``next_state``
  (B, S). The caller carries the state: the zero state at the first step of an episode, then
  each step's ``next_state``.

Observations keep the env's dtype: the uint8 images of the pixel env are uint8 inputs (the
graph scales them). The model's ``metadata_props`` (string values, JSON for lists) describe
it: ``env_id``, ``algo``, ``net``, ``obs_shape``, ``obs_dtype``, ``action_low`` /
``action_high`` (the env's action box), ``recurrent``, ``state_size``, ``state_reset``,
``discrete`` and, for a discrete policy, ``tiles`` (the (n, 3) table of steer, accel, brake per
tile index; a fourth column is the gear), ``tile_steer`` and ``tile_pedal``.

Every export is checked: onnxruntime and PyTorch run the same real observations (a short
seeded rollout of the run's env driven by the policy with exploration noise, several steps
of ``B`` sub-environments, the recurrent state fed back step by step and zeroed at episode
starts) and each output must agree within ``atol + rtol * max|output|`` (1e-5 + 1e-6 x its
largest magnitude, max abs) or :class:`ParityError` is raised and no file is left.
``int8=True`` also writes ``<name>.int8.onnx``: the weights of the matrix products quantised
to int8 by ``onnxruntime.quantization.quantize_dynamic``, with its measured cost against the
float model on the same observations; ``int8_float_first`` keeps the first of them (the one
reading the observation) in float.

The TorchScript exporter (``torch.onnx.export(..., dynamo=False)``) is tried first: it handles
every kerb network, the glimpse retina's ``grid_sample`` included; when it is unavailable or
fails, the ``torch.export``-based exporter (onnxscript) is tried.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from torch import nn

from kerb.agents.common import cpu_module
from kerb.apps.export.graph import (
    FORMAT,
    OPSET,
    STATE_RESET,
    ExportablePolicy,
    ExportError,
    PolicySignature,
    example_inputs,
    export_graph,
    ort_session,
    policy_signature,
    read_metadata,
    read_opset,
)
from kerb.apps.export.int8 import int8_cost, int8_path, quantize_int8
from kerb.apps.export.parity import (
    PARITY_ATOL,
    PARITY_RTOL,
    ParityError,
    Rollout,
    check_parity,
    rollout_observations,
)
from kerb.errors import RunDirError
from kerb.fileio import atomic_path

__all__ = [
    "FORMAT",
    "OPSET",
    "PARITY_ATOL",
    "PARITY_RTOL",
    "STATE_RESET",
    "ExportError",
    "ExportablePolicy",
    "ParityError",
    "PolicySignature",
    "Rollout",
    "check_parity",
    "example_inputs",
    "export_graph",
    "export_run",
    "int8_cost",
    "int8_path",
    "onnx_latency",
    "ort_session",
    "policy_signature",
    "quantize_int8",
    "read_metadata",
    "read_opset",
    "rollout_observations",
]


def export_run(
    run_dir: str | Path,
    onnx_path: str | Path | None = None,
    checkpoint: str | int = "latest",
    *,
    int8: bool = False,
    int8_float_first: bool = False,
    atol: float = PARITY_ATOL,
    seed: int = 0,
    steps: int = 12,
    batch: int = 8,
) -> dict[str, Any]:
    """Export the policy of a run's checkpoint to ``onnx_path`` (default ``DIR/policy.onnx``),
    check it against PyTorch on a seeded rollout of ``batch`` x ``steps`` observations and,
    with ``int8``, write and measure the quantised model (``int8_float_first``: its first
    matrix product kept in float, see :func:`quantize_int8`). Returns a JSON-ready report."""
    from kerb.envs.vector_env import env_spaces
    from kerb.train.checkpoint import read_train_state, resolve_checkpoint
    from kerb.train.config import action_tiling, read_run_config
    from kerb.train.evaluate import load_agent

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir} does not exist: not a kerb run directory")
    read_run_config(run_dir)  # a clear error for a directory that is not a run
    # Resolve "latest" once: a run still training may write a newer checkpoint meanwhile.
    folder = resolve_checkpoint(run_dir, checkpoint)
    step = int(read_train_state(folder)["step"])
    agent, cfg = load_agent(run_dir, str(folder), device="cpu")
    net = str(getattr(agent.config, "net", "mlp"))
    what = f"--algo {cfg.algo} net={net}"
    policy = agent.policy()
    if not isinstance(policy, nn.Module):
        raise ExportError(f"{what}: the policy is a {type(policy).__name__}, not a torch module")
    policy = cpu_module(policy)  # exported and checked on the CPU
    policy.eval()
    obs_space, action_space = env_spaces(cfg.env_id, **cfg.env_options)
    sig = policy_signature(policy, obs_space.shape, obs_space.dtype, agent.discrete)
    table = action_tiling(agent).table if agent.discrete else None
    metadata: dict[str, Any] = {
        "format": FORMAT,
        "env_id": cfg.env_id,
        "env_options": cfg.env_options,
        "algo": cfg.algo,
        "net": net,
        "checkpoint_step": str(step),
        "obs_shape": list(sig.obs_shape),
        "obs_dtype": sig.obs_dtype,
        "action_low": [float(v) for v in action_space.low],
        "action_high": [float(v) for v in action_space.high],
        "discrete": "true" if sig.discrete else "false",
        "recurrent": "true" if sig.recurrent else "false",
        "state_size": str(sig.state_size),
        "inputs": sig.input_names,
        "outputs": sig.output_names,
    }
    if sig.recurrent:
        metadata["state_reset"] = STATE_RESET
    if sig.discrete:
        tiling = action_tiling(agent)
        metadata["tiles"] = (np.round(np.asarray(table, np.float64), 6) + 0.0).tolist()
        metadata["tile_columns"] = ["steer", "accel", "brake"] + (["gear"] if tiling.gears else [])
        metadata["tile_steer"] = list(tiling.steer)
        metadata["tile_pedal"] = list(tiling.pedal)
    model = ExportablePolicy(policy, sig.discrete, sig.recurrent).eval()
    rollout = rollout_observations(
        model, sig, cfg.env_id, dict(cfg.env_options), table=table, steps=steps, batch=batch,
        seed=seed,
    )  # fmt: skip
    out = Path(onnx_path) if onnx_path is not None else run_dir / "policy.onnx"
    with atomic_path(out) as tmp:
        try:
            exporter = export_graph(policy, tmp, sig, metadata)
        except ExportError as err:
            raise ExportError(f"cannot export the policy of {what} to ONNX: {err}") from None
        session = ort_session(tmp)
        parity = check_parity(model, session, sig, rollout, atol)
    report: dict[str, Any] = {
        "run_dir": str(run_dir),
        "onnx": str(out),
        "algo": cfg.algo,
        "env_id": cfg.env_id,
        "net": net,
        "checkpoint_step": step,
        "exporter": exporter,
        "opset": read_opset(out),
        "inputs": sig.input_names,
        "outputs": sig.output_names,
        "obs_shape": list(sig.obs_shape),
        "obs_dtype": sig.obs_dtype,
        "recurrent": sig.recurrent,
        "state_size": sig.state_size,
        "discrete": sig.discrete,
        "size_bytes": out.stat().st_size,
        "parity": parity,
    }
    if int8 or int8_float_first:
        q_out = int8_path(out)
        with atomic_path(q_out) as tmp:
            ops, kept = quantize_int8(out, tmp, float_first=int8_float_first)
            cost = int8_cost(ort_session(out), ort_session(tmp), sig, rollout, table)
        report["int8"] = {
            "onnx": str(q_out),
            "quantized_ops": ops,
            "float_nodes": kept,
            "size_bytes": q_out.stat().st_size,
            "size_ratio": round(q_out.stat().st_size / out.stat().st_size, 4),
            **cost,
        }
    return report


# --- latency --------------------------------------------------------------------------------


def onnx_latency(
    policy: nn.Module,
    obs_shape: Sequence[int],
    obs_dtype: Any,
    discrete: bool,
    repeats: int = 200,
) -> dict[str, float]:
    """Median and p90 [ms] of one decision (batch 1: a mid-range observation, the zero state)
    of ``policy`` exported to ONNX and run by onnxruntime with one intra-op thread."""
    from kerb.nets.macs import latency_ms

    sig = policy_signature(policy, obs_shape, obs_dtype, discrete)
    with tempfile.TemporaryDirectory(prefix="kerb-onnx-") as tmp:
        path = Path(tmp) / "policy.onnx"
        export_graph(policy.eval(), path, sig)
        session = ort_session(path, threads=1)
    inputs = [x.numpy() for x in example_inputs(sig, batch=1)]
    feed = dict(zip(sig.input_names, inputs, strict=True))
    return latency_ms(lambda: session.run(None, feed), repeats=repeats, warmup=10)
