"""One logger for a run: namespaced scalars to ``metrics.jsonl`` and TensorBoard.

Every line of ``metrics.jsonl`` is one JSON object ``{"step", "wall_time_s", key: value, ...}``
holding everything logged at that step, so steps strictly increase from line to line. Keys are
namespaced: ``charts/`` (episodes, throughput, schedules), ``losses/`` and ``eval/``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from kerb.errors import ConfigError, RunDirError
from kerb.fileio import atomic_write_text, naming

METRICS_FILE = "metrics.jsonl"
NAMESPACES = ("charts", "losses", "eval")


def _check_key(key: str) -> None:
    ns, sep, name = key.partition("/")
    if not sep or not name or ns not in NAMESPACES:
        raise ValueError(
            f"metric key {key!r} must be namespaced as one of "
            f"{', '.join(n + '/...' for n in NAMESPACES)}"
        )


def _number(value: Any) -> float | None:
    x = float(value)
    return x if math.isfinite(x) else None


def read_metrics(run_dir: str | Path) -> list[dict[str, Any]]:
    """The lines of a run's ``metrics.jsonl`` (a truncated last line is skipped)."""
    path = Path(run_dir) / METRICS_FILE
    if not path.is_file():
        raise RunDirError(f"{path} does not exist: no metrics logged in {run_dir}")
    rows = []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and "step" in row:
            rows.append(row)
    return rows


class Logger:
    """Collects the scalars of one step and writes them as one line (and TensorBoard events)
    once a later step is logged, on :meth:`flush` and on :meth:`close`; the files reach the
    disk at least every ``flush_every_s`` seconds while lines are written.

    With ``resume_step`` the existing ``metrics.jsonl`` is cut back to the lines at or before that
    step and appended to, and TensorBoard purges the events after it, so curves stay consistent
    with the checkpoint the run resumed from.
    """

    def __init__(
        self,
        run_dir: str | Path,
        *,
        resume_step: int | None = None,
        tensorboard: bool = True,
        flush_every_s: float = 5.0,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.run_dir / METRICS_FILE
        self._last_step = -1
        if resume_step is not None:
            self._truncate(resume_step)
            self._last_step = resume_step
        elif self.path.exists():
            raise ConfigError(f"{self.path} exists already; resume the run or pick a new one")
        self._file = open(self.path, "a", buffering=1 << 16)  # noqa: SIM115
        self._pending_step: int | None = None
        self._pending: dict[str, float | None] = {}
        self._pending_wall = 0.0
        self._known: set[str] = set()
        self._flush_every_s = flush_every_s
        self._last_flush = time.monotonic()
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            purge = None if resume_step is None else resume_step + 1
            self._tb = SummaryWriter(
                log_dir=str(self.run_dir), purge_step=purge, flush_secs=max(flush_every_s, 1.0)
            )

    def _truncate(self, step: int) -> None:
        if not self.path.exists():
            return
        keep = [row for row in read_metrics(self.run_dir) if int(row["step"]) <= step]
        atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in keep))

    def log(self, step: int, metrics: Mapping[str, Any], wall_time_s: float) -> None:
        """Record ``metrics`` (namespaced keys, numbers) at ``step``; a key logged twice at one
        step keeps the last value."""
        if self._pending_step is not None and step != self._pending_step:
            self._write()
        if step <= self._last_step and self._pending_step is None:
            raise ValueError(f"step {step} logged after step {self._last_step}")
        for key in metrics:
            if key not in self._known:
                _check_key(key)
                self._known.add(key)
        self._pending_step = step
        self._pending_wall = wall_time_s
        for key, value in metrics.items():
            self._pending[key] = _number(value)

    def _write(self) -> None:
        step = self._pending_step
        if step is None:
            return
        row: dict[str, Any] = {"step": step, "wall_time_s": round(self._pending_wall, 3)}
        row.update(self._pending)
        try:
            self._file.write(json.dumps(row) + "\n")
        except OSError as err:
            raise naming(err, self.path) from err
        if self._tb is not None:
            for key, value in self._pending.items():
                if value is not None:
                    self._tb.add_scalar(key, value, step, walltime=None)
        self._last_step = step
        self._pending_step = None
        self._pending = {}
        now = time.monotonic()
        if now - self._last_flush >= self._flush_every_s:
            self._flush_file()
            self._last_flush = now

    def _flush_file(self, *, fsync: bool = False) -> None:
        try:
            self._file.flush()
            if fsync:
                os.fsync(self._file.fileno())
        except OSError as err:
            raise naming(err, self.path) from err

    def flush(self, *, fsync: bool = False) -> None:
        """Write the pending step and flush the files (``fsync``: to the disk)."""
        self._write()
        self._flush_file(fsync=fsync)
        if self._tb is not None:
            try:
                self._tb.flush()
            except OSError as err:
                raise naming(err, self.run_dir) from err

    def close(self) -> None:
        """Flush and close the files."""
        if self._file.closed:
            return
        self.flush(fsync=True)
        self._file.close()
        if self._tb is not None:
            self._tb.close()

    def abandon(self) -> None:
        """Close the files after a failed write, keeping what reached them (no more writes:
        the disk may be full); never raises."""
        with contextlib.suppress(OSError):
            self._file.close()
        if not self._file.closed:
            # A failed flush leaves the buffer full: drop it with the descriptor.
            with contextlib.suppress(OSError):
                os.close(self._file.fileno())
        if self._tb is not None:
            with contextlib.suppress(Exception):
                self._tb.close()

    def __enter__(self) -> Logger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
