"""Soak: ``kerb serve --cars 10`` driven by ten clients for a long time (default 30 minutes).

The server runs as a subprocess (``kerb serve --cars 10 --track oval --json``, one thread each
for numba and OpenMP) on ten free loopback ports; the clients are the load test's
(``tests/scr/test_serve_load.py``: :class:`LoadClient`, threads of this process):

- ``--mix faults`` (default): the load test's mix with TORCS's 10 ms reply timeout: seven good
  clients, one that stops answering mid-race (so every step waits 10 ms for it: the step rate
  is bounded by that timeout, about 100 steps/s), one that floods garbage at every port after
  each reply, one that answers every message ten times;
- ``--mix good``: ten good clients in lockstep (no timeout): the step rate is what the server
  and ten Python clients sharing this machine's cores manage.

Every ``--sample-s`` seconds after ``--warmup-s`` it records the server's resident memory
(``VmRSS`` of ``/proc/PID/status``), its CPU time (``/proc/PID/stat``) and the served step rate
since the previous sample (sensors messages a good client got: one per step), and writes
``--out`` (default ``benchmarks/results/soak_serve.json``) with the samples, the first and the
last, the growth between them, the server's final counters and ``provenance``.

Run: ``.venv/bin/python benchmarks/soak_serve.py [--minutes 30] [--mix faults|good]
[--sample-s 60] [--warmup-s 30] [--out PATH] [--wait-quiet 600]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

from kerb.apps.provenance import finish, provenance, wait_for_quiet

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests" / "scr"))

from test_serve_load import (  # noqa: E402
    FAST_X,
    FLOOD_OTHERS,
    FLOOD_OWN,
    KINDS,
    STOP_AFTER,
    TIMEOUT_MS,
    TRACK,
    LoadClient,
    ServeProcess,
    start_clients,
)

CARS = 10
MIXES = {"faults": KINDS, "good": ("good",) * CARS}


def cpu_s(pid: int) -> float:
    """User + system CPU time of process ``pid`` [s] (``/proc/PID/stat``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def sample(server: ServeProcess, meter: LoadClient, t0: float, prev: dict[str, Any] | None):
    """One sample: time since the clients started, VmRSS, server CPU, step rate since ``prev``."""
    now = time.monotonic()
    row: dict[str, Any] = {
        "t_s": round(now - t0, 1),
        "rss_kb": server.rss_kb(),
        "server_cpu_s": round(cpu_s(server.proc.pid), 2),
        "sensors": meter.tally.sensors,
        "steps_per_s": None,
        "server_cpu_per_step_ms": None,
    }
    if prev is not None:
        dt = row["t_s"] - prev["t_s"]
        steps = row["sensors"] - prev["sensors"]
        row["steps_per_s"] = round(steps / dt, 1) if dt > 0 else None
        if steps > 0:
            cpu = row["server_cpu_s"] - prev["server_cpu_s"]
            row["server_cpu_per_step_ms"] = round(1000.0 * cpu / steps, 3)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--mix", choices=sorted(MIXES), default="faults")
    parser.add_argument("--sample-s", type=float, default=60.0)
    parser.add_argument("--warmup-s", type=float, default=30.0)
    parser.add_argument("--wait-quiet", type=float, default=0.0)
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "soak_serve.json"
    )
    args = parser.parse_args()
    duration = 60.0 * args.minutes
    if not 0 < args.warmup_s < duration or args.sample_s <= 0:
        parser.error("need 0 < --warmup-s < the duration and --sample-s > 0")
    quiet = wait_for_quiet(timeout_s=args.wait_quiet) if args.wait_quiet > 0 else None
    prov = provenance()
    kinds = MIXES[args.mix]
    timeout_ms = TIMEOUT_MS if args.mix == "faults" else None
    server = ServeProcess(CARS, timeout_ms=timeout_ms, track=TRACK)
    stop_event = threading.Event()
    clients: list[LoadClient] = []
    samples: list[dict[str, Any]] = []
    try:
        rss_start = server.rss_kb()
        t0 = time.monotonic()
        clients = start_clients(server.ports, stop_event, kinds)
        meter = clients[kinds.index("good")]
        time.sleep(args.warmup_s)
        samples.append(sample(server, meter, t0, None))
        next_at = t0 + args.warmup_s + args.sample_s
        while next_at <= t0 + duration + 1e-6:
            time.sleep(max(0.0, next_at - time.monotonic()))
            samples.append(sample(server, meter, t0, samples[-1]))
            print(json.dumps(samples[-1]), flush=True)
            next_at += args.sample_s
        if timeout_ms is None:
            stats = server.stop()  # lockstep: ***shutdown*** ends the clients
            stop_event.set()
        else:
            stop_event.set()  # the race goes on without them; the server reads what is left
            for c in clients:
                c.join(10.0)
            time.sleep(1.0)
            stats = server.stop()
        for c in clients:
            c.join(10.0)
    finally:
        stop_event.set()
        server.kill()
    first, last = samples[0], samples[-1]
    rates = [s["steps_per_s"] for s in samples if s["steps_per_s"] is not None]
    result: dict[str, Any] = {
        "benchmark": "soak_serve",
        "server_command": server.command,
        "track": TRACK,
        "cars": CARS,
        "mix": args.mix,
        "clients": list(kinds),
        "timeout_ms": timeout_ms,
        "faults": {
            "stop_after_messages": STOP_AFTER,
            "fast_replies_per_message": FAST_X,
            "flood_per_reply": {"own_port": FLOOD_OWN, "other_ports": FLOOD_OTHERS},
        }
        if args.mix == "faults"
        else None,
        "minutes": args.minutes,
        "warmup_s": args.warmup_s,
        "sample_s": args.sample_s,
        "step_rate_from": "sensors messages a good client got per second (one per step)",
        "rss_kb_before_clients": rss_start,
        "first": first,
        "last": last,
        "rss_growth_kb": last["rss_kb"] - first["rss_kb"],
        "rss_max_kb": max(s["rss_kb"] for s in samples),
        "steps_per_s_first_last": [rates[0], rates[-1]] if rates else None,
        "steps_per_s_range": [min(rates), max(rates)] if rates else None,
        "samples": samples,
        "client_tallies": [
            {
                "kind": c.tally.kind,
                "port": c.tally.port,
                "sent": c.tally.sent,
                "replies": c.tally.replies,
                "sensors": c.tally.sensors,
                "unanswered": c.tally.unanswered,
                "max_answer_s": round(c.tally.max_answer_s, 4),
                "error": c.tally.error,
            }
            for c in clients
        ],
        "server_counters": stats,
    }
    if quiet is not None:
        result["waited_for_quiet"] = quiet
    result["provenance"] = finish(prov)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    keys = ("rss_growth_kb", "rss_max_kb", "steps_per_s_first_last", "steps_per_s_range")
    print(json.dumps({"first": first, "last": last, **{k: result[k] for k in keys}}, indent=2))


if __name__ == "__main__":
    main()
