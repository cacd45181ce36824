"""What a failed write into a run directory tells the user: one line naming the path, the cause,
the checkpoint that is still good and how to go on.

A full disk, a read-only file system, a quota and a run directory deleted (or replaced) while
the run writes into it all end ``kerb train`` this way; nothing written before is touched.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

from kerb.errors import RunDirError

_NO_ROOM = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}
_NOT_WRITABLE = {errno.EROFS, errno.EACCES, errno.EPERM}


class RunDirWriteError(RunDirError):
    """A write into a run directory failed (no space, read-only, deleted); ``errno`` kept."""

    def __init__(self, message: str, code: int | None) -> None:
        super().__init__(message)
        self.code = code


def dir_identity(path: Path) -> tuple[int, int] | None:
    """(device, inode) of a directory, None when it does not exist."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino


def run_dir_gone(run_dir: Path, identity: tuple[int, int] | None) -> RunDirWriteError | None:
    """The error for a run directory deleted or replaced since ``identity`` was taken."""
    now = dir_identity(run_dir)
    if identity is None or now == identity:
        return None
    what = "deleted" if now is None else "replaced by another directory"
    return RunDirWriteError(
        f"the run directory {run_dir} was {what} while training; nothing more is written "
        "(the run is lost unless it was copied: start it again with a new --out)",
        errno.ENOENT,
    )


def concerns(err: OSError, run_dir: Path, identity: tuple[int, int] | None) -> bool:
    """Whether ``err`` is a failure of the run directory (a path in it, or the directory gone)
    rather than of something else the run reads."""
    if identity is not None and dir_identity(run_dir) != identity:
        return True
    if not err.filename:
        return False
    try:
        Path(os.path.abspath(err.filename)).relative_to(os.path.abspath(run_dir))
    except ValueError:
        return False
    return True


def write_failure(
    err: OSError,
    run_dir: Path,
    *,
    last_checkpoint: Path | None,
    identity: tuple[int, int] | None = None,
    resumable: bool = True,
) -> RunDirWriteError:
    """The one-line error for ``err``, an OSError raised while writing into ``run_dir``."""
    gone = run_dir_gone(run_dir, identity) if identity is not None else None
    if gone is not None:
        return gone
    if not run_dir.exists() and err.errno == errno.ENOENT:
        return RunDirWriteError(
            f"the run directory {run_dir} was deleted while training; nothing more is written",
            err.errno,
        )
    path = err.filename or run_dir
    cause = os.strerror(err.errno) if err.errno else str(err)
    if err.errno in _NO_ROOM:
        fix = "free some space"
    elif err.errno in _NOT_WRITABLE:
        fix = "make it writable"
    else:
        fix = "fix the cause"
    if last_checkpoint is not None and resumable:
        kept = (
            f"the last good checkpoint {last_checkpoint.name} is intact and `latest` names it; "
            f"{fix}, then continue with `kerb train --resume {run_dir}`"
        )
    elif resumable:
        kept = f"no checkpoint was completed; {fix} and start the run again"
    else:
        kept = f"what was written before is intact; {fix}"
    return RunDirWriteError(f"cannot write {path}: {cause}; {kept}", err.errno)
