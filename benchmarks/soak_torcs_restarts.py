"""Soak: one ``kerb torcs run`` serving 100 restarts; memory and step rate at the start and end.

``kerb torcs run --restarts N`` (a subprocess, as a user runs it) starts one real TORCS
(Debian's 1.3.7 with kerb's kerb_scr bridge, headless) whose race file lists N + 1 races. An
SCR client (the independent reference client of ``tests/scr/scr_reference_client.py``, its
P-controller at 90 km/h) drives each race for ``--steps`` lockstep steps, then asks for a
restart with ``(meta 1)``; in the last race the bridge answers ``***shutdown***``, TORCS quits
and ``kerb torcs run`` ends by itself. Per race it records:

- ``steps_per_s``: the client's lockstep rate over the steps after the first ``--warmup`` (the
  countdown and the start), receive-parse-decide-reply;
- ``torcs_cpu_us_per_step``: CPU time torcs-bin spent per step of the timed part
  (``/proc/PID/schedstat``): what TORCS itself costs (on a shared machine it too rises while
  other processes share the cores);
- ``restart_s``: from the ``(meta 1)`` that ended the previous race to ``***identified***`` in
  this one (TORCS ending the race and starting the next; race 0 has none);
- ``torcs_rss_kib``: resident memory of TORCS's session (the launcher script and torcs-bin);
- ``kerb_rss_kib``: resident memory of the ``kerb torcs run`` process.

``start`` and ``end`` are the medians of the first and last ``--edge`` races; on a shared
machine the other load comes and goes (the rate and even torcs-bin's CPU time per step jump
between two levels), so ``start_best`` and ``end_best`` (the fastest race of each edge) are
the numbers to compare for the rate and the CPU time, with the load averages of
``provenance``. The same torcs-bin (pid) serves every race; the script checks that, that kerb
exits 0 after the last race and that no process of TORCS's session is left.

Run (about 35 s on 2 busy cores)::

    .venv/bin/python benchmarks/soak_torcs_restarts.py [--restarts 100] [--steps 1000]
        [--port 3701] [--wait-quiet 600]

Writes ``benchmarks/results/soak_torcs_restarts.json`` (``--out``, ``--name``) with
``provenance``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from kerb.apps.provenance import finish, provenance, wait_for_quiet

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests" / "scr"))

from scr_reference_client import Controller, ReferenceClient, action_message  # noqa: E402

TRACK = "g-track-1"
SPEED_LIMIT_KMH = 90.0
BEST = {"steps_per_s": max, "torcs_cpu_us_per_step": min}
"""The least disturbed value of a few races, where other load only ever makes it worse."""


def _stat(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat after the command (state first); None once gone/zombie."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rfind(")") + 2 :].split()
    return None if fields[0] in ("Z", "X") else fields


def _pids() -> list[int]:
    return [int(e.name) for e in Path("/proc").iterdir() if e.name.isdigit()]


def session_members(sid: int) -> list[int]:
    return [pid for pid in _pids() if (st := _stat(pid)) is not None and int(st[3]) == sid]


def children(pid: int) -> list[int]:
    return [p for p in _pids() if (st := _stat(p)) is not None and int(st[1]) == pid]


def rss_kib(pids: list[int]) -> int:
    total = 0
    for pid in pids:
        with contextlib.suppress(OSError, ValueError):
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
    return total


def comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return "?"


def wait_until(cond, timeout_s: float, what: str, proc: subprocess.Popen, log: Path):  # noqa: ANN001, ANN201
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        if proc.poll() is not None:
            raise RuntimeError(f"kerb torcs run exited ({proc.returncode}) before {what}:\n"
                               f"{log.read_text(errors='replace')[-2000:]}")  # fmt: skip
        if time.monotonic() > deadline:
            raise RuntimeError(f"no {what} in {timeout_s:g} s")
        time.sleep(0.01)


def cpu_ns(pid: int) -> int:
    """Time ``pid`` has run on a CPU [ns] (the first field of /proc/PID/schedstat)."""
    try:
        return int(Path(f"/proc/{pid}/schedstat").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 0


def drive_race(
    client: ReferenceClient, steps: int, warmup: int, torcs_bin: int
) -> tuple[float, float, int, float]:
    """(steps/s and torcs-bin's CPU us per step after warm-up, steps driven, max |trackPos|)
    of one race's ``steps`` steps."""
    ctl = Controller(max_speed_kmh=SPEED_LIMIT_KMH)
    t0 = time.perf_counter()
    cpu0 = cpu_ns(torcs_bin)
    max_pos = 0.0
    for i in range(steps):
        if i == warmup:
            t0 = time.perf_counter()
            cpu0 = cpu_ns(torcs_bin)
        s, event = client.sensors()
        if s is None:
            raise RuntimeError(f"the race ended ({event}) after {i} steps")
        max_pos = max(max_pos, abs(s["trackPos"][0]))
        accel, brake, gear, steer = ctl.act(s)
        client.send(action_message(accel, brake, gear, steer))
    wall = time.perf_counter() - t0
    cpu_us = (cpu_ns(torcs_bin) - cpu0) / 1000.0 / (steps - warmup)
    return (steps - warmup) / wall, cpu_us, steps, max_pos


def median_of(rows: list[dict[str, Any]], key: str) -> float:
    return round(statistics.median(r[key] for r in rows if r[key] is not None), 4)


def soak(restarts: int, steps: int, warmup: int, port: int, edge: int) -> dict[str, Any]:
    work = Path(tempfile.mkdtemp(prefix="kerb-soak-"))
    log = work / "kerb.log"
    cmd = [sys.executable, "-m", "kerb.apps.cli", "torcs", "run", "--track", TRACK]
    cmd += ["--port", str(port), "--laps", "20", "--restarts", str(restarts)]
    cmd += ["--idle-exit", "60"]
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
    sid = None
    races: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    try:
        wait_until(lambda: "runs g-track-1" in log.read_text(), 60, "the banner", proc, log)
        sid = next(p for p in children(proc.pid) if int(_stat(p)[3]) == p)  # type: ignore[index]
        torcs_bin = wait_until(
            lambda: next((p for p in session_members(sid) if comm(p) == "torcs-bin"), None),
            10, "torcs-bin", proc, log,
        )  # fmt: skip
        client = ReferenceClient("127.0.0.1", port, timeout_s=60.0)
        try:
            t_end_prev = time.perf_counter()
            for race in range(restarts + 1):
                client.identify()
                restart_s = time.perf_counter() - t_end_prev if race else None
                rate, cpu_us, done, max_pos = drive_race(client, steps, warmup, torcs_bin)
                row = {
                    "race": race,
                    "steps": done,
                    "steps_per_s": round(rate),
                    "torcs_cpu_us_per_step": round(cpu_us, 1),
                    "restart_s": None if restart_s is None else round(restart_s, 4),
                    "torcs_rss_kib": rss_kib(session_members(sid)),
                    "kerb_rss_kib": rss_kib([proc.pid]),
                    "max_abs_track_pos": round(max_pos, 3),
                    "torcs_bin": [p for p in session_members(sid) if comm(p) == "torcs-bin"],
                }
                races.append(row)
                if race % 10 == 0 or race == restarts:
                    print(json.dumps(row), flush=True)
                client.send(action_message(0.0, 1.0, 0.0, 0.0, meta=1.0))
                t_end_prev = time.perf_counter()
                want = b"***shutdown***" if race == restarts else b"***restart***"
                while True:  # the sensors already on their way, then the answer to the meta
                    data = client.recv()
                    if data is None:
                        raise RuntimeError(f"race {race}: no {want!r} after (meta 1)")
                    if data.startswith(b"***"):
                        if data != want:
                            raise RuntimeError(f"race {race}: {data!r} instead of {want!r}")
                        break
        finally:
            client.close()
        code = proc.wait(timeout=60)
        t_total = time.perf_counter() - t_start
        left = session_members(sid)
        deadline = time.monotonic() + 5
        while left and time.monotonic() < deadline:
            time.sleep(0.05)
            left = session_members(sid)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=30)
            if proc.poll() is None:
                proc.kill()
        if sid is not None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(sid, signal.SIGKILL)
        tail = log.read_text(errors="replace").strip().splitlines()[-3:] if log.is_file() else []
        with contextlib.suppress(OSError):
            log.unlink()
            work.rmdir()
    keys = ("steps_per_s", "torcs_cpu_us_per_step", "restart_s", "torcs_rss_kib", "kerb_rss_kib")
    summary = {}
    for key in keys:
        rows = [r for r in races if r[key] is not None]
        head, last = rows[:edge], rows[-edge:]
        summary[key] = {
            "start": median_of(head, key),
            "end": median_of(last, key),
            "change": round(median_of(last, key) - median_of(head, key), 4),
            "min": min(r[key] for r in rows),
            "max": max(r[key] for r in rows),
        }
        best = BEST.get(key)
        if best is not None:  # the least disturbed race of each edge
            summary[key]["start_best"] = best(r[key] for r in head)
            summary[key]["end_best"] = best(r[key] for r in last)
    return {
        "races": len(races),
        "restarts": len(races) - 1,
        "summary": summary,
        "one_torcs_for_all_races": {
            "torcs_bin_pid": torcs_bin,
            "same": all(r["torcs_bin"] == [torcs_bin] for r in races),
        },
        "kerb_exit_code": code,
        "kerb_last_lines": tail,
        "processes_left_5s_after_exit": [f"{p} {comm(p)}" for p in left],
        "total_s": round(t_total, 1),
        "per_race": {key: [r[key] for r in races] for key in keys},
        "max_abs_track_pos": max(r["max_abs_track_pos"] for r in races),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--restarts", type=int, default=100)
    parser.add_argument("--steps", type=int, default=1000, help="lockstep steps per race")
    parser.add_argument("--warmup", type=int, default=100, help="untimed steps per race")
    parser.add_argument("--edge", type=int, default=10, help="races in 'start' and 'end'")
    parser.add_argument("--port", type=int, default=3701)
    parser.add_argument("--wait-quiet", type=float, default=0.0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--name", default="soak_torcs_restarts.json")
    args = parser.parse_args()
    if not 0 <= args.warmup < args.steps:
        parser.error("need 0 <= --warmup < --steps")
    quiet = wait_for_quiet(timeout_s=args.wait_quiet) if args.wait_quiet > 0 else None
    prov = provenance()
    from kerb.torcs import bridge

    install = bridge.find_torcs()
    if not install.bridge_installed():
        sys.exit(f"kerb's bridge is not installed ({install.module_path}): kerb torcs install")
    result: dict[str, Any] = {
        "track": TRACK,
        "command": "kerb torcs run (python -m kerb.apps.cli), a subprocess",
        "client": "tests/scr/scr_reference_client.py, P-controller 90 km/h, lockstep",
        "steps_per_race": args.steps,
        "warmup_steps": args.warmup,
        "edge_races": args.edge,
        "restarts_asked": args.restarts,
        **soak(args.restarts, args.steps, args.warmup, args.port, args.edge),
    }
    if quiet is not None:
        result["waited_for_quiet"] = quiet
    result["provenance"] = finish(prov)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / args.name).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k not in ("per_race", "provenance")},
                     indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
