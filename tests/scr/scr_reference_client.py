"""A minimal SCR client written from the protocol facts alone (it does not import kerb).

It behaves like the well-known Python SCR client: it sends ``SCR(init -45 -19 ... 45)`` every
second until the server answers ``***identified***``, reads the ``(name values...)`` sensor
groups with its own small parser, and answers each sensor message with
``(accel %.3f)(brake %.3f)(gear %.3f)(steer %.3f)(clutch %.3f)(focus %.3f)(meta %.3f)``. It
drives with a P-controller on ``angle`` and ``trackPos``, a speed target from the straight-ahead
rangefinder and rpm-based shifting.

Every socket read has a timeout and every loop a bound. Run as a script it drives a server and
prints the steps per second: ``python tests/scr/scr_reference_client.py --port 3001``.
"""

from __future__ import annotations

import argparse
import math
import socket
import time
from dataclasses import dataclass, field

ANGLES = "-45 -19 -12 -7 -4 -2.5 -1.7 -1 -.5 0 .5 1 1.7 2.5 4 7 12 19 45"
"""The rangefinder angles of the well-known Python client [deg]."""
STEER_LOCK_RAD = 0.366
"""Wheel angle of full steering lock [rad]."""


def parse(msg: bytes) -> dict[str, list[float]]:
    """Sensor groups ``(name v1 v2 ...)`` as name -> values (the client's own little parser)."""
    text = msg.decode("ascii", "replace").rstrip("\x00").strip()
    out: dict[str, list[float]] = {}
    for chunk in text.split("(")[1:]:
        body = chunk.split(")")[0].split()
        if body:
            out[body[0]] = [float(v) for v in body[1:]]
    return out


def action_message(
    accel: float, brake: float, gear: float, steer: float, clutch=0.0, focus=0.0, meta=0.0
) -> bytes:
    """The client's reply, every number ``%.3f``."""
    return (
        f"(accel {accel:.3f})(brake {brake:.3f})(gear {gear:.3f})(steer {steer:.3f})"
        f"(clutch {clutch:.3f})(focus {focus:.3f})(meta {meta:.3f})"
    ).encode()


@dataclass
class Controller:
    """P-controller: steer from angle and trackPos, throttle to a speed target [km/h]."""

    max_speed_kmh: float = 90.0
    k_angle: float = 1.0
    k_pos: float = 0.35
    gear: int = 1

    def act(self, s: dict[str, list[float]]) -> tuple[float, float, float, float]:
        """(accel, brake, gear, steer) from parsed sensors."""
        angle, pos, speed = s["angle"][0], s["trackPos"][0], s["speedX"][0]
        steer = max(-1.0, min(1.0, (self.k_angle * angle - self.k_pos * pos) / STEER_LOCK_RAD))
        ahead = max(s["track"][9], 0.0)
        target = min(self.max_speed_kmh, 40.0 + 3.6 * math.sqrt(2 * 7.0 * max(ahead - 12, 0)))
        err = target - speed
        accel = max(0.0, min(1.0, 0.1 * err))
        brake = max(0.0, min(1.0, -0.1 * err))
        rpm = s["rpm"][0]
        if rpm > 8000 and self.gear < 6:
            self.gear += 1
        elif rpm < 4000 and self.gear > 1:
            self.gear -= 1
        return accel, brake, float(self.gear), steer


@dataclass
class DriveResult:
    """What one drive saw."""

    steps: int = 0
    identify_attempts: int = 0
    first: dict[str, list[float]] = field(default_factory=dict)
    last: dict[str, list[float]] = field(default_factory=dict)
    max_abs_track_pos: float = 0.0
    ended_by: str = ""
    """``"steps"``, ``"shutdown"`` or ``"restart"``."""
    wall_s: float = 0.0
    opponents_min_m: float = 200.0


class ReferenceClient:
    """One UDP socket talking SCR to ``host:port``; every wait bounded by ``timeout_s``."""

    def __init__(self, host: str, port: int, timeout_s: float = 5.0, client_id: str = "SCR"):
        self.addr = (host, port)
        self.timeout_s = timeout_s
        self.client_id = client_id
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(1.0)

    def close(self) -> None:
        self.sock.close()

    def send(self, msg: bytes) -> None:
        self.sock.sendto(msg, self.addr)

    def recv(self, timeout_s: float | None = None) -> bytes | None:
        """One datagram without its trailing NUL, or None after ``timeout_s``."""
        self.sock.settimeout(self.timeout_s if timeout_s is None else timeout_s)
        try:
            data, _ = self.sock.recvfrom(4096)
        except (TimeoutError, ConnectionRefusedError):
            return None
        return data.rstrip(b"\x00").strip()

    def identify(self, angles: str = ANGLES) -> int:
        """Send the init every ~1 s until identified; the number of inits sent."""
        deadline = time.monotonic() + self.timeout_s
        attempts = 0
        while time.monotonic() < deadline:
            self.send(f"{self.client_id}(init {angles})".encode())
            attempts += 1
            retry = time.monotonic() + 1.0
            while time.monotonic() < min(retry, deadline):
                data = self.recv(max(0.01, min(retry, deadline) - time.monotonic()))
                if data == b"***identified***":
                    return attempts
        raise TimeoutError(f"no ***identified*** from {self.addr} in {self.timeout_s} s")

    def sensors(self) -> tuple[dict[str, list[float]] | None, str]:
        """(parsed sensors, "") or (None, "shutdown"/"restart"/"timeout")."""
        data = self.recv()
        if data is None:
            return None, "timeout"
        if data in (b"***shutdown***", b"***restart***"):
            return None, data.decode().strip("*")
        return parse(data), ""

    def drive(
        self, steps: int, controller: Controller | None = None, angles: str = ANGLES
    ) -> DriveResult:
        """Identify with ``angles`` and drive up to ``steps`` steps (fewer on shutdown or
        restart). The server's next sensor message is left unread."""
        ctl = controller or Controller()
        res = DriveResult(identify_attempts=self.identify(angles))
        start = time.perf_counter()
        while res.steps < steps:
            s, event = self.sensors()
            if s is None:
                res.ended_by = event
                break
            res.first = res.first or s
            res.last = s
            res.max_abs_track_pos = max(res.max_abs_track_pos, abs(s["trackPos"][0]))
            res.opponents_min_m = min(res.opponents_min_m, min(s["opponents"]))
            accel, brake, gear, steer = ctl.act(s)
            self.send(action_message(accel, brake, gear, steer))
            res.steps += 1
        else:
            res.ended_by = "steps"
        res.wall_s = time.perf_counter() - start
        return res


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=3001)
    parser.add_argument("--steps", type=int, default=5000)
    args = parser.parse_args()
    client = ReferenceClient(args.host, args.port)
    try:
        res = client.drive(args.steps)
    finally:
        client.close()
    rate = res.steps / res.wall_s if res.wall_s else 0.0
    print(
        f"{res.steps} steps in {res.wall_s:.2f} s: {rate:.0f} steps/s over UDP; "
        f"max |trackPos| {res.max_abs_track_pos:.3f}; ended by {res.ended_by}"
    )


if __name__ == "__main__":
    main()
