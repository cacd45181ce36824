"""Small MLPs run in numpy for batches of one: a decision of a 2x32 policy costs a few
microseconds instead of torch's per-call overhead (about 20 us per module), which is most of
an evaluation episode's time.

:func:`numpy_forward` converts a module built of ``nn.Linear``, ``ReLU``, ``Tanh``, ``ELU``,
``Identity``, ``nn.Sequential`` and :class:`kerb.nets.mlp.MLPEncoder` into a function of
float32 arrays (B, in) -> (B, out) holding copies of the weights; any other module gives None
(the caller keeps torch). The copies are taken once: rebuild after the weights change.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from torch import nn

from kerb.nets.mlp import MLPEncoder

ArrayFn = Callable[[np.ndarray], np.ndarray]


def _linear(layer: nn.Linear) -> ArrayFn:
    w = layer.weight.detach().cpu().numpy().T.astype(np.float32, copy=True)
    b = (
        layer.bias.detach().cpu().numpy().astype(np.float32, copy=True)
        if layer.bias is not None
        else np.zeros(w.shape[1], np.float32)
    )
    return lambda x: x @ w + b


def _elu(alpha: float) -> ArrayFn:
    return lambda x: np.where(x > 0, x, alpha * np.expm1(np.minimum(x, 0.0))).astype(np.float32)


def numpy_forward(module: nn.Module) -> ArrayFn | None:
    """``module``'s forward pass as a numpy function, or None when it holds a layer this does
    not know."""
    if isinstance(module, nn.Linear):
        return _linear(module)
    if isinstance(module, nn.ReLU):
        return lambda x: np.maximum(x, 0.0)
    if isinstance(module, nn.Tanh):
        return np.tanh
    if isinstance(module, nn.ELU):
        return _elu(float(module.alpha))
    if isinstance(module, nn.Identity):
        return lambda x: x
    if isinstance(module, MLPEncoder):
        inner = numpy_forward(module.net)
        if inner is None:
            return None
        return lambda x: inner(x.reshape(x.shape[0], -1).astype(np.float32, copy=False))
    if isinstance(module, nn.Sequential):
        steps = [numpy_forward(m) for m in module]
        if any(s is None for s in steps):
            return None

        def run(x: np.ndarray) -> np.ndarray:
            for step in steps:
                x = step(x)  # type: ignore[misc]
            return x

        return run
    return None
