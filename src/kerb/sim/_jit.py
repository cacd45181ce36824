"""Compiling one numba kernel twice: serial (small batches) and parallel (large batches)."""

from __future__ import annotations

import types
from collections.abc import Callable
from typing import Any

from numba import njit


def _renamed(fn: Callable[..., Any], suffix: str) -> types.FunctionType:
    """A copy of ``fn`` with its own qualified name, so numba's on-disk cache keeps the two
    compilations apart."""
    copy = types.FunctionType(
        fn.__code__, fn.__globals__, fn.__name__ + suffix, fn.__defaults__, fn.__closure__
    )
    copy.__qualname__ = fn.__qualname__ + suffix
    copy.__module__ = fn.__module__
    return copy


def serial_and_parallel(fn: Callable[..., Any]) -> tuple[Any, Any]:
    """(serial, parallel) numba compilations of a kernel written with ``numba.prange``."""
    serial = njit(cache=True)(_renamed(fn, "_serial"))
    parallel = njit(cache=True, parallel=True)(_renamed(fn, "_parallel"))
    return serial, parallel
