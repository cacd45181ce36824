"""A minimal SCR client for the real-TORCS tests, written from the protocol facts alone.

It identifies with ``SCR(init a1 .. a19)`` (retrying every second, bounded), parses the
``(name v1 v2 ...)`` sensor groups into kerb's sensor row layout (``kerb.sim.scr_fields``) and
answers every sensor message with ``(accel %.3f)(brake %.3f)(gear %.3f)(steer %.3f)(clutch
%.3f)(focus %.3f)(meta %.3f)``, as the well-known Python client does. :func:`drive` runs kerb's
P-controller (``kerb.agents.experts.PController``) with rpm-based gear shifting: the
controller drives with an automatic gearbox in kerb's simulator, while TORCS's gearbox is the
client's job. Every socket read has a timeout and every loop a bound.
"""

from __future__ import annotations

import contextlib
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from kerb.agents.experts import PController
from kerb.sim.scr_fields import N_SENSORS, SIZES, SLICES

DEFAULT_ANGLES = tuple(float(a) for a in range(-90, 91, 10))
IDENTIFIED = "***identified***"
RESTART = "***restart***"
SHUTDOWN = "***shutdown***"


class ProtocolError(RuntimeError):
    pass


def parse(text: str) -> dict[str, list[float]]:
    """``(name v1 v2 ...)`` groups as name -> values."""
    out: dict[str, list[float]] = {}
    for chunk in text.split("(")[1:]:
        body = chunk.split(")")[0].split()
        if body:
            out[body[0]] = [float(v) for v in body[1:]]
    return out


def to_row(sensors: dict[str, list[float]]) -> np.ndarray:
    """One sensor row in kerb's layout (N_SENSORS,); raises if a sensor is missing or short."""
    row = np.empty(N_SENSORS)
    for name, size in SIZES.items():
        values = sensors.get(name)
        if values is None or len(values) != size:
            raise ProtocolError(f"sensor {name}: expected {size} values, got {values}")
        row[SLICES[name]] = values
    return row


def action_message(
    accel: float = 0.0,
    brake: float = 0.0,
    gear: float = 1.0,
    steer: float = 0.0,
    clutch: float = 0.0,
    focus: float = 0.0,
    meta: float = 0.0,
) -> bytes:
    return (
        f"(accel {accel:.3f})(brake {brake:.3f})(gear {gear:.3f})(steer {steer:.3f})"
        f"(clutch {clutch:.3f})(focus {focus:.3f})(meta {meta:.3f})"
    ).encode()


class SCRClient:
    """One UDP client of one SCR car."""

    def __init__(
        self,
        port: int,
        host: str = "127.0.0.1",
        angles: tuple[float, ...] = DEFAULT_ANGLES,
        client_id: str = "SCR",
        timeout_s: float = 10.0,
    ) -> None:
        self.addr = (host, port)
        self.angles = angles
        self.client_id = client_id
        self.timeout_s = timeout_s
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(timeout_s)

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> SCRClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def recv(self, timeout_s: float | None = None) -> str:
        """One datagram as text (trailing NULs and whitespace stripped); socket.timeout after
        ``timeout_s`` (default: the client's)."""
        self.sock.settimeout(self.timeout_s if timeout_s is None else timeout_s)
        data, _ = self.sock.recvfrom(2048)
        return data.decode("ascii", "replace").rstrip("\x00").strip()

    def identify(self, total_timeout_s: float = 20.0, interval_s: float = 1.0) -> None:
        """Send the init every interval_s until the server answers ***identified***."""
        init = f"{self.client_id}(init {' '.join(f'{a:g}' for a in self.angles)})".encode()
        deadline = time.monotonic() + total_timeout_s
        while time.monotonic() < deadline:
            with contextlib.suppress(ConnectionRefusedError):
                self.send(init)
            end = min(time.monotonic() + interval_s, deadline)
            while time.monotonic() < end:
                try:
                    msg = self.recv(timeout_s=max(end - time.monotonic(), 0.001))
                except (TimeoutError, ConnectionRefusedError):
                    break
                if msg.startswith(IDENTIFIED):
                    return
        raise ProtocolError(f"not identified by {self.addr} within {total_timeout_s:g} s")


@dataclass
class Gearbox:
    """rpm-based shifting for TORCS's car1-stock1 (redline 10000, limiter 9000 rpm)."""

    up_rpm: float = 8500.0
    down_rpm: float = 4000.0
    top: int = 6
    hold_steps: int = 10
    _last: int = field(default=-1000, repr=False)

    def gear(self, step: int, current: float, rpm: float) -> int:
        g = int(round(current))
        if g < 1:
            return 1
        if step - self._last < self.hold_steps:
            return g
        if rpm > self.up_rpm and g < self.top:
            self._last = step
            return g + 1
        if rpm < self.down_rpm and g > 1:
            self._last = step
            return g - 1
        return g


@dataclass
class DriveResult:
    steps: int = 0
    wall_s: float = 0.0
    ended_by: str = ""
    lap_time_s: float = 0.0
    speeds_kmh: list[float] = field(default_factory=list)
    abs_track_pos: list[float] = field(default_factory=list)
    off_track_steps: int = 0
    first: dict[str, list[float]] = field(default_factory=dict)
    last: dict[str, list[float]] = field(default_factory=dict)

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def mean_speed_kmh(self) -> float:
        return float(np.mean(self.speeds_kmh)) if self.speeds_kmh else 0.0

    @property
    def mean_abs_track_pos(self) -> float:
        return float(np.mean(self.abs_track_pos)) if self.abs_track_pos else 0.0


def drive(
    client: SCRClient,
    max_steps: int,
    controller: PController | None = None,
    stop: Callable[[int, dict[str, list[float]]], bool] | None = None,
    focus: float = 0.0,
) -> DriveResult:
    """Drive with the P-controller until the server ends the race (***shutdown*** or
    ***restart***), ``stop(step, sensors)`` says so (then the next reply carries meta 1 and the
    server's ***restart*** is awaited), or max_steps. Speeds and |trackPos| are recorded from
    the race start (curLapTime >= 0) until the first lap completes."""
    controller = controller or PController(track_angles_deg=client.angles)
    box = Gearbox()
    res = DriveResult()
    t0 = time.perf_counter()
    asked_restart = False
    for step in range(max_steps + 1):
        msg = client.recv()
        if msg.startswith(SHUTDOWN) or msg.startswith(RESTART):
            res.ended_by = msg
            break
        if msg.startswith(IDENTIFIED):
            continue
        if asked_restart:
            raise ProtocolError(f"sensors after a meta 1 reply: {msg[:80]}")
        sensors = parse(msg)
        row = to_row(sensors)
        if not res.first:
            res.first = sensors
        res.last = sensors
        res.steps += 1
        last_lap = sensors["lastLapTime"][0]
        if last_lap > 0 and res.lap_time_s == 0:
            res.lap_time_s = last_lap
        if sensors["curLapTime"][0] >= 0 and res.lap_time_s == 0:
            res.speeds_kmh.append(sensors["speedX"][0])
            res.abs_track_pos.append(abs(sensors["trackPos"][0]))
            if abs(sensors["trackPos"][0]) > 1:
                res.off_track_steps += 1
        steer, accel, brake = controller.act(row)
        gear = box.gear(step, sensors["gear"][0], sensors["rpm"][0])
        meta = 0.0
        if stop is not None and stop(step, sensors):
            meta = 1.0
            asked_restart = True
        client.send(action_message(accel, brake, gear, steer, 0.0, focus, meta))
    else:
        res.ended_by = "max_steps"
    res.wall_s = time.perf_counter() - t0
    return res
