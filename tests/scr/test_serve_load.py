"""``kerb serve --cars 10`` under load: ten clients at once, three of them faulty.

The load test starts ``kerb serve`` as a subprocess (so that its memory is its own, read from
``/proc/PID/status``) with TORCS's reply timeout (10 ms), on ten free loopback ports, and drives
it with ten client threads (:class:`LoadClient`):

- seven good clients (the reference client's parser and P-controller, two of them with the
  gym_torcs rangefinder angles) that answer every sensors message once;
- ``stop``: drives, then stops answering mid-race and closes its socket;
- ``flood``: drives, and after each reply floods garbage (random bytes, HTTP, broken groups,
  datagrams over 1000 bytes; a fixed seed) at its own port and at the other nine;
- ``fast``: answers every sensors message ten times (ten times a client's rate).

It checks that every good client was answered after every reply it sent and that each of its
replies was used, that the counters account for every datagram the clients sent (the stopped
client's timeouts, the garbage, the extra replies), and that the server's resident memory stays
flat between the end of the warm-up and the end of the run (:data:`RSS_GROWTH_BOUND_KB`).

``benchmarks/soak_serve.py`` reuses :class:`ServeProcess` and :class:`LoadClient` for the
30-minute soak.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from scr_reference_client import ANGLES, Controller, action_message, parse

from kerb.apps.cli.serve import _summary_line
from kerb.scr import codec
from kerb.scr.server import COUNTDOWN_STEPS, SCRServer
from kerb.sim import car as car_model

HOST = "127.0.0.1"
TRACK = "oval"
CARS = 10
KINDS = ("good", "good", "stop", "good", "flood", "good", "good", "fast", "good", "good")
"""The client of each car (port)."""
DEFAULT_ANGLES = " ".join(str(a) for a in range(-90, 91, 10))
GYM_ANGLE_CARS = (3, 8)
"""Good clients that ask for the gym_torcs angles (their rangefinders are recomputed)."""
TIMEOUT_MS = 10.0
"""TORCS's reply wait: without one, the stopped client would hold the race forever."""
STOP_AFTER = 400
"""Sensors messages the ``stop`` client answers before it goes silent (49 of countdown)."""
FAST_X = 10
FLOOD_OWN = 20
"""Garbage datagrams the ``flood`` client sends its own port after each reply..."""
FLOOD_OTHERS = 18
"""... and to the other ports (two each), from the same socket."""
WARMUP_S = 3.0
RUN_S = 14.0
RSS_GROWTH_BOUND_KB = 1024
"""How much the server's VmRSS may grow from the end of the warm-up to the end of the run [kB].
Measured here (2 shared cores): 0 to 8 kB in seven runs of about 1800 rounds and 95000
datagrams each (40000 of them garbage, 15000 superseded replies). A server that kept about
16 bytes per datagram it got (a list of the datagrams' lengths, tried) grew 1268 kB in the same
run; 1024 kB (one pymalloc arena) is far above the noise and catches that."""


# --- the server as a subprocess ---------------------------------------------------------------


def free_port_block(n: int, host: str = HOST) -> int:
    """A first port p such that p..p+n-1 are free UDP ports on ``host`` (checked by binding)."""
    for _ in range(100):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind((host, 0))
            base = s.getsockname()[1]
        if base + n - 1 > 65535:
            continue
        socks: list[socket.socket] = []
        try:
            for p in range(base, base + n):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(sock)
                sock.bind((host, p))
            return base
        except OSError:
            continue
        finally:
            for sock in socks:
                sock.close()
    raise RuntimeError(f"no block of {n} free UDP ports on {host}")


def rss_kb(pid: int) -> int:
    """VmRSS of process ``pid`` [kB] (``/proc/PID/status``)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for pid {pid}")


def kerb_command() -> list[str]:
    exe = Path(sys.executable).parent / "kerb"
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "kerb.apps.cli"]


class ServeProcess:
    """``kerb serve --cars N --json`` on a free block of ports, in its own process group;
    :meth:`stop` sends SIGTERM and returns the final counters."""

    def __init__(self, cars: int, *, timeout_ms: float | None, track: str = TRACK) -> None:
        self.cars = cars
        # Files, not pipes: a pipe nobody reads would block the server once it is full.
        self._log = tempfile.TemporaryFile()  # noqa: SIM115  (closed by kill())
        self._out = tempfile.TemporaryFile()  # noqa: SIM115
        env = dict(os.environ, OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
        for _ in range(3):
            self._log.seek(0)
            self._log.truncate()
            self.port = free_port_block(cars)
            cmd = [*kerb_command(), "serve", "--cars", str(cars), "--port", str(self.port)]
            cmd += ["--track", track, "--json"]
            if timeout_ms is not None:
                cmd += ["--timeout-ms", str(timeout_ms)]
            self.command = cmd
            self.proc = subprocess.Popen(
                cmd, stdin=subprocess.DEVNULL, stdout=self._out, stderr=self._log, env=env,
                start_new_session=True,
            )  # fmt: skip
            if self._wait_ready(60.0):
                return
            if "cannot bind" not in self.log_text():
                break  # not a port race: say what it said
        said = self.log_text()[-2000:]
        self.kill()
        raise RuntimeError(f"kerb serve did not start: {said}")

    def _wait_ready(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if "kerb serve: track" in self.log_text():
                return True
            if self.proc.poll() is not None:
                return False
            time.sleep(0.05)
        return False

    @property
    def ports(self) -> list[int]:
        return list(range(self.port, self.port + self.cars))

    def log_text(self) -> str:
        self._log.seek(0)
        return self._log.read().decode("utf-8", "replace")

    def rss_kb(self) -> int:
        return rss_kb(self.proc.pid)

    def stop(self, timeout_s: float = 20.0) -> dict[str, Any]:
        """SIGTERM, wait, the ``--json`` counters."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise
        self._out.seek(0)
        text = self._out.read().decode()
        if self.proc.returncode != 0:
            raise RuntimeError(f"kerb serve exited {self.proc.returncode}: {self.log_text()}")
        return json.loads(text)

    def kill(self) -> None:
        """SIGKILL if still running; closes the output files."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
        self._log.close()
        self._out.close()


# --- the clients ------------------------------------------------------------------------------


def garbage_pool(seed: int = 0, n: int = 64) -> list[bytes]:
    """``n`` datagrams that are no SCR message: over 1000 bytes, or neither an init nor a reply
    with any valid action group (checked with kerb's codec); a fixed ``seed``."""
    rng = random.Random(seed)
    texts = (
        b"",
        b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n",
        b"(((",
        b")(",
        b"(bogus 1)(accel zz)",
        b"(accel nan)(steer inf)(gear)",
        b"\x00" * 40,
        b"scr(init 1 2 3)",
    )
    pool: list[bytes] = []
    while len(pool) < n:
        kind = len(pool) % 4
        if kind == 0:
            msg = rng.randbytes(rng.randint(1, 990))
        elif kind == 1:
            msg = rng.choice((b"x", b"(accel 1)")) * rng.randint(1001, 3500)
            msg = msg[: max(1001, len(msg))]
        else:
            msg = rng.choice(texts)
        if len(msg) <= codec.MAX_DATAGRAM and (
            codec.is_init(msg) or codec.parse_actions_with_report(msg)[1].groups
        ):
            continue  # random bytes that happen to hold a message
        pool.append(msg)
    return pool


@dataclass
class Tally:
    """What one client sent and got."""

    kind: str
    port: int
    sent_to: Counter = field(default_factory=Counter)
    """Datagrams sent, by destination port."""
    inits: int = 0
    replies: int = 0
    """Valid action replies sent (``fast``: every copy)."""
    sensors: int = 0
    answered: int = 0
    """Sensors messages that came after one of this client's replies."""
    controls: int = 0
    oversized: int = 0
    garbage_own: int = 0
    """Garbage within 1000 bytes sent to its own port (the server rejects it)."""
    garbage_others: int = 0
    """Garbage within 1000 bytes sent to the other ports (the server ignores it)."""
    max_answer_s: float = 0.0
    """Longest wait from a reply to the next sensors message [s]."""
    unanswered: int = 0
    """Replies after which no sensors message came within the client's wait."""
    stopped_at: int | None = None
    error: str | None = None

    @property
    def sent(self) -> int:
        return sum(self.sent_to.values())


class LoadClient(threading.Thread):
    """One SCR client of a load: ``kind`` is ``good``, ``stop``, ``flood`` or ``fast`` (see
    the module docstring). It drives until ``stop_event`` (or ``***shutdown***``)."""

    def __init__(
        self,
        kind: str,
        port: int,
        ports: list[int],
        stop_event: threading.Event,
        *,
        angles: str = DEFAULT_ANGLES,
        seed: int = 0,
        wait_s: float = 5.0,
    ) -> None:
        super().__init__(name=f"load-{kind}-{port}", daemon=True)
        self.kind = kind
        self.port = port
        self.others = [p for p in ports if p != port]
        self.stop_event = stop_event
        self.angles = angles
        self.wait_s = wait_s
        self.tally = Tally(kind, port)
        self._garbage = garbage_pool(seed) if kind == "flood" else []
        self._g = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def run(self) -> None:
        try:
            self._drive()
        except Exception as err:  # noqa: BLE001  (reported by the test)
            self.tally.error = f"{type(err).__name__}: {err}"
        finally:
            self.sock.close()

    def _send(self, msg: bytes, port: int) -> None:
        self.sock.sendto(msg, (HOST, port))
        self.tally.sent_to[port] += 1

    def _recv(self, timeout_s: float) -> bytes | None:
        self.sock.settimeout(max(timeout_s, 1e-3))
        try:
            data, _ = self.sock.recvfrom(4096)
        except TimeoutError:
            return None
        return data.rstrip(b"\x00").strip()

    def _identify(self) -> None:
        init = f"SCR(init {self.angles})".encode()
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            self._send(init, self.port)
            self.tally.inits += 1
            retry = min(time.monotonic() + 1.0, deadline)
            while (left := retry - time.monotonic()) > 0:
                if self._recv(left) == b"***identified***":
                    self.tally.controls += 1
                    return
        raise TimeoutError(f"no ***identified*** on port {self.port}")

    def _flood(self) -> None:
        t = self.tally
        for k in range(FLOOD_OWN + FLOOD_OTHERS):
            msg = self._garbage[self._g % len(self._garbage)]
            self._g += 1
            own = k < FLOOD_OWN
            self._send(msg, self.port if own else self.others[k % len(self.others)])
            if len(msg) > codec.MAX_DATAGRAM:
                t.oversized += 1
            elif own:
                t.garbage_own += 1
            else:
                t.garbage_others += 1

    def _drive(self) -> None:
        t = self.tally
        self._identify()
        ctl = Controller(max_speed_kmh=60.0)
        replied_at: float | None = None
        while not self.stop_event.is_set():
            data = self._recv(self.wait_s)
            if data is None:
                if replied_at is not None and not self.stop_event.is_set():
                    t.unanswered += 1
                break
            if data.startswith(b"***"):
                t.controls += 1
                if data == b"***shutdown***":
                    break
                continue
            t.sensors += 1
            if replied_at is not None:
                t.answered += 1
                t.max_answer_s = max(t.max_answer_s, time.monotonic() - replied_at)
            if self.kind == "stop" and t.sensors > STOP_AFTER:
                t.stopped_at = t.sensors
                break
            msg = action_message(*ctl.act(parse(data)))
            for _ in range(FAST_X if self.kind == "fast" else 1):
                self._send(msg, self.port)
                t.replies += 1
            replied_at = time.monotonic()
            if self.kind == "flood":
                self._flood()


def start_clients(ports: list[int], stop_event: threading.Event, kinds=KINDS) -> list[LoadClient]:  # noqa: ANN001
    clients = [
        LoadClient(
            kind, port, ports, stop_event, seed=k,
            angles=ANGLES if k in GYM_ANGLE_CARS else DEFAULT_ANGLES,
        )
        for k, (kind, port) in enumerate(zip(kinds, ports, strict=True))
    ]  # fmt: skip
    for c in clients:
        c.start()
    return clients


# --- the load test ----------------------------------------------------------------------------


def test_serve_10_cars_with_a_stopped_a_flooding_and_a_fast_client() -> None:
    server = ServeProcess(CARS, timeout_ms=TIMEOUT_MS)
    stop_event = threading.Event()
    clients: list[LoadClient] = []
    try:
        rss_start = server.rss_kb()
        t0 = time.monotonic()
        clients = start_clients(server.ports, stop_event)
        time.sleep(WARMUP_S)
        rss_warm = server.rss_kb()
        samples = [rss_warm]
        while time.monotonic() < t0 + WARMUP_S + RUN_S:
            time.sleep(0.5)
            samples.append(server.rss_kb())
        rss_end = samples[-1]
        stop_event.set()
        for c in clients:
            c.join(10.0)
        assert not any(c.is_alive() for c in clients)
        time.sleep(1.0)  # the server reads what is left, held replies answer its next messages
        stats = server.stop()
    finally:
        stop_event.set()
        server.kill()
    tallies = [c.tally for c in clients]
    by_kind = {t.kind: t for t in tallies}
    per_car = stats["per_car"]
    rounds = stats["total_steps"] + COUNTDOWN_STEPS - 1  # the first 48 rounds count down
    # Datagrams the kernel dropped because a socket buffer was full (the flooding client
    # catching up on queued messages while the server is descheduled: 0 in most runs here, up
    # to 194 of 100000): the exact counts below may be short by that many.
    sent = sum(t.sent for t in tallies)
    drops = stats["socket_drops"]
    car_drops = [car["socket_drops"] for car in per_car]
    assert drops is not None and drops == sum(car_drops) <= 0.01 * sent, car_drops
    print(
        f"\nkerb serve --cars {CARS}: {rounds} rounds in {WARMUP_S + RUN_S:.0f} s, "
        f"{sent} datagrams; VmRSS {rss_start} kB at start, {rss_warm} kB "
        f"after warm-up, {rss_end} kB at the end (growth {rss_end - rss_warm} kB, samples "
        f"{min(samples)}..{max(samples)} kB); timeouts per car "
        f"{[c['timeouts'] for c in per_car]}; socket drops {car_drops}; "
        f"fast client: {per_car[KINDS.index('fast')]}; "
        f"longest wait for an answer {max(t.max_answer_s for t in tallies):.3f} s"
    )
    assert all(t.error is None for t in tallies), [t.error for t in tallies]
    assert stats["races"] == 0 and stats["restarts"] == 0
    assert rounds > 300, "too few rounds to mean anything"

    # Every good client was answered after every reply it sent, and every reply was used, or
    # superseded: after timeouts a client that fell behind answers several queued messages at
    # once, and only the newest of those replies counts (one per timeout at most).
    for k, (t, car) in enumerate(zip(tallies, per_car, strict=True)):
        if t.kind not in ("good", "flood"):
            continue
        assert t.unanswered == 0 and t.answered == t.replies - 1 and t.replies > 300, (k, t)
        assert 0 <= t.replies - (car["replies"] + car["superseded"]) <= car_drops[k], (k, car, t)
        assert car["superseded"] <= car["timeouts"] + 1, (k, car)
    # Each car got one reply or one timeout per round (the last round may be in progress).
    for k, car in enumerate(per_car):
        assert rounds <= car["replies"] + car["timeouts"] <= rounds + 1, (k, car, rounds)
        assert car["identifications"] == 1, (k, car)

    # The stopped client: its car kept its controls, one timeout per round after it stopped.
    stopped = per_car[KINDS.index("stop")]
    assert by_kind["stop"].stopped_at == STOP_AFTER + 1
    assert by_kind["stop"].replies == STOP_AFTER
    stop_drops = car_drops[KINDS.index("stop")]
    assert 0 <= STOP_AFTER - (stopped["replies"] + stopped["superseded"]) <= stop_drops
    assert stopped["timeouts"] >= rounds - STOP_AFTER
    assert stats["timeouts"] >= stopped["timeouts"]

    # The fast client: one reply per round used, the other nine superseded, none queued.
    fast, ft = per_car[KINDS.index("fast")], by_kind["fast"]
    assert ft.replies == FAST_X * ft.sensors
    fast_drops = car_drops[KINDS.index("fast")]
    assert 0 <= ft.replies - (fast["replies"] + fast["superseded"]) <= fast_drops
    assert fast["replies"] <= ft.sensors + 2 and fast["deferred"] > 0

    # The garbage: every datagram any client sent is counted, in the right place.
    ports = list(stats["ports"])
    assert stats["datagrams"] + drops == sent
    for k, car in enumerate(per_car):
        assert car["datagrams"] + car_drops[k] == sum(t.sent_to[ports[k]] for t in tallies), k
    fl = by_kind["flood"]
    assert min(fl.garbage_own, fl.garbage_others, fl.oversized) > 3000
    assert 0 <= fl.oversized - stats["oversized"] <= drops
    assert stats["rejected"] == per_car[KINDS.index("flood")]["rejected"]
    assert 0 <= fl.garbage_own - stats["rejected"] <= drops
    assert 0 <= fl.garbage_others - stats["ignored"] <= drops
    assert stats["superseded"] == sum(c["superseded"] for c in per_car)

    # Memory: flat after the warm-up.
    assert rss_end - rss_warm < RSS_GROWTH_BOUND_KB, samples
    assert max(samples) - rss_warm < RSS_GROWTH_BOUND_KB, samples


# --- the counters, in-process -----------------------------------------------------------------


class _Raw:
    def __init__(self, port: int) -> None:
        self.port = port
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(5.0)

    def send(self, msg: bytes) -> None:
        self.sock.sendto(msg, (HOST, self.port))

    def recv(self, timeout_s: float = 5.0) -> bytes | None:
        self.sock.settimeout(timeout_s)
        try:
            return self.sock.recvfrom(4096)[0].rstrip(b"\x00")
        except TimeoutError:
            return None

    def identify(self) -> None:
        self.send(codec.format_init())
        assert self.recv() == b"***identified***"


def _wait(cond, timeout_s: float = 5.0) -> bool:  # noqa: ANN001
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not cond():
        time.sleep(0.01)
    return cond()


def test_extra_replies_are_held_one_deep_and_the_newest_answers_the_next_message() -> None:
    """Lockstep, two cars: car 0's client answers one message five times while car 1's client
    has not answered: the first reply is used, the newest waits for car 0's next message, the
    three between are superseded; nothing queues."""
    with SCRServer(port=0, track=TRACK, cars=2, countdown_steps=0) as srv:
        a, b = _Raw(srv.ports[0]), _Raw(srv.ports[1])
        try:
            a.identify()
            b.identify()
            assert a.recv().startswith(b"(") and b.recv().startswith(b"(")
            for accel in (0.1, 0.2, 0.3, 0.4, 0.5):
                a.send(codec.format_actions(codec.Actions(accel=accel)))
            assert _wait(lambda: srv.stats["datagrams"] == 7)
            car0 = srv.stats["per_car"][0]
            assert (car0["replies"], car0["superseded"], car0["deferred"]) == (1, 3, 0)
            assert srv.steps == 0  # car 1 has not answered
            b.send(codec.format_actions(codec.Actions(brake=1.0)))
            assert b.recv().startswith(b"(") and a.recv().startswith(b"(")  # step 1
            # Car 0's held reply (accel 0.5) answered its second message at once.
            car0 = srv.stats["per_car"][0]
            assert (car0["replies"], car0["superseded"], car0["deferred"]) == (2, 3, 1)
            b.send(codec.format_actions(codec.Actions(brake=1.0)))
            assert b.recv().startswith(b"(") and a.recv().startswith(b"(")  # step 2
            assert srv.steps == 2
            assert srv.world.actions[0, car_model.A_ACCEL] == pytest.approx(0.5)
            b.send(codec.format_actions(codec.Actions(brake=1.0)))
            assert a.recv(0.3) is None and srv.steps == 2  # no queued reply drives step 3
            stats = srv.stats
            assert stats["superseded"] == 3 and stats["deferred"] == 1
            assert stats["rejected"] == stats["ignored"] == stats["oversized"] == 0
        finally:
            a.sock.close()
            b.sock.close()


def test_meta_1_restarts_at_once_and_is_never_superseded() -> None:
    with SCRServer(port=0, track=TRACK, cars=2, countdown_steps=0) as srv:
        a, b = _Raw(srv.ports[0]), _Raw(srv.ports[1])
        try:
            a.identify()
            b.identify()
            assert a.recv().startswith(b"(") and b.recv().startswith(b"(")
            a.send(codec.format_actions(codec.Actions(accel=1.0)))
            a.send(codec.format_actions(codec.Actions(accel=0.5)))  # held
            a.send(codec.format_actions(codec.Actions(meta=1)))  # drops the held one
            a.send(codec.format_actions(codec.Actions(accel=0.2)))  # not identified: ignored
            assert a.recv() == b"***restart***"
            assert _wait(lambda: srv.stats["datagrams"] == 6)
            stats = srv.stats
            assert stats["restarts"] == 1 and stats["superseded"] == 1 and stats["ignored"] == 1
        finally:
            a.sock.close()
            b.sock.close()


def test_socket_drops_come_from_proc_net_udp(tmp_path, monkeypatch) -> None:  # noqa: ANN001
    import kerb.scr.server as server_mod

    srv = SCRServer(port=0, track=TRACK, cars=2)
    try:
        inodes = [os.fstat(c.sock.fileno()).st_ino for c in srv._cars]
        head = "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid"
        rows = [
            f" {k}: 0100007F:{p:04X} 00000000:0000 07 00000000:00000000 00:00000000 00000000"
            f"     0        0 {ino} 2 0000000000000000 {drops}"
            for k, (p, ino, drops) in enumerate(zip(srv.ports, inodes, (7, 5), strict=True))
        ]
        fake = tmp_path / "udp"
        fake.write_text("\n".join([head, *rows]) + "\n")
        monkeypatch.setattr(server_mod, "_PROC_NET_UDP", fake)
        stats = srv.stats
        assert stats["socket_drops"] == 12
        assert [c["socket_drops"] for c in stats["per_car"]] == [7, 5]
        monkeypatch.setattr(server_mod, "_PROC_NET_UDP", tmp_path / "none")
        assert srv.stats["socket_drops"] == 12  # the last known counts
    finally:
        srv.stop()
    assert srv.stats["socket_drops"] == 12  # kept after the sockets closed


def test_summary_line_names_every_kind_of_drop() -> None:
    stats = {
        "total_steps": 10, "races": 0, "timeouts": 3, "restarts": 0, "oversized": 2,
        "rejected": 4, "ignored": 5, "superseded": 9, "socket_drops": 0,
    }  # fmt: skip
    line = _summary_line(stats)
    assert "dropped datagrams 20 (2 oversized, 4 without an action group, 5 from other " in line
    assert "9 superseded replies" in line and "lost in full socket buffers 0" in line
    line = _summary_line({**stats, "oversized": 0, "rejected": 0, "ignored": 0, "superseded": 0})
    assert line.endswith("dropped datagrams 0, lost in full socket buffers 0")
    assert "socket buffers" not in _summary_line({**stats, "socket_drops": None})
