"""int8 weights of an exported graph (onnxruntime's dynamic quantisation) and their measured
accuracy cost against the float graph."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from kerb.apps.export.graph import (
    ExportError,
    PolicySignature,
    _quiet,
    _quiet_logging,
    _run_ort,
    _set_metadata,
    ort_session,
)
from kerb.apps.export.parity import Rollout, _step_outputs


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


def int8_path(path: str | Path) -> Path:
    """``policy.onnx`` -> ``policy.int8.onnx``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.int8{path.suffix or '.onnx'}")
