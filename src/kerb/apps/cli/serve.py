"""``kerb serve``: the embedded simulator over the SCR protocol, as a command-line subcommand."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from typing import Any

from kerb.errors import KerbError
from kerb.scr import DEFAULT_HOST, DEFAULT_PORT, MAX_CARS
from kerb.scr.server import COUNTDOWN_STEPS, GRID_M


def _summary_line(stats: dict[str, Any]) -> str:
    parts = {
        "oversized": stats["oversized"],
        "without an action group": stats["rejected"],
        "from other addresses": stats["ignored"],
        "superseded replies": stats["superseded"],
    }
    dropped = sum(parts.values())
    detail = ", ".join(f"{n} {what}" for what, n in parts.items() if n)
    lost = stats.get("socket_drops")
    return (
        f"served {stats['total_steps']} step(s) in {stats['races']} finished race(s); "
        f"timeouts {stats['timeouts']}, restarts {stats['restarts']}, "
        f"dropped datagrams {dropped}"
        + (f" ({detail})" if detail else "")
        + ("" if lost is None else f", lost in full socket buffers {lost}")
    )


def cmd_serve(args: argparse.Namespace) -> int:
    """Serve until Ctrl-C / SIGTERM (or the end of the race with ``--once``); 0 on success."""
    from kerb.scr.server import SCRServer, ServerConfig
    from kerb.sim.layouts import DEFAULT_TRACK

    try:
        config = ServerConfig(
            host=args.host,
            port=args.port,
            cars=args.cars,
            track=args.track or DEFAULT_TRACK,
            laps=args.laps,
            max_steps=args.max_steps,
            timeout_ms=args.timeout_ms,
            auto_gear=args.auto_gear,
            single_race=args.once,
            countdown_steps=args.countdown_steps,
            grid_m=args.grid_m,
        )
        server = SCRServer(config)
    except (KerbError, ValueError, OSError) as err:
        print(f"kerb serve: error: {err}", file=sys.stderr)
        return 2
    ports = server.ports
    where = f"{config.host}:{ports[0]}" + (f"..{ports[-1]}" if len(ports) > 1 else "")
    wait = "forever" if config.timeout_ms is None else f"{config.timeout_ms:g} ms"
    banner = (
        f"kerb serve: track {server.track.name} ({server.track.length:.0f} m), "
        f"{config.cars} car(s) on UDP {where}, reply wait {wait}; Ctrl-C stops"
    )
    print(banner, file=sys.stderr if args.json else sys.stdout, flush=True)
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, lambda *_: server.stop())
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        server.stop()
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    stats = server.stats
    if args.json:
        print(json.dumps(stats, indent=2))
    else:
        print(f"kerb serve: {_summary_line(stats)}")
    return 0


def add_serve_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``kerb serve`` to the ``kerb`` subcommands ``sub``; returns its parser."""
    p = sub.add_parser(
        "serve",
        help="the embedded simulator over the SCR protocol (UDP), for TORCS clients",
        description=(
            "Serve the embedded simulator to SCR clients (gym_torcs, the SCR Python client, "
            "kerb/TorcsSCR-v0): car k listens on UDP port PORT+k."
        ),
    )
    p.add_argument("--host", default=DEFAULT_HOST, help="address to bind (default %(default)s)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="UDP port of car 0 (%(default)s)")
    p.add_argument("--cars", type=int, default=1, help=f"cars, one port each (1..{MAX_CARS})")
    p.add_argument("--track", default=None, help="built-in layout, TORCS name or track XML")
    p.add_argument("--laps", type=int, default=None, help="race length in laps (default: none)")
    p.add_argument("--max-steps", type=int, default=None, help="race length in 0.02 s steps")
    p.add_argument(
        "--timeout-ms",
        type=float,
        default=None,
        help="reply wait [ms], then the previous controls are reused (TORCS: 10; default: "
        "wait forever)",
    )
    p.add_argument(
        "--auto-gear", action="store_true", help="shift automatically, ignore the clients' gear"
    )
    p.add_argument(
        "--countdown-steps",
        type=int,
        default=COUNTDOWN_STEPS,
        help="sensor messages before the start, curLapTime < 0, car held (TORCS: %(default)s)",
    )
    p.add_argument(
        "--grid-m",
        type=float,
        default=GRID_M,
        help="start this far behind the line [m] (TORCS: %(default)s; 0: on the line)",
    )
    p.add_argument("--once", action="store_true", help="stop when the first race ends")
    p.add_argument("--json", action="store_true", help="print the final counters as JSON")
    p.set_defaults(func=cmd_serve)
    return p
