"""``kerb torcs ...``: real TORCS (Debian's 1.3.7) headless with the kerb_scr SCR bridge.

* ``kerb torcs status``: where TORCS, the robot API headers and the bridge are.
* ``kerb torcs install``: build the bridge (fetching the headers if needed) and install it.
* ``kerb torcs run --track g-track-1 [--port 3001] [--laps L]``: run TORCS headless with the
  bridge until the race ends or Ctrl-C; SCR clients connect to the printed port(s).
* ``kerb torcs race [--policy DIR|pcontroller] [--opponents pcontroller:4,berniw] [--laps 3]``:
  a trained run's policy (or the P-controller) races among slower SCR cars and TORCS's own
  robots in real TORCS (:mod:`kerb.train.torcs_race`); without ``--policy`` TORCS's robots
  race alone (berniw and bt unless ``--opponents`` names others).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from kerb.apps.cli.output import print_json
from kerb.torcs import bridge

_TIMEOUT_LINE = "Timeout for client answer"


def _fail(err: Exception) -> int:
    print(f"kerb torcs: error: {err}", file=sys.stderr)
    return 2


def cmd_torcs_status(args: argparse.Namespace) -> int:
    info: dict[str, Any] = {"torcs_installed": False, "bridge_installed": False}
    try:
        install = bridge.find_torcs()
    except bridge.TorcsError as err:
        info["error"] = str(err)
        install = None
    if install is not None:
        info.update(
            torcs_installed=True,
            launcher=str(install.launcher),
            lib_dir=str(install.lib_dir),
            data_dir=str(install.data_dir),
            tracks=len(install.tracks()),
            bridge_installed=install.bridge_installed(),
            module=str(install.module_path),
        )
    try:
        src = bridge.source_dir()
        inc = bridge.default_include_dir(src)
        info.update(source_dir=str(src), include_dir=str(inc), headers=bridge.headers_present(inc))
    except bridge.TorcsError as err:
        info.update(source_dir=None, headers=False, source_error=str(err))
    if args.json:
        print_json(info)
        return 0
    if not info["torcs_installed"]:
        print(f"TORCS: not installed ({info['error']})")
    else:
        print(
            f"TORCS: {info['launcher']} (libraries {info['lib_dir']}, data {info['data_dir']}, "
            f"{info['tracks']} tracks)"
        )
    print(f"headers: {'yes' if info['headers'] else 'no'} ({info.get('include_dir', '-')})")
    bridge_state = "installed" if info["bridge_installed"] else "not installed: kerb torcs install"
    print(f"bridge: {bridge_state}")
    return 0


def cmd_torcs_install(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    try:
        install = bridge.install_bridge(
            src=args.src, include_dir=args.include, fetch_headers=not args.no_fetch
        )
    except bridge.TorcsError as err:
        return _fail(err)
    info = {
        "module": str(install.module_path),
        "robot_xml": str(install.robot_xml_path),
        "seconds": round(time.perf_counter() - t0, 2),
    }
    if args.json:
        print_json(info)
    else:
        print(f"kerb_scr bridge installed: {info['module']} and {info['robot_xml']}")
    return 0


class _LogFollower:
    """Prints new lines of TORCS's log (counting, not printing, the per-step timeouts)."""

    def __init__(self, race: bridge.HeadlessRace, out) -> None:  # noqa: ANN001
        self.race = race
        self.out = out
        self.pos = 0
        self.timeouts = 0
        self.partial = ""

    def poll(self) -> None:
        path = self.race.log_path
        if path is None or not path.is_file():
            return
        with open(path, errors="replace") as f:
            f.seek(self.pos)
            chunk = f.read()
            self.pos = f.tell()
        text = self.partial + chunk
        lines = text.split("\n")
        self.partial = lines.pop()
        for line in lines:
            if line.startswith(_TIMEOUT_LINE):
                self.timeouts += 1
            elif line.strip() and self.out is not None:
                print(f"torcs: {line}", file=self.out, flush=True)


def cmd_torcs_run(args: argparse.Namespace) -> int:
    try:
        race = bridge.HeadlessRace(
            track=args.track,
            laps=args.laps,
            port=args.port,
            cars=args.cars,
            host=args.host,
            timeout_ms=None if args.timeout_ms is None or args.timeout_ms < 0 else args.timeout_ms,
            races=args.restarts + 1,
            idle_exit_s=args.idle_exit,
            client_id=args.client_id,
            verbose=args.verbose,
        )
    except ValueError as err:
        return _fail(err)
    stop_requested = threading.Event()
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, lambda *_: stop_requested.set())
    msg_out = sys.stderr if args.json else sys.stdout
    t0 = time.perf_counter()
    interrupted = False
    follower = _LogFollower(race, msg_out)
    try:
        try:
            race.start()
        except (bridge.TorcsError, ValueError) as err:
            return _fail(err)
        ports = race.ports
        where = f"{args.host}:{ports[0]}" + (f"..{ports[-1]}" if len(ports) > 1 else "")
        wait = "for every answer" if race.timeout_ms is None else f"{race.timeout_ms} ms per answer"
        print(
            f"kerb torcs: TORCS (pid {race.pid}) runs {args.track} headless, {args.laps} lap(s), "
            f"{args.cars} car(s) on UDP {where}, waiting {wait}; Ctrl-C stops",
            file=msg_out,
            flush=True,
        )
        while race.alive() and not stop_requested.is_set():
            follower.poll()
            race.wait(0.2)
        follower.poll()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        stopped = race.alive()
        race.stop()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    interrupted = interrupted or stop_requested.is_set()
    info = {
        "track": args.track,
        "ports": race.ports,
        "laps": args.laps,
        "cars": args.cars,
        "ended": "stopped" if (interrupted or stopped) else "race over",
        "client_timeouts": follower.timeouts,
        "wall_s": round(time.perf_counter() - t0, 2),
    }
    if args.json:
        print_json(info)
    else:
        print(
            f"kerb torcs: {info['ended']} after {info['wall_s']} s"
            + (f", {follower.timeouts} client answer timeout(s)" if follower.timeouts else "")
        )
    return 0


def cmd_torcs_race(args: argparse.Namespace) -> int:
    from kerb.train.torcs_race import (
        ROBOTS_ALONE,
        TorcsRaceConfig,
        parse_opponents,
        race_in_torcs,
        race_robots_alone,
    )

    alone = args.policy is None
    opponents = args.opponents
    if opponents is None:
        opponents = ",".join(ROBOTS_ALONE) if alone else "pcontroller:4"
    try:
        cfg = TorcsRaceConfig(
            track=args.track,
            laps=args.laps,
            opponents=parse_opponents(opponents),
            opponent_speed_share=tuple(args.opponent_speed),
            seed=args.seed,
            port=args.port,
            wall_limit_s=args.wall_limit,
        )
        if alone:
            report = race_robots_alone(cfg)
        else:
            named = str(args.policy) == "pcontroller" and not args.policy.is_dir()
            policy = None if named else args.policy
            report = race_in_torcs(cfg, policy, checkpoint=args.checkpoint)
    except (bridge.TorcsError, ValueError) as err:
        return _fail(err)
    if args.json:
        print_json(report)
        return 0
    field = "robot(s) alone" if alone else "opponent(s)"
    print(
        f"kerb torcs race: {report['track']}, {len(report['opponents'])} {field}: "
        f"{report['end']} in {report['wall_s']} s"
    )
    for car in report["cars"]:
        if "robot" in car:
            off = car["off_track_s"]
            print(
                f"  P{car['position']} {car['driver']} (TORCS robot {car['robot']}, {car['car']}): "
                f"{car['laps']} lap(s) {car['lap_times_s']}, best {car['best_lap_s']} s, "
                f"damage {car['damage']}"
                + (f", {off} s off the road" if off is not None else "")
                + (f", error: {car['error']}" if car.get("error") else "")
            )
            continue
        limit = f", limit {car['speed_limit_kmh']} km/h" if "speed_limit_kmh" in car else ""
        print(
            f"  P{car['position']} {car['driver']}{' (kerb car)' if car['kerb_car'] else ''}: "
            f"{car['laps']} lap(s) {car['lap_times_s']}, "
            f"{car['mean_speed_kmh']} km/h{limit}, damage {car['damage']:g} "
            f"({car['contacts']} contact(s)), {car['off_track_s']} s off the road, "
            f"from P{car['race_pos_start']}" + (f", error: {car['error']}" if car["error"] else "")
        )
    return 0


def add_torcs_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``torcs`` and its subcommands to the ``kerb`` command's subparsers."""
    torcs = sub.add_parser("torcs", help="real TORCS headless with the SCR bridge")
    tsub = torcs.add_subparsers(dest="torcs_command", required=True)

    st = tsub.add_parser("status", help="where TORCS, its headers and the bridge are")
    st.add_argument("--json", action="store_true")
    st.set_defaults(func=cmd_torcs_status)

    ins = tsub.add_parser("install", help="build the kerb_scr bridge and install it into TORCS")
    ins.add_argument("--src", type=Path, default=None, help="the bridge's sources (torcs/)")
    ins.add_argument(
        "--include", type=Path, default=None, help="TORCS robot API headers (fetched if missing)"
    )
    ins.add_argument("--no-fetch", action="store_true", help="fail instead of fetching headers")
    ins.add_argument("--json", action="store_true")
    ins.set_defaults(func=cmd_torcs_install)

    run = tsub.add_parser("run", help="run TORCS headless with the bridge; SCR clients drive")
    run.add_argument("--track", default="g-track-1", help="an installed TORCS track")
    run.add_argument("--port", type=int, default=bridge.DEFAULT_PORT, help="UDP port of car 0")
    run.add_argument("--host", default=bridge.DEFAULT_HOST)
    run.add_argument("--laps", type=int, default=1)
    run.add_argument("--cars", type=int, default=1, help=f"SCR cars, 1..{bridge.MAX_CARS}")
    run.add_argument(
        "--timeout-ms",
        type=int,
        default=None,
        help="reply wait per step [ms]; default: wait for every answer (SCR lockstep)",
    )
    run.add_argument(
        "--restarts",
        type=int,
        default=bridge.DEFAULT_RACES - 1,
        help="(meta 1) restarts one TORCS serves",
    )
    run.add_argument(
        "--idle-exit", type=float, default=0.0, help="quit after S s without a client datagram"
    )
    run.add_argument("--client-id", default="SCR", help="the id the clients' init starts with")
    run.add_argument("--verbose", action="store_true", help="the bridge logs identifications")
    run.add_argument("--json", action="store_true")
    run.set_defaults(func=cmd_torcs_run)

    race = tsub.add_parser(
        "race",
        help="a trained policy (or the P-controller) races TORCS's robots and slower SCR cars; "
        "without --policy the robots race alone",
    )
    race.add_argument(
        "--policy",
        type=Path,
        default=None,
        help="a kerb train run, or pcontroller (the P-controller); left out: the robots alone",
    )
    race.add_argument("--checkpoint", default="auto", help="auto, latest, best or a step")
    race.add_argument("--track", default="g-track-1", help="an installed TORCS track")
    race.add_argument("--laps", type=int, default=3, help="laps kerb's car drives")
    race.add_argument(
        "--opponents",
        default=None,
        help="drivers ahead on the grid, NAME or NAME:COUNT, comma-separated: pcontroller (an "
        "SCR car in a lane) or a TORCS robot (berniw, bt, inferno, ...: at the front of the "
        "grid); empty: a time trial; default: pcontroller:4 with --policy, berniw,bt without",
    )
    race.add_argument(
        "--opponent-speed",
        type=float,
        nargs=2,
        default=(0.6, 0.8),
        metavar=("LOW", "HIGH"),
        help="range of the opponents' speed limits, shares of the policy's limit (of 90 km/h "
        "for a policy without one)",
    )
    race.add_argument("--seed", type=int, default=0, help="seeds the opponents' speeds")
    race.add_argument("--port", type=int, default=bridge.DEFAULT_PORT, help="UDP port of car 0")
    race.add_argument("--wall-limit", type=float, default=900.0, help="stop after S s of wall time")
    race.add_argument("--json", action="store_true")
    race.set_defaults(func=cmd_torcs_race)
    return torcs
