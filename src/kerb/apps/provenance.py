"""Where a result came from: commit, date, machine, versions, command, wall time.

Every result file a benchmark writes, and the demo's report, carries a ``provenance`` object,
so that each number the README quotes can be traced to the code and the machine that
produced it::

    from kerb.apps.provenance import Timer, provenance

    with Timer() as timer:
        result = measure()
    result["provenance"] = provenance(timer)

or, for a script that starts the clock itself, ``prov = provenance()`` at the start and
``finish(prov)`` before writing (adds the wall time and the load average at the end).

The fields:

- ``commit``: ``git rev-parse HEAD`` of the working tree, ``dirty`` true when
  ``git status --porcelain`` lists anything (then the numbers came from uncommitted code);
- ``date_utc``: ISO 8601, when :func:`provenance` was called;
- ``machine``: platform, ``cpu_count``, ``cpu_model`` (``/proc/cpuinfo``), the 1-minute load
  average at the start and (after :func:`finish`) at the end: on a shared machine a load
  above the number of free cores means the timings are low;
- ``versions``: python, numpy, numba, torch, gymnasium, kerb (``None`` for one not installed);
- ``command``: ``sys.argv`` as run (the script path first), ``cwd``;
- ``wall_time_s``: from a :class:`Timer` or :func:`finish`.
"""

from __future__ import annotations

import datetime as _dt
import importlib
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

VERSIONED = ("numpy", "numba", "torch", "gymnasium", "kerb")


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], capture_output=True, text=True, timeout=30, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout


def cpu_model() -> str | None:
    """The ``model name`` of the first processor in ``/proc/cpuinfo`` (None elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def load_1min() -> float | None:
    """The 1-minute load average (None where the OS has none)."""
    try:
        return round(os.getloadavg()[0], 2)
    except (AttributeError, OSError):
        return None


def versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in VERSIONED:
        try:
            out[name] = str(getattr(importlib.import_module(name), "__version__", None))
        except ImportError:
            out[name] = None
    return out


class Timer:
    """``with Timer() as t: ...``; then ``t.wall_time_s`` (perf_counter seconds)."""

    def __init__(self) -> None:
        self.start = 0.0
        self.wall_time_s: float | None = None

    def __enter__(self) -> Timer:
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall_time_s = round(time.perf_counter() - self.start, 3)


def provenance(timer: Timer | None = None) -> dict[str, Any]:
    """The provenance object of a result (see the module docstring). With a finished
    ``timer``, its wall time is recorded and the end load is read now."""
    head = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain")
    prov: dict[str, Any] = {
        "commit": head.strip() if head else None,
        "dirty": bool(status.strip()) if status is not None else None,
        "date_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": {
            "platform": platform.platform(),
            "machine": platform.machine(),
            "cpu_count": os.cpu_count(),
            "cpu_model": cpu_model(),
            "load_1min_start": load_1min(),
            "load_1min_end": None,
        },
        "versions": versions(),
        "command": list(sys.argv),
        "cwd": os.getcwd(),
        "wall_time_s": None,
        "_t0": time.perf_counter(),
    }
    if timer is not None:
        # The timer ran before this call: its start load is unknown, its end load is now.
        prov["machine"]["load_1min_start"] = None
        finish(prov, timer.wall_time_s)
    return prov


def finish(prov: dict[str, Any], wall_time_s: float | None = None) -> dict[str, Any]:
    """Record the wall time since :func:`provenance` (or ``wall_time_s``) and the end load;
    returns ``prov`` (JSON-ready)."""
    t0 = prov.pop("_t0", None)
    if wall_time_s is None and t0 is not None:
        wall_time_s = round(time.perf_counter() - t0, 3)
    prov["wall_time_s"] = wall_time_s
    prov["machine"]["load_1min_end"] = load_1min()
    return prov


def wait_for_quiet(threshold: float = 1.0, timeout_s: float = 600.0, poll_s: float = 30.0) -> dict:
    """Wait until the 1-minute load is below ``threshold`` (at most ``timeout_s``); returns
    ``{"quiet": bool, "waited_s", "load_1min"}`` for the result file."""
    start = time.monotonic()
    while True:
        load = load_1min()
        waited = round(time.monotonic() - start, 1)
        if load is None or load < threshold:
            return {"quiet": True, "waited_s": waited, "load_1min": load, "threshold": threshold}
        if waited >= timeout_s:
            return {"quiet": False, "waited_s": waited, "load_1min": load, "threshold": threshold}
        time.sleep(poll_s)
