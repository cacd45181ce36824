"""Child processes that end with their parent, whatever killed it.

Linux delivers a chosen signal to a process when the thread that started it exits
(``prctl(PR_SET_PDEATHSIG)``), SIGKILL included. kerb's children ask for it first thing: pool
workers in their initializer, TORCS's launcher between fork and exec, and TORCS itself from the
kerb_scr module. Elsewhere (macOS) these calls do nothing and say so by returning False.
Processes that others start below kerb (Ray's agents) are watched by a guard instead:
:func:`descendants_guarded`.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
from collections.abc import Iterator

_PR_SET_PDEATHSIG = 1
_libc: ctypes.CDLL | None = None


def _prctl() -> ctypes._CFuncPtr | None:
    global _libc
    if not sys.platform.startswith("linux"):
        return None
    if _libc is None:
        # The process's own symbols (libc is among them): no ctypes.util.find_library, which
        # runs ldconfig in a subprocess, as it would in a preexec_fn between fork and exec.
        _libc = ctypes.CDLL(None, use_errno=True)
    return _libc.prctl


_prctl()  # resolved now, not first in a forked child (where dlopen may find its lock held)


def die_with_parent(parent_pid: int | None = None, sig: int = signal.SIGKILL) -> bool:
    """Have ``sig`` sent to this process when its parent dies; True where the OS supports it.

    ``parent_pid`` is the pid the caller expects as its parent: when the parent has already died
    (this process was re-parented before the request took effect) the process exits at once.
    """
    prctl = _prctl()
    if prctl is None:
        return False
    if prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"prctl(PR_SET_PDEATHSIG) failed: {os.strerror(err)}")
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(128 + int(sig))
    return True


_GUARD = r"""
import os, signal, sys, time
parent, me = int(sys.argv[1]), os.getpid()

def table():
    rows = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as fh:
                    stat = fh.read()
            except OSError:
                continue
            f = stat[stat.rfind(")") + 2:].split()
            if f[0] != "Z":
                rows[int(name)] = (int(f[1]), f[19])
    return rows

def below(rows):
    found, frontier = {}, {parent}
    while frontier:
        frontier = {p for p, (pp, _) in rows.items() if pp in frontier and p not in found}
        found.update((p, rows[p][1]) for p in frontier)
    found.pop(me, None)
    return found

known = {}
while os.getppid() == parent:
    known = below(table())
    time.sleep(float(sys.argv[2]))
rows = table()
for pid, start in known.items():
    if pid in rows and rows[pid][1] == start:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
"""


@contextlib.contextmanager
def descendants_guarded(poll_s: float = 0.5) -> Iterator[subprocess.Popen | None]:
    """While inside, a small guard process watches this process's descendants (every
    ``poll_s``) and SIGKILLs them if this process dies: for children started by others that
    outlive their parent (Ray's agents do). On a normal exit the guard is stopped and kills
    nothing. Linux only (elsewhere: yields None)."""
    if not sys.platform.startswith("linux"):
        yield None
        return
    guard = subprocess.Popen(
        [sys.executable, "-S", "-c", _GUARD, str(os.getpid()), f"{poll_s:g}"],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        yield guard
    finally:
        guard.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            guard.wait(timeout=5)
