"""Process trees and private mounts for the fault tests."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SRC = str(ROOT / "src")


def kerb_cmd(*args: str) -> list[str]:
    """The ``kerb`` command line run by this interpreter."""
    return [sys.executable, "-m", "kerb.apps.cli", *args]


def kerb_env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": SRC}


def _parents() -> dict[int, int]:
    """{pid: parent pid} of every live, non-zombie process."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2 :].split()
        if fields[0] != "Z":
            out[int(entry.name)] = int(fields[1])
    return out


def descendants(pid: int) -> set[int]:
    """The live processes below ``pid`` (children, their children, ...)."""
    parents = _parents()
    found: set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {p for p, pp in parents.items() if pp in frontier and p not in found}
        found |= frontier
    return found


def alive(pids: set[int]) -> set[int]:
    """Those of ``pids`` still running (zombies count as gone)."""
    parents = _parents()
    return {p for p in pids if p in parents}


def wait_gone(pids: set[int], timeout_s: float) -> set[int]:
    """Wait up to ``timeout_s`` for ``pids`` to end; those still running."""
    deadline = time.monotonic() + timeout_s
    left = alive(pids)
    while left and time.monotonic() < deadline:
        time.sleep(0.05)
        left = alive(pids)
    return left


def survivors(pids: set[int], timeout_s: float) -> set[int]:
    """Those of ``pids`` still running after ``timeout_s``, then killed (a failing test leaves
    no orphans behind)."""
    left = wait_gone(pids, timeout_s)
    for pid in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    return left


def private_mounts_allowed() -> str | None:
    """None where a test can mount a tmpfs in a private mount namespace, else why not."""
    if shutil.which("unshare") is None:
        return "unshare(1) is not installed"
    probe = subprocess.run(
        ["unshare", "-m", "--propagation", "private", "sh", "-c",
         "d=$(mktemp -d) && mount -t tmpfs -o size=1m tmpfs $d && umount $d && rmdir $d"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    if probe.returncode != 0:
        return f"no private tmpfs mounts here: {probe.stderr.strip() or probe.returncode}"
    return None
