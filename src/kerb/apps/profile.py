"""``kerb profile DIR``: what one decision of a run's policy costs on a CPU.

Multiply-accumulates are counted by :func:`kerb.nets.macs.count_macs` (torch's FLOP counter:
matrix products, convolutions, attention; element-wise work such as activations is not
counted), over one decision of the deterministic policy for one observation: a feed-forward
policy's forward pass, or one step of a recurrent policy from its state. Latency is the median
and 90th percentile wall time of that call with one torch thread (``latency_ms_cpu``) and, for
a run, of the same decision exported to ONNX (:mod:`kerb.apps.export`) and run by onnxruntime with
one intra-op thread (``latency_ms_onnx``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from kerb.agents.common import cpu_module
from kerb.nets.compose import RecurrentPolicy
from kerb.nets.macs import count_macs, count_params, latency_ms


def decision_inputs(policy: torch.nn.Module, obs_shape: tuple[int, ...], obs_dtype: Any) -> tuple:
    """The arguments of one decision for one observation (a mid-range observation; the zero
    state for a recurrent policy)."""
    dtype = np.dtype(obs_dtype)
    fill = 128 if dtype == np.uint8 else 0.0
    obs = torch.as_tensor(np.full((1, *obs_shape), fill, dtype=dtype))
    if isinstance(policy, RecurrentPolicy):
        return obs, policy.net.initial_state(1)
    return (obs,)


def profile_policy(
    policy: torch.nn.Module, obs_shape: tuple[int, ...], obs_dtype: Any, repeats: int = 200
) -> dict[str, Any]:
    """``macs_per_decision``, ``params``, ``latency_ms_cpu`` (median) and
    ``latency_ms_cpu_p90`` of one decision of ``policy``."""
    policy.eval()
    inputs = decision_inputs(policy, obs_shape, obs_dtype)
    macs = count_macs(policy, *inputs)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            timing = latency_ms(lambda: policy(*inputs), repeats=repeats, warmup=10)
    finally:
        torch.set_num_threads(threads)
    return {
        "macs_per_decision": int(macs),
        "params": int(count_params(policy)),
        "latency_ms_cpu": round(timing["median"], 4),
        "latency_ms_cpu_p90": round(timing["p90"], 4),
        "recurrent": isinstance(policy, RecurrentPolicy),
        "state_size": int(inputs[1].shape[1]) if len(inputs) > 1 else 0,
    }


def profile_run(run_dir: str | Path, checkpoint: str | int = "latest") -> dict[str, Any]:
    """:func:`profile_policy` of a run's checkpoint, with the run's algorithm, env and net."""
    from kerb.envs.vector_env import env_spaces
    from kerb.train.evaluate import load_agent

    agent, cfg = load_agent(run_dir, checkpoint, device="cpu")
    space, _ = env_spaces(cfg.env_id, **cfg.env_options)
    policy = cpu_module(agent.policy())  # the latencies are the CPU's
    result = profile_policy(policy, tuple(space.shape), space.dtype)
    result.update(profile_onnx(policy, tuple(space.shape), space.dtype, agent.discrete))
    net = getattr(agent.config, "net", "mlp")
    return {
        "run_dir": str(run_dir),
        "algo": cfg.algo,
        "env_id": cfg.env_id,
        "net": net,
        "obs_shape": list(space.shape),
        **result,
    }


def profile_onnx(
    policy: torch.nn.Module,
    obs_shape: tuple[int, ...],
    obs_dtype: Any,
    discrete: bool,
    repeats: int = 200,
) -> dict[str, Any]:
    """``latency_ms_onnx`` (median) and ``latency_ms_onnx_p90`` of one decision of ``policy``
    in onnxruntime (batch 1, one intra-op thread); both None and ``onnx_error`` the reason
    when the policy cannot be exported or onnxruntime is missing."""
    try:
        from kerb.apps.export import onnx_latency

        timing = onnx_latency(policy, obs_shape, obs_dtype, discrete, repeats=repeats)
    except (ImportError, ValueError, RuntimeError) as err:
        return {"latency_ms_onnx": None, "latency_ms_onnx_p90": None, "onnx_error": str(err)}
    return {
        "latency_ms_onnx": round(timing["median"], 4),
        "latency_ms_onnx_p90": round(timing["p90"], 4),
    }
