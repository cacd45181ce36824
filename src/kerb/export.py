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

import contextlib
import io
import json
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from kerb.fileio import atomic_path

OPSET = 17
"""ONNX opset of the exported graphs (GridSample needs 16)."""
PARITY_ATOL = 1e-5
"""Absolute part of the largest accepted |onnxruntime - PyTorch| of the parity check."""
PARITY_RTOL = 1e-6
"""Relative part of the parity tolerance: an output may differ by ``atol + rtol * max|output|``
(float32 rounding grows with the magnitude: Q-values of a trained DQN are in the tens)."""
FORMAT = "kerb-policy-1"
"""``metadata_props["format"]``: the layout of inputs, outputs and metadata described above."""
STATE_RESET = (
    "feed state = zeros(B, state_size) at the first step of every episode, then each step's "
    "next_state"
)


class ExportError(ValueError):
    """The policy of a run cannot be exported (the reason names the algorithm and net)."""


class ParityError(ExportError):
    """onnxruntime's outputs differ from PyTorch's by more than the tolerance."""


# --- the graph ------------------------------------------------------------------------------


@dataclass(frozen=True)
class PolicySignature:
    """What the exported graph reads and writes."""

    obs_shape: tuple[int, ...]
    obs_dtype: str
    discrete: bool
    recurrent: bool
    state_size: int

    @property
    def input_names(self) -> list[str]:
        return ["obs", "state"] if self.recurrent else ["obs"]

    @property
    def output_names(self) -> list[str]:
        names = ["q_values", "action"] if self.discrete else ["action"]
        return [*names, "next_state"] if self.recurrent else names


class ExportablePolicy(nn.Module):
    """The policy with the exported outputs: adds the greedy tile of a discrete policy.

    ``forward(obs)`` or ``forward(obs, state)`` returns the tensors of
    :attr:`PolicySignature.output_names`, in that order.
    """

    def __init__(self, policy: nn.Module, discrete: bool, recurrent: bool) -> None:
        super().__init__()
        self.policy = policy
        self.discrete = bool(discrete)
        self.recurrent = bool(recurrent)

    def forward(
        self, obs: torch.Tensor, state: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, ...]:
        if self.recurrent:
            out, next_state = self.policy(obs, state)
        else:
            out = self.policy(obs)
        outputs = (out, torch.argmax(out, dim=-1)) if self.discrete else (out,)
        return (*outputs, next_state) if self.recurrent else outputs


def policy_signature(
    policy: nn.Module, obs_shape: Sequence[int], obs_dtype: Any, discrete: bool
) -> PolicySignature:
    """The signature of ``policy`` (a :class:`~kerb.nets.compose.RecurrentPolicy` is
    recurrent: its state size is its network's)."""
    from kerb.nets.compose import RecurrentPolicy

    recurrent = isinstance(policy, RecurrentPolicy)
    return PolicySignature(
        obs_shape=tuple(int(d) for d in obs_shape),
        obs_dtype=np.dtype(obs_dtype).name,
        discrete=bool(discrete),
        recurrent=recurrent,
        state_size=int(policy.net.state_size) if recurrent else 0,
    )


def example_inputs(sig: PolicySignature, batch: int = 2) -> tuple[torch.Tensor, ...]:
    """Inputs to trace with: mid-range observations and the zero state."""
    dtype = np.dtype(sig.obs_dtype)
    fill = 128 if dtype == np.uint8 else 0.0
    obs = torch.as_tensor(np.full((batch, *sig.obs_shape), fill, dtype=dtype))
    if sig.recurrent:
        return obs, torch.zeros(batch, sig.state_size)
    return (obs,)


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence the exporters' deprecation and tracer warnings (shape checks traced as
    constants: the graph is checked by :func:`check_parity` instead)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


@contextlib.contextmanager
def _quiet_logging() -> Iterator[None]:
    """Hold back the root logger's warnings (onnxruntime.quantization logs through it)."""
    import logging

    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        yield
    finally:
        root.setLevel(level)


def _export_torchscript(model: nn.Module, inputs: tuple, sig: PolicySignature, path: Path) -> None:
    names = sig.input_names + sig.output_names
    with _quiet():
        torch.onnx.export(
            model,
            inputs,
            str(path),
            dynamo=False,
            input_names=sig.input_names,
            output_names=sig.output_names,
            dynamic_axes={name: {0: "batch"} for name in names},
            opset_version=OPSET,
            do_constant_folding=True,
        )


def _export_dynamo(model: nn.Module, inputs: tuple, sig: PolicySignature, path: Path) -> None:
    batch = torch.export.Dim("batch")
    # The exporter prints its progress: keep stdout for the command's (JSON) output.
    with _quiet(), contextlib.redirect_stdout(io.StringIO()):
        program = torch.onnx.export(
            model,
            inputs,
            dynamo=True,
            input_names=sig.input_names,
            output_names=sig.output_names,
            dynamic_shapes=tuple({0: batch} for _ in inputs),
            opset_version=max(OPSET, 18),
            verbose=False,
        )
        program.save(str(path))


EXPORTERS = {"torchscript": _export_torchscript, "dynamo": _export_dynamo}
"""The exporters, in the order they are tried."""


def export_graph(
    policy: nn.Module,
    path: str | Path,
    sig: PolicySignature,
    metadata: dict[str, Any] | None = None,
    exporters: Sequence[str] = tuple(EXPORTERS),
) -> str:
    """Write ``policy`` (wrapped by :class:`ExportablePolicy`) to ``path`` (not atomically:
    :func:`export_run` writes a temporary file) with ``metadata`` as ``metadata_props``;
    returns the name of the exporter that worked. ExportError naming every exporter's failure
    when none does."""
    import onnx

    model = ExportablePolicy(policy, sig.discrete, sig.recurrent).eval()
    inputs = example_inputs(sig)
    failures = []
    for name in exporters:
        try:
            EXPORTERS[name](model, inputs, sig, Path(path))
            proto = onnx.load(str(path))
            onnx.checker.check_model(proto)
        except Exception as err:  # noqa: BLE001  (any exporter failure: try the next one)
            first = str(err).strip().splitlines()[0] if str(err).strip() else ""
            failures.append(f"{name} exporter: {type(err).__name__}: {first[:300]}")
            continue
        _set_metadata(proto, metadata or {})
        onnx.save(proto, str(path))
        return name
    raise ExportError("; ".join(failures))


def _set_metadata(proto: Any, metadata: dict[str, Any]) -> None:
    proto.producer_name = "kerb"
    del proto.metadata_props[:]
    for key, value in metadata.items():
        entry = proto.metadata_props.add()
        entry.key = str(key)
        entry.value = value if isinstance(value, str) else json.dumps(value, default=str)


def read_opset(path: str | Path) -> int:
    """The default-domain opset of an ONNX file."""
    import onnx

    proto = onnx.load(str(path), load_external_data=False)
    return next(int(o.version) for o in proto.opset_import if o.domain in ("", "ai.onnx"))


def read_metadata(path: str | Path) -> dict[str, str]:
    """The ``metadata_props`` of an ONNX file as a dict of strings."""
    import onnx

    proto = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in proto.metadata_props}


# --- onnxruntime ----------------------------------------------------------------------------


def ort_session(path: str | Path, threads: int = 1) -> Any:
    """An onnxruntime CPU session of ``path`` with ``threads`` intra-op threads."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def _run_ort(session: Any, sig: PolicySignature, inputs: Sequence[np.ndarray]) -> list[np.ndarray]:
    feed = dict(zip(sig.input_names, inputs, strict=True))
    return session.run(sig.output_names, feed)


def _run_torch(
    model: ExportablePolicy, sig: PolicySignature, inputs: Sequence[np.ndarray]
) -> list[np.ndarray]:
    with torch.no_grad():
        outs = model(*(torch.as_tensor(np.ascontiguousarray(x)) for x in inputs))
    return [o.numpy() for o in outs]


# --- observations ---------------------------------------------------------------------------


@dataclass
class Rollout:
    """Observations (T, B, ...) and episode starts (T, B) of a seeded rollout."""

    obs: np.ndarray
    starts: np.ndarray


def rollout_observations(
    policy: ExportablePolicy,
    sig: PolicySignature,
    env_id: str,
    env_options: dict[str, Any],
    *,
    table: np.ndarray | None = None,
    steps: int = 12,
    batch: int = 8,
    seed: int = 0,
    noise: float = 0.3,
) -> Rollout:
    """``steps`` observations of ``batch`` sub-environments of ``env_id`` reset with ``seed``,
    driven by ``policy`` (through the tile ``table`` for a discrete policy) with seeded
    exploration: Gaussian noise of ``noise`` half-ranges on continuous actions, a uniform
    random tile with probability ``noise`` on discrete ones. Half-way, every other
    sub-environment is reset (a new episode starts there)."""
    import kerb

    rng = np.random.default_rng(seed)
    env = kerb.make_vec(env_id, batch, **env_options)
    try:
        space = env.single_action_space
        low = np.asarray(space.low, dtype=np.float32)
        high = np.asarray(space.high, dtype=np.float32)
        obs, _ = env.reset(seed=seed)
        state = np.zeros((batch, sig.state_size), np.float32)
        starts = np.ones(batch, dtype=bool)
        all_obs, all_starts = [], []
        for _ in range(steps):
            all_obs.append(np.array(obs, dtype=sig.obs_dtype, copy=True))
            all_starts.append(starts.copy())
            inputs = [obs]
            if sig.recurrent:
                state[starts] = 0.0
                inputs.append(state)
            outs = _run_torch(policy, sig, inputs)
            if sig.recurrent:
                state = outs[-1].astype(np.float32)
            if sig.discrete:
                assert table is not None
                tiles = outs[1].astype(np.int64)
                explore = rng.random(batch) < noise
                tiles = np.where(explore, rng.integers(0, len(table), batch), tiles)
                action = table[tiles]
            else:
                half = (high - low) / 2.0
                action = outs[0] + noise * half * rng.standard_normal(outs[0].shape)
                action = np.clip(action, low, high).astype(np.float32)
            obs, _, terminated, truncated, _ = env.step(action)
            starts = np.asarray(terminated) | np.asarray(truncated)
            if len(all_obs) == steps // 2:
                # Start new episodes in every other sub-environment half-way: the recurrent
                # check then also covers the zero state at an episode start.
                mask = np.arange(batch) % 2 == 1
                obs, _ = env.reset(options={"reset_mask": mask})
                starts = starts | mask
    finally:
        env.close()
    return Rollout(np.stack(all_obs), np.stack(all_starts))


def _step_outputs(run: Any, sig: PolicySignature, rollout: Rollout) -> list[list[np.ndarray]]:
    """The outputs of ``run(inputs)`` at every step of ``rollout``, a recurrent policy reading
    its own previous ``next_state`` (zeroed where an episode starts)."""
    steps, batch = rollout.starts.shape
    state = np.zeros((batch, sig.state_size), np.float32)
    per_step = []
    for t in range(steps):
        inputs = [rollout.obs[t]]
        if sig.recurrent:
            state = np.where(rollout.starts[t][:, None], 0.0, state).astype(np.float32)
            inputs.append(state)
        outs = run(inputs)
        if sig.recurrent:
            state = np.asarray(outs[-1], dtype=np.float32)
        per_step.append(outs)
    return per_step


# --- checks ---------------------------------------------------------------------------------


def check_parity(
    policy: ExportablePolicy,
    session: Any,
    sig: PolicySignature,
    rollout: Rollout,
    atol: float = PARITY_ATOL,
) -> dict[str, Any]:
    """Max abs difference between onnxruntime and PyTorch over every output, step and
    sub-environment of ``rollout`` (each recurrent side fed back its own ``next_state``), and
    over batches of one; ParityError when an output differs by more than ``atol + rtol *``
    its largest magnitude (:data:`PARITY_RTOL`)."""
    ref = _step_outputs(lambda x: _run_torch(policy, sig, x), sig, rollout)
    got = _step_outputs(lambda x: _run_ort(session, sig, x), sig, rollout)
    # Batches of one (the deployed case) from the first observation.
    first = [rollout.obs[0][:1]]
    if sig.recurrent:
        first.append(np.zeros((1, sig.state_size), np.float32))
    ref.append(_run_torch(policy, sig, first))
    got.append(_run_ort(session, sig, first))
    diffs = {name: 0.0 for name in sig.output_names if name != "action" or not sig.discrete}
    scales = dict.fromkeys(diffs, 0.0)
    mismatched = untied = 0
    for r_step, g_step in zip(ref, got, strict=True):
        for name, r, g in zip(sig.output_names, r_step, g_step, strict=True):
            if r.shape != g.shape:
                raise ParityError(f"output {name}: onnxruntime shape {g.shape}, torch {r.shape}")
            if name == "action" and sig.discrete:
                # A different greedy tile is only a tie within tolerance, never a real difference.
                rows = np.flatnonzero(r != g)
                q = r_step[0]
                tol = 2 * (atol + PARITY_RTOL * float(np.max(np.abs(q), initial=0.0)))
                mismatched += rows.size
                untied += int(np.sum(q[rows, g[rows]] < q[rows].max(axis=-1) - tol))
            else:
                diffs[name] = max(diffs[name], float(np.max(np.abs(r - g), initial=0.0)))
                scales[name] = max(scales[name], float(np.max(np.abs(r), initial=0.0)))
    tols = {name: atol + PARITY_RTOL * scales[name] for name in diffs}
    max_diff = max(diffs.values())
    steps, batch = rollout.starts.shape
    result = {
        "max_abs_diff": max_diff,
        "max_abs_diff_per_output": diffs,
        "atol": atol,
        "rtol": PARITY_RTOL,
        "tolerance_per_output": tols,
        "steps": int(steps),
        "batch": int(batch),
        "episode_starts": int(rollout.starts[1:].sum()),
    }
    if sig.discrete:
        result["action_mismatches"] = mismatched
    if any(not diffs[name] <= tols[name] for name in diffs) or untied:
        limits = {name: float(f"{tols[name]:.3g}") for name in diffs}
        raise ParityError(
            f"onnxruntime and PyTorch differ by {max_diff:.3g} (max abs; per output {diffs}; "
            f"{untied} greedy tile(s) differ without a tie), more than the tolerance "
            f"{atol:g} + {PARITY_RTOL:g} x max|output| ({limits})"
        )
    return result


def _gemm_to_matmul(proto: Any) -> int:
    """Rewrite ``Gemm(A, W, C)`` with a constant W (alpha = beta = 1, A not transposed) as
    ``MatMul(A, W') + C``: onnxruntime's dynamic quantisation quantises MatMul, not Gemm.
    Returns the number of nodes rewritten."""
    from onnx import helper, numpy_helper

    graph = proto.graph
    inits = {init.name: init for init in graph.initializer}
    nodes, rewritten = [], 0
    for node in graph.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        if (
            node.op_type != "Gemm"
            or node.input[1] not in inits
            or attrs.get("transA", 0)
            or attrs.get("alpha", 1.0) != 1.0
            or attrs.get("beta", 1.0) != 1.0
        ):
            nodes.append(node)
            continue
        weight = numpy_helper.to_array(inits[node.input[1]])
        if attrs.get("transB", 0):
            weight = weight.T
        w_name = f"{node.input[1]}__kerb_matmul_{rewritten}"
        graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(weight), w_name))
        has_bias = len(node.input) > 2 and node.input[2] != ""
        mm_out = f"{node.output[0]}__kerb_matmul" if has_bias else node.output[0]
        name = node.name or f"gemm_{rewritten}"
        nodes.append(helper.make_node("MatMul", [node.input[0], w_name], [mm_out], name=name))
        if has_bias:
            add = helper.make_node("Add", [mm_out, node.input[2]], [node.output[0]])
            add.name = f"{name}__bias"
            nodes.append(add)
        rewritten += 1
    del graph.node[:]
    graph.node.extend(nodes)
    used = {name for node in graph.node for name in node.input}
    keep = [init for init in graph.initializer if init.name in used]
    del graph.initializer[:]
    graph.initializer.extend(keep)
    return rewritten


INT8_OPS = ("MatMul", "Conv")
"""Operators whose weights ``--int8`` quantises (a Gemm is rewritten as MatMul first)."""


def quantize_int8(
    src: str | Path, dst: str | Path, float_first: bool = False
) -> tuple[list[str], list[str]]:
    """``quantize_dynamic`` of ``src`` into ``dst``: int8 weights, activations quantised at run
    time. A convolution onnxruntime cannot run with int8 weights (ConvInteger takes uint8) is
    left in float. ``float_first`` keeps the first matrix product or convolution (the one that
    reads the observation, whose channels span the widest ranges) in float. Returns the
    operator types quantised and the names of the nodes kept in float."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    proto = onnx.load(str(src))
    _gemm_to_matmul(proto)
    with tempfile.TemporaryDirectory(prefix="kerb-int8-") as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        onnx.save(proto, str(prepared))
        for ops in (INT8_OPS, ("MatMul",)):
            candidates = [node for node in proto.graph.node if node.op_type in ops]
            kept = [candidates[0].name] if float_first and candidates else []
            if len(candidates) <= len(kept):
                continue
            with _quiet(), _quiet_logging():
                quantize_dynamic(
                    str(prepared), str(dst), op_types_to_quantize=list(ops),
                    weight_type=QuantType.QInt8, nodes_to_exclude=kept,
                )  # fmt: skip
            try:
                ort_session(dst)
            except Exception:  # noqa: BLE001  (an operator without an int8 kernel: fewer ops)
                continue
            quantized = onnx.load(str(dst))
            ops = tuple(op for op in ops if any(n.op_type == op for n in candidates[len(kept) :]))
            # quantize_dynamic keeps the metadata of its input: rewrite it from the source.
            _set_metadata(quantized, {p.key: p.value for p in proto.metadata_props})
            entry = quantized.metadata_props.add()
            note = f" ({', '.join(kept)} kept in float)" if kept else ""
            entry.key, entry.value = (
                "quantization",
                f"dynamic int8 weights of {', '.join(ops)}{note}",
            )
            onnx.save(quantized, str(dst))
            return list(ops), kept
    raise ExportError("no operator of the graph could be quantised to int8 by onnxruntime")


def int8_cost(
    float_session: Any,
    int8_session: Any,
    sig: PolicySignature,
    rollout: Rollout,
    table: np.ndarray | None = None,
) -> dict[str, Any]:
    """The accuracy cost of the int8 model against the float one on ``rollout`` (each fed back
    its own state): max and mean |action difference| (of the tiles' continuous actions for a
    discrete policy, plus the share of greedy tiles that change and the Q-value differences)."""
    ref = _step_outputs(lambda x: _run_ort(float_session, sig, x), sig, rollout)
    got = _step_outputs(lambda x: _run_ort(int8_session, sig, x), sig, rollout)
    names = sig.output_names
    action_ref = np.stack([step[names.index("action")] for step in ref])
    action_got = np.stack([step[names.index("action")] for step in got])
    result: dict[str, Any] = {}
    if sig.discrete:
        assert table is not None
        diff = np.abs(table[action_ref] - table[action_got])
        q_ref = np.stack([step[0] for step in ref])
        q_got = np.stack([step[0] for step in got])
        result["argmax_changed_share"] = float(np.mean(action_ref != action_got))
        result["max_abs_q_diff"] = float(np.max(np.abs(q_ref - q_got)))
        result["mean_abs_q_diff"] = float(np.mean(np.abs(q_ref - q_got)))
    else:
        diff = np.abs(action_ref - action_got)
    result["max_abs_action_diff"] = float(np.max(diff))
    result["mean_abs_action_diff"] = float(np.mean(diff))
    return result


# --- a run ----------------------------------------------------------------------------------


def int8_path(path: str | Path) -> Path:
    """``policy.onnx`` -> ``policy.int8.onnx``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.int8{path.suffix or '.onnx'}")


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
    import kerb
    from kerb.train.checkpoint import read_train_state, resolve_checkpoint
    from kerb.train.config import action_tiling, read_run_config
    from kerb.train.evaluate import load_agent

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir} does not exist: not a kerb run directory")
    read_run_config(run_dir)  # a clear error for a directory that is not a run
    # Resolve "latest" once: a run still training may write a newer checkpoint meanwhile.
    folder = resolve_checkpoint(run_dir, checkpoint)
    step = int(read_train_state(folder)["step"])
    agent, cfg = load_agent(run_dir, str(folder))
    net = str(getattr(agent.config, "net", "mlp"))
    what = f"--algo {cfg.algo} net={net}"
    policy = agent.policy()
    if not isinstance(policy, nn.Module):
        raise ExportError(f"{what}: the policy is a {type(policy).__name__}, not a torch module")
    policy.eval()
    probe = kerb.make_vec(cfg.env_id, 1, **cfg.env_options)
    try:
        obs_space, action_space = probe.single_observation_space, probe.single_action_space
    finally:
        probe.close()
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
