"""Cost of a network: multiply-accumulates, parameters and wall-clock latency of a call.

:func:`count_macs` counts what :class:`torch.utils.flop_counter.FlopCounterMode` counts: matrix
products and convolutions (linear layers, conv layers, recurrent cells, attention); elementwise
work (activations, bias additions, normalisation) is not counted.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode


def count_macs(module: nn.Module, *inputs: Any, **kwargs: Any) -> int:
    """Multiply-accumulates of one ``module(*inputs, **kwargs)`` call under ``torch.no_grad``
    (FLOPs // 2): a Linear(10, 20) on a batch of 1 is 200."""
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        module(*inputs, **kwargs)
    return int(counter.get_total_flops()) // 2


def count_params(module: nn.Module) -> int:
    """Number of parameters of ``module``, trainable or frozen (buffers excluded)."""
    return sum(p.numel() for p in module.parameters())


def latency_ms(fn: Callable[[], Any], repeats: int = 50, warmup: int = 5) -> dict[str, float]:
    """Median and 90th percentile [ms] of ``repeats`` timed calls of ``fn()`` (after ``warmup``
    untimed ones), as ``{"median": ..., "p90": ...}``. Synchronise inside ``fn`` on a GPU."""
    if repeats < 1 or warmup < 0:
        raise ValueError(f"need repeats >= 1 and warmup >= 0, got {repeats} and {warmup}")
    for _ in range(warmup):
        fn()
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        times[i] = (time.perf_counter() - t0) * 1e3
    return {"median": float(np.median(times)), "p90": float(np.percentile(times, 90))}
