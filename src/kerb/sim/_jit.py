"""Compiling numba kernels: serial and parallel from one source, and caches keyed on constants.

Numba keys an on-disk (``cache=True``) compilation on the function's own source file and
bytecode only, not on the globals it reads. A kernel that reads constants defined in another
module (the column numbers of a parameter vector derived from a config written in another
file, say) would keep running a stale compilation after that module changed. Passing a
``key`` (a :func:`fingerprint` of those constants) puts it in the function's qualified name,
hence in the cache file's name, so such a change compiles afresh.
"""

from __future__ import annotations

import hashlib
import types
from collections.abc import Callable
from typing import Any

from numba import njit

PARALLEL_MIN_CARS = 256
"""Worlds, car and traffic steps with at least this many cars run the parallel kernels (below
it, numba's thread start-up costs more than it saves)."""


def fingerprint(*values: Any) -> str:
    """A short hex digest of the ``repr`` of ``values`` (for a cache ``key``)."""
    return hashlib.sha256(repr(values).encode()).hexdigest()[:12]


def _renamed(fn: Callable[..., Any], suffix: str) -> types.FunctionType:
    """A copy of ``fn`` with its own qualified name, so numba's on-disk cache keeps the two
    compilations apart."""
    copy = types.FunctionType(
        fn.__code__, fn.__globals__, fn.__name__ + suffix, fn.__defaults__, fn.__closure__
    )
    copy.__qualname__ = fn.__qualname__ + suffix
    copy.__module__ = fn.__module__
    copy.__doc__ = fn.__doc__
    return copy


def cached_njit(key: str = "") -> Callable[[Callable[..., Any]], Any]:
    """A decorator: ``njit(cache=True)`` with the on-disk cache also keyed on ``key``."""

    def decorate(fn: Callable[..., Any]) -> Any:
        return njit(cache=True)(_renamed(fn, f"_{key}") if key else fn)

    return decorate


def serial_and_parallel(fn: Callable[..., Any], key: str = "") -> tuple[Any, Any]:
    """(serial, parallel) numba compilations of a kernel written with ``numba.prange``; their
    on-disk caches are also keyed on ``key``."""
    tail = f"_{key}" if key else ""
    serial = njit(cache=True)(_renamed(fn, "_serial" + tail))
    parallel = njit(cache=True, parallel=True)(_renamed(fn, "_parallel" + tail))
    return serial, parallel
