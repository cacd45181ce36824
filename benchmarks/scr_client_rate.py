"""How fast SCR clients drive over UDP loopback: kerb's server (``kerb serve``) and real TORCS.

Clients, each for ``--steps`` lockstep steps after ``--warmup`` steps (the countdown and the
start), ``--repeats`` times with a fresh server each time, on g-track-1:

- ``reference``: the independent SCR client of ``tests/scr/scr_reference_client.py`` (its own
  parser and P-controller, no kerb import): receive, parse, decide, reply;
- ``reply_only``: receives each sensor message and sends back a fixed action message without
  parsing it: the server's and the socket's cost alone;
- ``torcs_scr_env``: ``kerb/TorcsSCR-v0`` driven by kerb's P-controller (90 km/h limit); the
  rate counts the time inside ``env.step`` only, as ``benchmarks/torcs_fidelity.py`` does.

Servers: ``kerb serve --track g-track-1`` in a subprocess (one thread each for numba and
OpenMP) and, when TORCS and kerb's bridge are installed (``kerb torcs status``), real TORCS
through :class:`kerb.torcs.bridge.HeadlessRace`. For scale, the embedded ``kerb/LaneKeeping-v0``
through ``gymnasium.make`` (``kerb.apps.bench.bench_single_env``, fixed random actions).

Run: ``.venv/bin/python benchmarks/scr_client_rate.py [--steps 6000] [--repeats 3]
[--wait-quiet 600]``; writes ``benchmarks/results/scr_client_rate.json`` with ``provenance``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import socket
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from torcs_fidelity import _kerb_serve

from kerb.apps.provenance import finish, provenance, wait_for_quiet

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests" / "scr"))

from scr_reference_client import Controller, ReferenceClient, action_message  # noqa: E402

import kerb  # noqa: E402, F401  (registers the env ids)

TRACK = "g-track-1"
SPEED_LIMIT_KMH = 90.0
FIXED_ACTION = action_message(0.3, 0.0, 1.0, 0.0)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def kerb_serve(port: int) -> Iterator[int]:
    """``kerb serve`` on ``port`` in its own process group (torcs_fidelity's); killed on
    exit."""
    with _kerb_serve(TRACK, port):
        yield port


@contextlib.contextmanager
def real_torcs(port: int) -> Iterator[int]:
    from kerb.torcs import bridge

    with bridge.HeadlessRace(TRACK, laps=20, port=port, races=2, idle_exit_s=30.0) as race:
        yield race.ports[0]


def drive_reference(port: int, steps: int, warmup: int, parse: bool) -> dict[str, Any]:
    """The reference client (``parse``) or the reply-only client on ``port``."""
    client = ReferenceClient("127.0.0.1", port, timeout_s=30.0)
    ctl = Controller(max_speed_kmh=SPEED_LIMIT_KMH)
    try:
        client.identify()
        done = 0
        t0 = 0.0
        max_pos = 0.0
        for i in range(warmup + steps):
            if i == warmup:
                t0 = time.perf_counter()
            if parse:
                s, event = client.sensors()
                if s is None:
                    raise RuntimeError(f"server ended the race ({event}) after {i} steps")
                max_pos = max(max_pos, abs(s["trackPos"][0]))
                accel, brake, gear, steer = ctl.act(s)
                client.send(action_message(accel, brake, gear, steer))
            else:
                data = client.recv()
                if data is None or data.startswith(b"***"):
                    raise RuntimeError(f"server ended the race ({data!r}) after {i} steps")
                client.send(FIXED_ACTION)
            done += i >= warmup
        wall = time.perf_counter() - t0
    finally:
        client.close()
    out = {"steps": done, "wall_s": round(wall, 4), "steps_per_s": round(done / wall)}
    if parse:
        out["max_abs_track_pos"] = round(max_pos, 4)
    return out


def drive_env(port: int, steps: int, warmup: int) -> dict[str, Any]:
    """``kerb/TorcsSCR-v0`` with kerb's P-controller; time inside ``env.step`` only."""
    import gymnasium as gym

    from kerb.agents.experts import PController, PControllerConfig

    env = gym.make(
        "kerb/TorcsSCR-v0",
        port=port,
        connect_timeout_s=30.0,
        reply_timeout_s=10.0,
        disable_env_checker=True,
        max_laps=None,
        max_steps=10**9,
        speed_limit_kmh=SPEED_LIMIT_KMH,
    )
    expert = PController(PControllerConfig(speed_limit_kmh=SPEED_LIMIT_KMH))
    try:
        base = env.unwrapped
        env.reset(seed=0)
        step_s = 0.0
        done = 0
        t0 = 0.0
        for i in range(warmup + steps):
            if i == warmup:
                t0 = time.perf_counter()
                step_s = 0.0
            a = expert.act(base.scr_sensors())
            s0 = time.perf_counter()
            _, _, term, trunc, info = env.step(a)
            step_s += time.perf_counter() - s0
            done += i >= warmup
            if term or trunc:
                raise RuntimeError(f"episode ended after {i + 1} steps: {info.get('scr_event')}")
        loop = time.perf_counter() - t0
    finally:
        env.close()
    return {
        "steps": done,
        "env_step_s": round(step_s, 4),
        "env_steps_per_s": round(done / step_s),
        "loop_steps_per_s": round(done / loop),
    }


def _range(rows: list[dict[str, Any]], key: str) -> list[int] | None:
    vals = [r[key] for r in rows if key in r]
    return [min(vals), max(vals)] if vals else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-torcs", action="store_true", help="skip real TORCS")
    parser.add_argument("--reference-seconds", type=float, default=2.0)
    parser.add_argument("--wait-quiet", type=float, default=0.0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--name", default="scr_client_rate.json")
    args = parser.parse_args()
    quiet = wait_for_quiet(timeout_s=args.wait_quiet) if args.wait_quiet > 0 else None
    prov = provenance()

    servers: dict[str, Callable[[int], Any]] = {"kerb_serve": kerb_serve}
    torcs_note = None
    if not args.no_torcs:
        try:
            from kerb.torcs import bridge

            if bridge.find_torcs().bridge_installed:
                servers["real_torcs"] = real_torcs
            else:
                torcs_note = "kerb's bridge is not installed: real TORCS skipped"
        except Exception as err:  # noqa: BLE001
            torcs_note = f"real TORCS skipped: {type(err).__name__}: {err}"
    clients: dict[str, Callable[[int], dict[str, Any]]] = {
        "reference": lambda p: drive_reference(p, args.steps, args.warmup, parse=True),
        "reply_only": lambda p: drive_reference(p, args.steps, args.warmup, parse=False),
        "torcs_scr_env": lambda p: drive_env(p, args.steps, args.warmup),
    }
    result: dict[str, Any] = {
        "track": TRACK,
        "steps": args.steps,
        "warmup": args.warmup,
        "repeats": args.repeats,
        "transport": "UDP loopback, lockstep (the server waits for each reply)",
        "cases": {},
    }
    if torcs_note:
        result["torcs_note"] = torcs_note
    for server_name, server in servers.items():
        for client_name, client in clients.items():
            rows = []
            for _ in range(args.repeats):
                try:
                    with server(free_udp_port()) as port:
                        rows.append(client(port))
                except Exception as err:  # noqa: BLE001
                    rows.append({"error": f"{type(err).__name__}: {err}"})
                print(f"{server_name} {client_name}: {json.dumps(rows[-1])}", flush=True)
            key = "env_steps_per_s" if client_name == "torcs_scr_env" else "steps_per_s"
            result["cases"][f"{client_name}_on_{server_name}"] = {
                "runs": rows,
                f"{key}_range": _range(rows, key),
            }
    from kerb.apps.bench import bench_single_env

    embedded = [
        round(bench_single_env(args.reference_seconds, TRACK)["single_env_steps_per_s"])
        for _ in range(args.repeats)
    ]
    result["embedded_bench_single_env"] = {
        "env_id": "kerb/LaneKeeping-v0",
        "seconds": args.reference_seconds,
        "steps_per_s": embedded,
        "steps_per_s_range": [min(embedded), max(embedded)],
    }
    if quiet is not None:
        result["waited_for_quiet"] = quiet
    result["provenance"] = finish(prov)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / args.name).write_text(json.dumps(result, indent=2) + "\n")
    summary = {
        k: {kk: vv for kk, vv in v.items() if kk != "runs"} for k, v in result["cases"].items()
    }
    print(json.dumps({**summary, "embedded": result["embedded_bench_single_env"]}, indent=2))


if __name__ == "__main__":
    main()
