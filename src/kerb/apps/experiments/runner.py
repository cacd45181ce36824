"""``kerb reproduce paper``: run every unit (job x seed) of the chosen cells, in parallel
processes or as Ray tasks, resumably, then write the report.

Layout of the output directory::

    DIR/plan.json                  tier, seeds, tracks and cells of the run
    DIR/units/<job>/seed<k>/run/   the kerb run directory of one unit
    DIR/units/<job>/seed<k>/result.json   written last: the unit is finished
    DIR/units/<job>/seed<k>/error.txt     the traceback of a unit that failed
    DIR/report.md, report.json, figures/  the report (rewritten after every run)

A killed run continues where it stopped: finished units are read back, started ones resume from
their last checkpoint. Units shared by several cells (DQN and DDAC serve cells 1, 2 and 3) run once.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
import traceback
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from kerb.apps.experiments.jobs import (
    PROFILE_FILE,
    RESULT_FILE,
    ExperimentError,
    JobSpec,
    Unit,
    check_spec,
    profile_unit,
    read_json,
    read_result,
    run_unit,
    unit_dir,
)
from kerb.apps.experiments.paper_cells import Cell, cells_named, paper_jobs
from kerb.apps.experiments.ray_cluster import joined
from kerb.errors import ConfigError
from kerb.fileio import atomic_write_text
from kerb.procs import descendants_guarded, die_with_parent

PLAN_FILE = "plan.json"
ERROR_FILE = "error.txt"
DEFAULT_SEEDS = {"full": 5, "quick": 2}


def plan_units(cells: tuple[Cell, ...], seeds: list[int]) -> list[Unit]:
    """Every (job, seed) of ``cells``, once each, in the order of the cells then seeds."""
    units: list[Unit] = []
    for cell in cells:
        for seed in seeds:
            for job in cell.arms:
                if (job, seed) not in units:
                    units.append((job, seed))
    return units


def _check_plan(out: Path, plan: dict[str, Any]) -> None:
    """Write the plan of a new run; a resumed run must keep its tier and tracks."""
    path = out / PLAN_FILE
    saved = read_json(path)
    if saved is not None:
        for key in ("tier", "tracks"):
            if saved.get(key) != plan[key]:
                raise ExperimentError(
                    f"{out} was started with {key} {saved.get(key)!r}, not {plan[key]!r}: "
                    "use a new --out (or the same options) to resume"
                )
        plan = {**plan, "seeds": sorted(set(saved.get("seeds", [])) | set(plan["seeds"]))}
        plan["cells"] = [c for c in saved.get("cells", []) if c not in plan["cells"]] + list(
            plan["cells"]
        )
    atomic_write_text(path, json.dumps(plan, indent=2))


def _unit_task(spec: JobSpec, seed: int, directory: str) -> dict[str, Any]:
    """One unit in a worker process; its failure is kept next to it and re-raised."""
    path = Path(directory)
    # One unit per process: a unit that crashes its process takes no other unit with it.
    try:
        result = run_unit(spec, seed, path)
    except BaseException:
        path.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path / ERROR_FILE, traceback.format_exc())
        raise
    (path / ERROR_FILE).unlink(missing_ok=True)
    return result


def reproduce(
    out: str | Path,
    *,
    seeds: int | None = None,
    quick: bool = False,
    cells: tuple[str, ...] | None = None,
    workers: int | None = None,
    ray_address: str | None = None,
    report_only: bool = False,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run (or resume) the paper's cells into ``out`` and write its report; the report's JSON.

    ``workers`` parallel processes (default: one per CPU core), or Ray tasks of one CPU each on
    the cluster at ``ray_address`` (``out`` must then be on storage every node sees).
    ``report_only`` runs nothing and reports the units finished so far (a run in progress).
    """
    import kerb
    from kerb.apps.experiments.report import write_report
    from kerb.apps.protocol import held_out_tracks

    tier = "quick" if quick else "full"
    n_seeds = DEFAULT_SEEDS[tier] if seeds is None else seeds
    if n_seeds < 2:
        raise ConfigError(f"--seeds must be >= 2 (confidence intervals need 2 runs), got {n_seeds}")
    chosen = cells_named(cells)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tracks = tuple(held_out_tracks())
    jobs = paper_jobs(tier, tracks)
    seed_list = list(range(n_seeds))
    plan = {
        "tier": tier,
        "seeds": seed_list,
        "tracks": list(tracks),
        "cells": [c.key for c in chosen],
        "kerb_version": kerb.__version__,
    }
    _check_plan(out, plan)
    units = plan_units(chosen, seed_list)
    for job, seed in units:
        check_spec(jobs[job], seed, unit_dir(out, job, seed))
    unfinished = [u for u in units if read_result(unit_dir(out, *u)) is None]
    pending = [] if report_only else unfinished
    log(
        f"kerb reproduce paper ({tier}): {len(chosen)} cells, {len(units)} units "
        f"({len(units) - len(unfinished)} already finished), seeds {seed_list}, "
        f"tracks {list(tracks)}" + (" -- report only" if report_only else "")
    )
    t0 = time.perf_counter()
    failures: dict[str, str] = {}
    if ray_address:
        failures = _run_ray(ray_address, jobs, pending, out, log)
    else:
        failures = _run_local(workers or len(os.sched_getaffinity(0)), jobs, pending, out, log)
    results = {u: read_result(unit_dir(out, *u)) for u in units}
    profiles = _profiles(chosen, seed_list, results, out, log, measure=not report_only)
    report = write_report(
        out,
        chosen,
        jobs,
        {u: r for u, r in results.items() if r is not None},
        tier=tier,
        seeds=seed_list,
        tracks=tracks,
        session_wall_s=None if report_only else time.perf_counter() - t0,
        failures=failures,
        profiles=profiles,
    )
    log(f"report: {out / 'report.md'}")
    if failures:
        raise ExperimentError(
            f"{len(failures)} unit(s) failed: {', '.join(sorted(failures))}; see their "
            f"{ERROR_FILE}, fix the cause and run the same command again to resume"
        )
    return report


def _profiles(
    cells: tuple[Cell, ...],
    seeds: list[int],
    results: dict[Unit, Any],
    out: Path,
    log: Callable[[str], None],
    *,
    measure: bool = True,
) -> dict[str, tuple[int, dict[str, Any]]]:
    """(seed, profile) of the lowest finished seed of every arm of the profiled cells, measured
    one at a time after training (latency is wall time: nothing else of the run is running);
    without ``measure`` only the profiles measured before."""
    profiles = {}
    for cell in (c for c in cells if c.profile):
        for arm in cell.arms:
            done = [s for s in seeds if results.get((arm, s)) is not None]
            if not done or arm in profiles:
                continue
            unit = unit_dir(out, arm, done[0])
            if measure:
                log(f"  profiling {arm}/seed{done[0]} ...")
                profiles[arm] = (done[0], profile_unit(unit))
            elif (saved := read_json(unit / PROFILE_FILE)) is not None:
                profiles[arm] = (done[0], saved)
    return profiles


def _name(unit: Unit) -> str:
    return f"{unit[0]}/seed{unit[1]}"


def _run_local(
    workers: int, jobs: dict[str, JobSpec], pending: list[Unit], out: Path, log: Callable
) -> dict[str, str]:
    failures: dict[str, str] = {}
    if workers <= 1:
        for unit in pending:
            log(f"  running {_name(unit)} ...")
            try:
                _unit_task(jobs[unit[0]], unit[1], str(unit_dir(out, *unit)))
            except Exception as err:  # noqa: BLE001 -- kept in error.txt, reported at the end
                failures[_name(unit)] = f"{type(err).__name__}: {err}"
                log(f"  FAILED {_name(unit)}: {err}")
            else:
                log(f"  finished {_name(unit)}")
        return failures
    ctx = multiprocessing.get_context("spawn")
    queue = list(pending)
    while queue:
        # A worker killed from outside (out of memory) breaks the pool: its units are
        # reported, and a new pool takes the rest of the queue.
        # Workers end with this process, however it ends (SIGKILL included): none goes on
        # training a unit that a resumed run trains again.
        with ProcessPoolExecutor(
            max_workers=workers,
            mp_context=ctx,
            initializer=die_with_parent,
            initargs=(os.getpid(),),
        ) as pool:
            running: dict[Future, Unit] = {}
            try:
                while queue or running:
                    while queue and len(running) < workers:
                        unit = queue.pop(0)
                        log(f"  running {_name(unit)} ...")
                        path = str(unit_dir(out, *unit))
                        try:
                            fut = pool.submit(_unit_task, jobs[unit[0]], unit[1], path)
                        except BrokenProcessPool:
                            queue.insert(0, unit)
                            raise
                        running[fut] = unit
                    done, _ = wait(running, return_when=FIRST_COMPLETED)
                    for fut in done:
                        unit = running[fut]
                        err = fut.exception()
                        if isinstance(err, BrokenProcessPool | KeyboardInterrupt):
                            raise err
                        running.pop(fut)
                        if err is None:
                            log(f"  finished {_name(unit)}")
                        else:
                            failures[_name(unit)] = f"{type(err).__name__}: {err}"
                            log(f"  FAILED {_name(unit)}: {err}")
            except BrokenProcessPool as err:
                for unit in running.values():
                    failures[_name(unit)] = f"its worker process died ({err})"
                    log(f"  FAILED {_name(unit)}: its worker process died")
    return failures


def _run_ray(
    address: str, jobs: dict[str, JobSpec], pending: list[Unit], out: Path, log: Callable
) -> dict[str, str]:
    # A local cluster's agents outlive a killed driver: the guard ends them too.
    with descendants_guarded(), joined(address, log) as ray:
        return _gather_ray(ray, jobs, pending, out, log)


def _gather_ray(
    ray: Any, jobs: dict[str, JobSpec], pending: list[Unit], out: Path, log: Callable
) -> dict[str, str]:
    task = ray.remote(num_cpus=1)(_unit_task)
    refs = {task.remote(jobs[u[0]], u[1], str(unit_dir(out, *u).resolve())): u for u in pending}
    failures: dict[str, str] = {}
    remaining = list(refs)
    while remaining:
        done, remaining = ray.wait(remaining, num_returns=1)
        unit = refs[done[0]]
        try:
            result = ray.get(done[0])
        except Exception as err:  # noqa: BLE001 -- reported at the end
            failures[_name(unit)] = f"{type(err).__name__}: {err}"
            log(f"  FAILED {_name(unit)}: {err}")
            continue
        path = unit_dir(out, *unit)
        if read_result(path) is None:
            # A node without the shared storage: keep the result the task returned.
            path.mkdir(parents=True, exist_ok=True)
            atomic_write_text(path / RESULT_FILE, json.dumps(result, indent=2))
        log(f"  finished {_name(unit)}")
    return failures
