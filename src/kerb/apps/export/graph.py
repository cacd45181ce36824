"""The exported graph: its signature (inputs, outputs, state), the ONNX exporters, metadata and
onnxruntime sessions. The layout is described in :mod:`kerb.apps.export`."""

from __future__ import annotations

import contextlib
import io
import json
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from kerb.errors import KerbError

OPSET = 17
"""ONNX opset of the exported graphs (GridSample needs 16)."""
FORMAT = "kerb-policy-1"
"""``metadata_props["format"]``: the layout of inputs, outputs and metadata described above."""
STATE_RESET = (
    "feed state = zeros(B, state_size) at the first step of every episode, then each step's "
    "next_state"
)


class ExportError(KerbError, ValueError):
    """The policy of a run cannot be exported (the reason names the algorithm and net)."""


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
