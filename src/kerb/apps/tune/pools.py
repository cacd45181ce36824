"""Where the rungs of ``kerb tune`` run: worker processes of this machine, or Ray tasks on a
cluster. Both take a task and hand back (key, result or exception) as rungs finish."""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Hashable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

from kerb.procs import die_with_parent

Done = tuple[Hashable, Any, BaseException | None]
"""(key, result, error): a finished task, its result or the exception it raised."""


class LocalPool:
    """``workers`` spawned processes that end with this one (SIGKILL included)."""

    def __init__(self, fn: Callable[[Any], Any], workers: int) -> None:
        self.fn = fn
        self.slots = workers
        self._pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=die_with_parent,
            initargs=(os.getpid(),),
        )
        self._running: dict[Future, Hashable] = {}

    def submit(self, key: Hashable, task: Any) -> None:
        self._running[self._pool.submit(self.fn, task)] = key

    def next_done(self) -> Done:
        done, _ = wait(self._running, return_when=FIRST_COMPLETED)
        fut = next(iter(done))
        key = self._running.pop(fut)
        err = fut.exception()
        return key, None if err is not None else fut.result(), err

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


class RayPool:
    """Ray tasks of ``cpus`` CPUs each; as many at once as the cluster has CPUs for."""

    def __init__(self, ray: Any, fn: Callable[[Any], Any], cpus: float) -> None:
        self.ray = ray
        self._remote = ray.remote(num_cpus=cpus, max_retries=3)(fn)
        total = float(ray.cluster_resources().get("CPU", 1.0))
        self.slots = max(1, int(total // cpus))
        self._running: dict[Any, Hashable] = {}

    def submit(self, key: Hashable, task: Any) -> None:
        self._running[self._remote.remote(task)] = key

    def next_done(self) -> Done:
        done, _ = self.ray.wait(list(self._running), num_returns=1)
        key = self._running.pop(done[0])
        try:
            return key, self.ray.get(done[0]), None
        except Exception as err:  # noqa: BLE001 -- handed to the caller
            return key, None, err

    def close(self) -> None:
        for ref in self._running:
            self.ray.cancel(ref, force=True)
