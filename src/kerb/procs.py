"""Child processes that end with their parent, whatever killed it.

Linux delivers a chosen signal to a process when the thread that started it exits
(``prctl(PR_SET_PDEATHSIG)``), SIGKILL included. kerb's children ask for it first thing: pool
workers in their initializer, TORCS's launcher between fork and exec, and TORCS itself from the
kerb_scr module. Elsewhere (macOS) these calls do nothing and say so by returning False.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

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
