"""The embedded simulator behind the SCR protocol: a UDP server that TORCS clients can drive.

:class:`SCRServer` holds one world with ``cars`` cars on one track (they race each other: the
opponents sensor sees them, they collide). Car k listens on UDP port ``port + k`` (``port=0``:
one free port per car, see :attr:`SCRServer.ports`), like TORCS's ``scr_server`` robots 0..9 on
3001..3010. Each client identifies with ``SCR(init a1 ... a19)`` and gets ``***identified***``;
its car's rangefinders then point along its own 19 angles (the world's default set, -90..90
every 10 degrees, costs nothing extra; any other set is recomputed for that car after each step).

The race is synchronous, as in TORCS: once every car is identified, the server sends each
client its sensors, waits for every reply and advances the world by one control period (0.02 s
of simulated time, ten 0.002 s physics sub-steps). With ``timeout_ms=None`` (the default) it
waits for each reply as long as it takes, so a slow learner loses no step; with
``timeout_ms=10`` it mimics TORCS: a client that has not answered in time keeps its previous
controls for that step and the timeout is counted (a late reply then answers the next step's
sensors, as in TORCS). Identification always blocks, as in TORCS. A race that waits
``stall_warn_s`` for a usable reply (a client that stopped answering, or sends only rejected
datagrams), or for a car's client to identify, says so on stderr, at most once per
``stall_warn_s``, and goes on waiting.

A race starts as TORCS's does (measured on Debian's TORCS 1.3.7): car 0 stands on the grid
``grid_m`` (100 m) behind the start line (``distFromStart`` = track length - 100, ``distRaced``
0, so ``distRaced`` is 100 m at the line) and the first ``countdown_steps`` (49) sensor messages
are the countdown: ``curLapTime`` -0.982, -0.962, ..., -0.022 s, ``gear 0``, the car held at
rest and the replies' controls ignored; the reply to the last of them drives the first step
(``curLapTime`` 0.02 s). As in TORCS the first lap runs from the grid: ``curLapTime`` does not
restart at the first crossing of the line, and the first ``lastLapTime`` includes the run to it.
``countdown_steps=0, grid_m=0`` gives the embedded envs' ``start="start_line"`` instead.

A reply with ``meta 1`` (exactly 1: ``1``, ``1.000``; TORCS restarts on nothing else) gets
``***restart***``: that car's client must identify again, and its car starts a new episode from
its grid slot, countdown included. An ``SCR(init ...)`` from an identified car's own client (a
client that restarted) also starts a new episode. Identification is open only before the race
(and again after ``***restart***`` or ``***shutdown***``): datagrams from any other address
while a car has its client, an ``SCR(init ...)`` included, are ignored and counted, never take
the car over. The race ends after ``laps`` laps of the leading car or ``max_steps`` steps: every
client gets ``***shutdown***`` and a new race waits for identifications (``single_race=True``:
the server stops instead). :meth:`SCRServer.stop` also sends ``***shutdown***``.

Datagrams over 1000 bytes, datagrams without any valid action group and datagrams from an
address other than the car's identified client are dropped and counted (:attr:`stats`), never
used as a reply.

Nothing queues up: every car's socket is read whenever it has datagrams (at most 64 per socket
and wait, so a flooded port cannot starve the others), whether or not the car waits for a reply,
so garbage is dropped as it comes and does not fill the socket buffer in front of the client's
next reply. One reply per sensors message is used. A reply that comes while its car already has
its reply for the step (a late reply after a timeout, or a client that sends several replies per
message) is held, one per car, and answers the car's next sensors message, as a late reply does
in TORCS; a newer one replaces it (the older is counted as ``superseded``), so a client that
sends ten replies per message drives one step behind, never further, and a client that fell
behind after timeouts (sensors messages queued at its end) catches up: of its replies to the
stale messages only the newest counts. A ``meta 1`` reply restarts the car as soon as it comes,
and is never superseded. Datagrams the kernel dropped because a socket's buffer was full are
counted as ``socket_drops`` (Linux: ``/proc/net/udp``; None elsewhere). The counters, the
per-car state and the warnings on stderr (at most one per ``stall_warn_s``, and one per
identification about other addresses) are all bounded, whatever the clients send.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kerb.scr import DEFAULT_HOST, DEFAULT_PORT, MAX_CARS, codec
from kerb.sim import car as car_model
from kerb.sim import sensors as scr_sensors
from kerb.sim.layouts import DEFAULT_TRACK
from kerb.sim.scr_fields import COL, MAX_RANGE_M, SLICES
from kerb.sim.track import Track
from kerb.sim.world import World, WorldConfig

NO_FOCUS_DEG = 360.0
"""Focus request of a car whose client asked for none (outside [-90, 90])."""
COUNTDOWN_STEPS = 49
"""Sensor messages of TORCS's start countdown (Debian's TORCS 1.3.7, measured)."""
COUNTDOWN_FIRST_S = -0.982
"""``curLapTime`` of the first countdown message [s]; each next one is 0.02 s later."""
GRID_M = 100.0
"""Distance of car 0's grid slot behind the start line in TORCS [m]."""
_RECV_BYTES = 65536
_READ_BURST = 64
"""Most datagrams read from one socket per wait, so that a flooded port cannot starve the
others (the rest wait in the socket buffer for the next wait)."""
_PROC_NET_UDP = Path("/proc/net/udp")


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class ServerConfig:
    """Settings of an :class:`SCRServer`."""

    host: str = DEFAULT_HOST
    """Address to bind (``0.0.0.0``: every interface)."""
    port: int = DEFAULT_PORT
    """UDP port of car 0; car k uses ``port + k``. 0: a free port per car."""
    cars: int = 1
    """Cars in the race, one client (port) each, 1..10."""
    track: str = DEFAULT_TRACK
    """Built-in layout, TORCS track name or track XML path (``random`` is not served)."""
    laps: int | None = None
    """The race ends when the leading car completes this many laps (None: no lap limit)."""
    max_steps: int | None = None
    """The race ends after this many steps of 0.02 s (None: no step limit)."""
    timeout_ms: float | None = None
    """Wait per reply [ms]; on timeout the car keeps its previous controls (None: wait forever).
    TORCS: 10 ms, vtorcs: 100 ms."""
    auto_gear: bool = False
    """Shift with the simulator's automatic gearbox and ignore the clients' gear (TORCS: the
    client's gear is used)."""
    client_id: str = codec.DEFAULT_ID
    """Id prefix a handshake must start with."""
    single_race: bool = False
    """Stop serving when the first race ends (as ``torcs -r``) instead of starting a new one."""
    grid_m: float = GRID_M
    """Distance of car 0's grid slot behind the start line [m] (TORCS: 100; 0: on the line,
    timing its first lap at once)."""
    grid_spacing_m: float = 10.0
    """Distance between consecutive grid slots along the track [m]; car k stands
    ``grid_m + k * grid_spacing_m`` behind the line."""
    countdown_steps: int = COUNTDOWN_STEPS
    """Sensor messages of the start countdown, in which the car is held at rest in gear 0 and
    the replies' controls are ignored (TORCS: 49, curLapTime -0.982 .. -0.022 s; 0: none)."""
    stall_warn_s: float | None = 5.0
    """Say on stderr when the race has waited this long [s] for a car's usable reply or for a
    client to identify, at most once per this period (None: never)."""
    poll_s: float = 0.05
    """Longest blocking wait before the server checks whether it was stopped [s]."""

    def __post_init__(self) -> None:
        if not 1 <= self.cars <= MAX_CARS:
            raise ValueError(f"cars must be in 1..{MAX_CARS}, got {self.cars}")
        if not 0 <= self.port <= 65535 or (self.port and self.port + self.cars - 1 > 65535):
            raise ValueError(f"port must be 0 or leave room for {self.cars} ports, got {self.port}")
        if self.laps is not None and self.laps < 1:
            raise ValueError(f"laps must be >= 1 or None, got {self.laps}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 or None, got {self.max_steps}")
        if self.timeout_ms is not None and not (
            math.isfinite(self.timeout_ms) and self.timeout_ms > 0
        ):
            raise ValueError(f"timeout_ms must be > 0 or None, got {self.timeout_ms}")
        if self.track == "random":
            raise ValueError("the SCR server needs a fixed track (a name or an XML path)")
        if not self.client_id:
            raise ValueError("client_id must be non-empty")
        if not self.grid_spacing_m > 0:
            raise ValueError(f"grid_spacing_m must be > 0, got {self.grid_spacing_m}")
        if not (math.isfinite(self.grid_m) and self.grid_m >= 0):
            raise ValueError(f"grid_m must be >= 0 m, got {self.grid_m}")
        if self.countdown_steps < 0:
            raise ValueError(f"countdown_steps must be >= 0, got {self.countdown_steps}")
        if self.stall_warn_s is not None and not (
            math.isfinite(self.stall_warn_s) and self.stall_warn_s > 0
        ):
            raise ValueError(f"stall_warn_s must be > 0 s or None, got {self.stall_warn_s}")
        if not 0 < self.poll_s <= 1.0:
            raise ValueError(f"poll_s must be in (0, 1] s, got {self.poll_s}")


@dataclass
class CarStats:
    """Counters of one car (port)."""

    port: int
    identifications: int = 0
    """Handshakes answered with ``***identified***`` (duplicates excluded)."""
    restarts: int = 0
    """``meta 1`` replies answered with ``***restart***``."""
    datagrams: int = 0
    """Datagrams received on the car's port (from any address)."""
    replies: int = 0
    """Action replies used for a step (``deferred`` ones included)."""
    deferred: int = 0
    """Replies that came while the car already had its reply for the step (late after a
    timeout, or a second reply to one message) and answered its next sensors message."""
    superseded: int = 0
    """Held replies dropped unused: replaced by a newer reply before the car's next sensors
    message (a client sending several replies per message), or dropped by a restart or the end
    of the race."""
    timeouts: int = 0
    """Steps in which the client did not answer within ``timeout_ms`` (previous controls kept)."""
    rejected: int = 0
    """Datagrams of the car's client without any valid action group (dropped)."""
    ignored: int = 0
    """Datagrams from other addresses, or from a client that is not identified (dropped)."""
    oversized: int = 0
    """Datagrams over 1000 bytes (dropped)."""
    socket_drops: int | None = None
    """Datagrams the kernel dropped because the port's socket buffer was full (Linux's
    ``/proc/net/udp``; None where the OS does not say)."""
    stall_warnings: int = 0
    """Times the server said on stderr that it waits for this car's client."""


@dataclass
class _Car:
    index: int
    sock: socket.socket
    stats: CarStats
    addr: tuple[str, int] | None = None
    identified: bool = False
    angles_deg: tuple[float, ...] = ()
    angles_rad: np.ndarray | None = None
    sent: bool = False
    deadline: float = math.inf
    pending: codec.Actions | None = None
    held: codec.Actions | None = None
    """A reply that came while the car had its reply for the step: it answers the car's next
    sensors message (one slot: a newer reply replaces it)."""
    last: codec.Actions = field(default_factory=codec.Actions)
    replied: bool = False
    countdown: int = 0
    """Index of the next countdown message; ``countdown_steps``: the car races."""
    waiting_since: float = math.inf
    """Monotonic time [s] of the last usable reply or identification (inf: not waiting)."""
    warned_at: float = -math.inf
    """Monotonic time [s] of the last stall warning about this car."""
    dropped_rejected: int = 0
    """Rejected datagrams since the last usable reply."""
    dropped_ignored: int = 0
    """Ignored datagrams (other addresses) since the last usable reply."""
    foreign_said: bool = False
    """The first datagram from another address since the identification was reported."""
    inode: int = 0
    """The socket's inode (its line in ``/proc/net/udp``)."""


class SCRServer:
    """The embedded simulator served over SCR/UDP (see the module docstring).

    Use it as a context manager (``with SCRServer(port=0) as srv:`` serves in a thread and stops
    on exit), call :meth:`start` / :meth:`stop`, or :meth:`serve_forever` in the foreground.
    Keywords override fields of :class:`ServerConfig`.
    """

    def __init__(
        self,
        config: ServerConfig | None = None,
        *,
        log: Callable[[str], None] | None = None,
        **overrides: Any,
    ) -> None:
        cfg = config or ServerConfig()
        if overrides:
            cfg = ServerConfig(**{**asdict(cfg), **overrides})
        self.config = cfg
        self.log = log or _stderr
        """Where the stall warnings go (one line each; default: stderr)."""
        self.track = Track.load(cfg.track)
        last_slot_m = cfg.grid_m + (cfg.cars - 1) * cfg.grid_spacing_m
        if last_slot_m >= self.track.length:
            raise ValueError(
                f"the grid ({last_slot_m:g} m behind the line for {cfg.cars} car(s)) does not fit "
                f"on track {self.track.name} ({self.track.length:.0f} m)"
            )
        self.world = World(self.track, num_groups=1, cars_per_group=cfg.cars, config=WorldConfig())
        self.world.auto_gear[:] = 1 if cfg.auto_gear else 0
        self.world.focus_request_deg[:] = NO_FOCUS_DEG
        self._default_angles = tuple(float(a) for a in self.world.config.track_angles_deg)
        self._track_out = np.empty((1, SLICES["track"].stop - SLICES["track"].start))
        self._cars: list[_Car] = []
        try:
            for k in range(cfg.cars):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                port = cfg.port + k if cfg.port else 0
                try:
                    sock.bind((cfg.host, port))
                except OSError as err:
                    sock.close()
                    raise OSError(
                        err.errno, f"cannot bind UDP {cfg.host}:{port} for car {k}: {err.strerror}"
                    ) from err
                sock.setblocking(False)
                stats = CarStats(port=sock.getsockname()[1])
                car = _Car(k, sock, stats, angles_deg=self._default_angles)
                car.inode = os.fstat(sock.fileno()).st_ino
                self._cars.append(car)
        except OSError:
            self._close_sockets()
            raise
        self.ports: list[int] = [c.stats.port for c in self._cars]
        """The UDP port of each car."""
        self.steps = 0
        """Steps of the current race."""
        self.total_steps = 0
        """Steps of every race served."""
        self.races = 0
        """Races that ended (laps or steps done)."""
        names = ("datagrams", "oversized", "rejected", "ignored", "unknown_groups")
        names += ("malformed_groups", "send_errors", "recv_errors", "deferred", "superseded")
        self.counters = dict.fromkeys(names, 0)
        """Datagrams received, dropped as over 1000 bytes, dropped for lacking any valid action
        group, ignored (from an address other than the car's identified client, or not an init
        while the car has none), the unknown and malformed groups skipped inside replies,
        failed sends and receives, replies deferred to the car's next sensors message and held
        replies dropped unused (see :class:`CarStats`)."""
        self._partial_since = math.inf
        self._partial_warned_at = -math.inf
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._serving = False
        self._closed = False
        self._place_all()

    # --- life cycle ----------------------------------------------------------------------------

    def __enter__(self) -> SCRServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> SCRServer:
        """Serve in a daemon thread; returns at once (the ports are already bound)."""
        if self._thread is not None or self._closed:
            raise RuntimeError("an SCRServer serves once: make a new one")
        self._thread = threading.Thread(
            target=self.serve_forever, name=f"kerb-scr-server-{self.ports[0]}", daemon=True
        )
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop serving: every identified client gets ``***shutdown***``, the sockets close.
        Waits up to ``timeout_s`` [s] for the serving thread."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)
            if thread.is_alive():
                raise RuntimeError(f"SCR server thread did not stop within {timeout_s} s")
        if not self._serving:
            self._close()

    @property
    def running(self) -> bool:
        """True while the server loop runs."""
        return self._serving

    def serve_forever(self) -> None:
        """Serve until :meth:`stop` (or the end of the race with ``single_race``)."""
        with self._lock:
            if self._serving or self._closed:
                raise RuntimeError("this SCRServer is already serving or was stopped")
            self._serving = True
        try:
            while not self._stop.is_set():
                if self._race_over():
                    self._end_race()
                    if self.config.single_race:
                        break
                    continue
                self._send_due()
                if all(c.identified and c.pending is not None for c in self._cars):
                    self._step()
                else:
                    self._wait_and_read()
                    self._warn_stalls(time.monotonic())
        finally:
            self._close()
            self._serving = False

    @property
    def stats(self) -> dict[str, Any]:
        """Counters as plain JSON-able values."""
        return {
            "track": self.track.name,
            "track_length_m": round(float(self.track.length), 2),
            "host": self.config.host,
            "ports": list(self.ports),
            "cars": self.config.cars,
            "steps": self.steps,
            "total_steps": self.total_steps,
            "races": self.races,
            "timeout_ms": self.config.timeout_ms,
            "timeouts": sum(c.stats.timeouts for c in self._cars),
            "restarts": sum(c.stats.restarts for c in self._cars),
            "stall_warnings": sum(c.stats.stall_warnings for c in self._cars),
            **self.counters,
            "socket_drops": self._socket_drops(),
            "per_car": [asdict(c.stats) for c in self._cars],
        }

    def _socket_drops(self) -> int | None:
        """Datagrams the kernel dropped on the cars' sockets (full buffers) so far; None where
        the OS does not say. Read live while the sockets are open, kept when they close."""
        if not self._closed:
            self._read_socket_drops()
        drops = [c.stats.socket_drops for c in self._cars]
        return None if any(d is None for d in drops) else sum(d for d in drops if d is not None)

    def _read_socket_drops(self) -> None:
        try:
            lines = _PROC_NET_UDP.read_text().splitlines()[1:]
        except OSError:
            return
        by_inode = {c.inode: c for c in self._cars}
        for line in lines:
            f = line.split()
            if len(f) >= 13 and f[9].isdigit() and int(f[9]) in by_inode:
                with contextlib.suppress(ValueError):
                    by_inode[int(f[9])].stats.socket_drops = int(f[12])

    # --- the race ------------------------------------------------------------------------------

    def _grid_slot(self, k: int) -> tuple[float, float]:
        """(s [m], t [m]) of grid slot k: ``grid_m + k * grid_spacing_m`` behind the line, car 0
        centred, the others alternately left and right."""
        s = -(self.config.grid_m + k * self.config.grid_spacing_m)
        if k == 0:
            return s, 0.0
        width = float(self.track.width_at(np.zeros(1))[0])
        side = 1.0 if k % 2 else -1.0
        return s, side * 0.25 * width

    def _place_car(self, car: _Car) -> None:
        """Put the car at rest on its grid slot, with TORCS's lap count: a car behind the line
        runs its first lap from the grid (the world's laps start at -1 and its first crossing
        neither counts a lap nor restarts ``curLapTime``)."""
        s, t = self._grid_slot(car.index)
        k = car.index
        w = self.world
        # place() recomputes every car's sensors: keep the others' focus readings (a second
        # computation in the same step would see their 1 s cool-down and say -1).
        focus = w.sensors[:, SLICES["focus"]].copy()
        w.place(np.array([k]), np.array([s]), np.array([t]), np.zeros(1), 0.0)
        others = np.arange(w.sensors.shape[0]) != k
        w.sensors[others, SLICES["focus"]] = focus[others]
        if s < 0.0:
            w.laps[k] = -1
            w.lap_started[k] = True

    def _reset_car(self, car: _Car) -> None:
        self._place_car(car)
        self.world.focus_request_deg[car.index] = NO_FOCUS_DEG
        car.last = codec.Actions()
        car.pending = None
        self._drop_held(car)
        car.sent = False
        car.replied = False
        car.countdown = 0
        self._refresh_rangefinders()

    def _place_all(self) -> None:
        for car in self._cars:
            self._reset_car(car)

    def _race_over(self) -> bool:
        cfg = self.config
        if cfg.max_steps is not None and self.steps >= cfg.max_steps:
            return True
        return cfg.laps is not None and int(self.world.best_laps.max()) >= cfg.laps

    def _end_race(self) -> None:
        self._shutdown_clients()
        self.races += 1
        self.steps = 0
        self._place_all()

    def _shutdown_clients(self) -> None:
        for car in self._cars:
            if car.identified and car.addr is not None:
                self._send(car, codec.SHUTDOWN + b"\x00")
            car.identified = False
            car.pending = None
            self._drop_held(car)
            car.sent = False
            car.waiting_since = math.inf

    def _drop_held(self, car: _Car) -> None:
        if car.held is not None:
            car.held = None
            car.stats.superseded += 1
            self.counters["superseded"] += 1

    def _step(self) -> None:
        """Use every car's reply: a car in its countdown stays on the grid (its controls are
        ignored; the reply to its last countdown message drives its first step); the world
        advances when at least one car races."""
        w = self.world
        n = self.config.countdown_steps
        held: list[_Car] = []
        for car in self._cars:
            a = car.pending
            assert a is not None
            car.last = a
            car.pending = None
            car.sent = False
            k = car.index
            if car.countdown < n - 1:
                car.countdown += 1
                held.append(car)
                w.actions[k] = 0.0
                w.actions[k, car_model.A_BRAKE] = 1.0
                continue
            car.countdown = n
            w.actions[k, car_model.A_STEER] = a.steer
            w.actions[k, car_model.A_ACCEL] = a.accel
            w.actions[k, car_model.A_BRAKE] = a.brake
            w.actions[k, car_model.A_GEAR] = a.gear
            w.actions[k, car_model.A_CLUTCH] = a.clutch
            w.focus_request_deg[k] = a.focus if -90.0 <= a.focus <= 90.0 else NO_FOCUS_DEG
        if len(held) == len(self._cars):
            return  # the whole grid counts down: the world stands still
        w.step()
        for car in held:  # cars still counting down (a restart mid-race) stay on the grid
            self._place_car(car)
        self._refresh_rangefinders()
        self.steps += 1
        self.total_steps += 1

    def _refresh_rangefinders(self) -> None:
        """Recompute the track rangefinders of cars whose client asked for other angles."""
        w = self.world
        st = w.state
        for car in self._cars:
            if car.angles_rad is None:
                continue
            i = slice(car.index, car.index + 1)
            scr_sensors.track_sensors_serial(
                w.sensor_table, w.piece[i], st[i, car_model.X], st[i, car_model.Y],
                st[i, car_model.YAW], w.sensors[i, COL["trackPos"]], car.angles_rad,
                MAX_RANGE_M, self._track_out,
            )  # fmt: skip
            w.sensors[car.index, SLICES["track"]] = self._track_out[0]

    # --- messages ------------------------------------------------------------------------------

    def _send(self, car: _Car, msg: bytes) -> None:
        if car.addr is None:
            return
        try:
            car.sock.sendto(msg, car.addr)
        except OSError:
            self.counters["send_errors"] += 1

    def sensor_row(self, index: int) -> np.ndarray:
        """The sensors car ``index``'s client gets next (79,): the world's, or during the car's
        countdown TORCS's pre-start values (``curLapTime`` -0.982 + 0.02 k [s], gear 0)."""
        car = self._cars[index]
        row = self.world.sensors[index].copy()
        if car.countdown < self.config.countdown_steps:
            row[COL["curLapTime"]] = round(
                COUNTDOWN_FIRST_S + car.countdown * self.world.config.dt_s, 9
            )
            row[COL["gear"]] = 0.0
        return row

    def _send_due(self) -> None:
        """Send the current sensors to every identified client that has not had them; a held
        reply answers them at once."""
        now = time.monotonic()
        timeout = self.config.timeout_ms
        for car in self._cars:
            if car.identified and not car.sent:
                self._send(car, codec.format_sensors(self.sensor_row(car.index)))
                car.sent = True
                car.deadline = math.inf if timeout is None else now + timeout / 1000.0
                if car.held is not None:
                    acts, car.held = car.held, None
                    car.stats.deferred += 1
                    self.counters["deferred"] += 1
                    self._take(car, acts)

    def _wait_and_read(self) -> None:
        """Wait for datagrams (at most until the nearest reply deadline or ``poll_s``) and read
        every socket that has some, up to ``_READ_BURST`` each."""
        wait = self.config.poll_s
        now = time.monotonic()
        for car in self._cars:
            if car.identified and car.sent and car.pending is None:
                wait = min(wait, car.deadline - now)
        readable: list[socket.socket] = []
        with contextlib.suppress(OSError, ValueError):
            readable, _, _ = select.select([c.sock for c in self._cars], [], [], max(wait, 0.0))
        for sock in readable:
            car = next(c for c in self._cars if c.sock is sock)
            for _ in range(_READ_BURST):
                try:
                    data, addr = sock.recvfrom(_RECV_BYTES)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    self.counters["recv_errors"] += 1
                    break
                self._handle(car, data, addr)
        self._expire(time.monotonic())

    def _expire(self, now: float) -> None:
        """Cars past their reply deadline keep their previous controls for this step."""
        for car in self._cars:
            if car.identified and car.sent and car.pending is None and now >= car.deadline:
                car.pending = car.last
                car.stats.timeouts += 1

    def _ignore(self, car: _Car) -> None:
        self.counters["ignored"] += 1
        car.stats.ignored += 1
        car.dropped_ignored += 1

    def _handle(self, car: _Car, data: bytes, addr: tuple[str, int]) -> None:
        c = self.counters
        c["datagrams"] += 1
        car.stats.datagrams += 1
        if len(data) > codec.MAX_DATAGRAM:
            c["oversized"] += 1
            car.stats.oversized += 1
            return
        if car.identified and addr != car.addr:
            # As TORCS: identification happens before the race; another address can neither
            # take the car over nor drive it.
            self._ignore(car)
            if not car.foreign_said:
                car.foreign_said = True
                assert car.addr is not None
                self.log(
                    f"SCR server: car {car.index} (UDP {self.config.host}:{car.stats.port}): "
                    f"ignoring datagrams from {addr[0]}:{addr[1]}: the car's client is "
                    f"{car.addr[0]}:{car.addr[1]} until it restarts (meta 1) or the race ends"
                )
            return
        if codec.is_init(data, self.config.client_id):
            if car.identified and not car.replied:
                self._send(car, codec.IDENTIFIED + b"\x00")
                return
            _, angles = codec.parse_init(data)
            self._identify(car, addr, angles)
            return
        if not car.identified:
            self._ignore(car)
            return
        acts, report = codec.parse_actions_with_report(data)
        if report.groups == 0:
            c["rejected"] += 1
            car.stats.rejected += 1
            car.dropped_rejected += 1
            return
        c["unknown_groups"] += report.unknown
        c["malformed_groups"] += report.malformed
        car.replied = True
        self._usable(car)
        if acts.meta == 1 or (car.sent and car.pending is None):
            self._take(car, acts)
            return
        # The car has its reply for this step (or its sensors are not out yet): the newest
        # such reply answers its next sensors message.
        self._drop_held(car)
        car.held = acts

    def _take(self, car: _Car, acts: codec.Actions) -> None:
        """Use a reply: ``meta 1`` restarts the car, anything else is its reply for the step."""
        if acts.meta == 1:
            car.stats.restarts += 1
            car.identified = False
            car.sent = False
            car.pending = None
            self._drop_held(car)
            car.waiting_since = math.inf
            self._send(car, codec.RESTART + b"\x00")
            return
        car.pending = acts
        car.stats.replies += 1

    def _usable(self, car: _Car) -> None:
        """The car's client answered (or identified): the stall clock starts again."""
        car.waiting_since = time.monotonic()
        car.dropped_rejected = 0
        car.dropped_ignored = 0

    def _warn_stalls(self, now: float) -> None:
        """Say on stderr (at most once per ``stall_warn_s``) what the race waits for."""
        period = self.config.stall_warn_s
        if period is None:
            return
        where = self.config.host
        for car in self._cars:
            if not (car.identified and car.sent and car.pending is None):
                continue
            waited = now - car.waiting_since
            if waited < period or now - car.warned_at < period:
                continue
            car.warned_at = now
            car.stats.stall_warnings += 1
            assert car.addr is not None
            mode = (
                "the race waits for it (lockstep; a reply timeout, kerb serve --timeout-ms MS, "
                "lets the race go on without it)"
                if self.config.timeout_ms is None
                else f"it keeps its previous controls ({car.stats.timeouts} reply timeouts)"
            )
            self.log(
                f"SCR server: car {car.index} (UDP {where}:{car.stats.port}): no usable reply "
                f"from its client {car.addr[0]}:{car.addr[1]} for {waited:.0f} s "
                f"({car.dropped_rejected} datagram(s) without an action group rejected, "
                f"{car.dropped_ignored} from other addresses ignored); {mode}"
            )
        waiting = [c for c in self._cars if not c.identified]
        if not waiting or len(waiting) == len(self._cars):
            self._partial_since = math.inf
            return
        self._partial_since = min(self._partial_since, now)
        if now - self._partial_since >= period and now - self._partial_warned_at >= period:
            self._partial_warned_at = now
            ports = ", ".join(str(c.stats.port) for c in waiting)
            self.log(
                f"SCR server: the race waits {now - self._partial_since:.0f} s for the client(s) "
                f"of car(s) {', '.join(str(c.index) for c in waiting)} to identify (UDP {where} "
                f"port(s) {ports}); the identified cars stand still until then"
            )

    def _identify(self, car: _Car, addr: tuple[str, int], angles: tuple[float, ...]) -> None:
        car.addr = addr
        car.identified = True
        car.foreign_said = False
        car.angles_deg = tuple(float(a) for a in angles)
        if car.angles_deg == self._default_angles:
            car.angles_rad = None
        else:
            car.angles_rad = scr_sensors.client_angles_to_rad(car.angles_deg)
        car.stats.identifications += 1
        self._reset_car(car)
        self._usable(car)
        self._send(car, codec.IDENTIFIED + b"\x00")

    def _close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._shutdown_clients()
            self._read_socket_drops()
            self._close_sockets()
            self._closed = True

    def _close_sockets(self) -> None:
        for car in self._cars:
            with contextlib.suppress(OSError):
                car.sock.close()
