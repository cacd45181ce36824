"""An SCR client: the UDP side a learner talks through to real TORCS or any SCR server.

Every wait is bounded: the handshake gives up after ``connect_timeout_s`` with an
:class:`SCRConnectionError` naming the host and port, and a read gives up after
``reply_timeout_s``. Nothing here loops forever.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from kerb.errors import KerbError
from kerb.scr import codec
from kerb.sim.scr_fields import DEFAULT_TRACK_ANGLES_DEG

_RECV_BYTES = 65536


class SCRConnectionError(KerbError, ConnectionError):
    """No SCR server answered (in time) at the given host and port."""


@dataclass(frozen=True)
class Message:
    """One datagram from the server: sensors, or a control string."""

    kind: str
    """``"sensors"``, ``"identified"``, ``"restart"`` or ``"shutdown"``."""
    row: np.ndarray | None = None
    """The 79 sensor values (``kind == "sensors"`` only)."""
    report: codec.ParseReport | None = None
    """What the sensor parser skipped or missed (``kind == "sensors"`` only)."""


class SCRClient:
    """One car's client: handshake, action replies, sensor reads, restarts.

    ``angles`` are the 19 rangefinder angles of the handshake [deg, + to the car's right].
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 3001,
        *,
        client_id: str = codec.DEFAULT_ID,
        angles: Sequence[float] = DEFAULT_TRACK_ANGLES_DEG,
        connect_timeout_s: float = 10.0,
        reply_timeout_s: float = 10.0,
        init_retry_s: float = 1.0,
    ) -> None:
        for name, value in (
            ("connect_timeout_s", connect_timeout_s),
            ("reply_timeout_s", reply_timeout_s),
            ("init_retry_s", init_retry_s),
        ):
            if not value > 0:
                raise ValueError(f"{name} must be > 0 s, got {value}")
        self.host = host
        self.port = int(port)
        self.client_id = client_id
        self.init_message = codec.format_init(angles, client_id)
        self.connect_timeout_s = float(connect_timeout_s)
        self.reply_timeout_s = float(reply_timeout_s)
        self.init_retry_s = float(init_retry_s)
        self.identified = False
        """True between ``***identified***`` and ``***restart***`` / ``***shutdown***``."""
        self.stray_messages = 0
        """Datagrams dropped while waiting for something else (stale sensors, duplicates)."""
        self._sock: socket.socket | None = None

    @property
    def where(self) -> str:
        return f"{self.host}:{self.port}"

    def _socket(self) -> socket.socket:
        if self._sock is None:
            try:
                infos = socket.getaddrinfo(self.host, self.port, socket.AF_INET, socket.SOCK_DGRAM)
            except OSError as err:
                raise SCRConnectionError(f"cannot resolve SCR server {self.where}: {err}") from err
            self._addr = infos[0][4]
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        return self._sock

    def close(self) -> None:
        """Close the socket (a later :meth:`identify` opens a new one)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self.identified = False

    def _send(self, msg: bytes) -> None:
        try:
            self._socket().sendto(msg, self._addr)
        except OSError as err:
            raise SCRConnectionError(f"cannot send to SCR server {self.where}: {err}") from err

    def _recv(self, timeout_s: float) -> bytes | None:
        """One datagram, or None when nothing came within ``timeout_s`` [s]."""
        sock = self._socket()
        if timeout_s <= 0:
            return None
        sock.settimeout(timeout_s)
        start = time.monotonic()
        try:
            data, _ = sock.recvfrom(_RECV_BYTES)
            return data
        except TimeoutError:
            return None
        except OSError:
            # An ICMP error (nothing listens there): wait out the rest instead of spinning.
            time.sleep(max(0.0, min(0.05, timeout_s - (time.monotonic() - start))))
            return None

    def _decode(self, data: bytes) -> Message | None:
        try:
            kind = codec.control_message(data)
            if kind is not None:
                return Message(kind)
            row, report = codec.parse_sensors(data)
        except codec.SCRError:
            return None
        if report.groups == 0:
            return None
        return Message("sensors", row, report)

    def read(self, timeout_s: float | None = None) -> Message:
        """The next message; SCRConnectionError when none comes within ``timeout_s`` [s]
        (default ``reply_timeout_s``). Undecodable datagrams are counted and skipped."""
        timeout = self.reply_timeout_s if timeout_s is None else float(timeout_s)
        deadline = time.monotonic() + timeout
        while True:
            data = self._recv(deadline - time.monotonic())
            if data is None:
                if time.monotonic() >= deadline:
                    raise SCRConnectionError(
                        f"the SCR server at {self.where} sent nothing for {timeout:g} s "
                        "(is it running, or is the race waiting for other clients?)"
                    )
                continue
            msg = self._decode(data)
            if msg is None:
                self.stray_messages += 1
                continue
            if msg.kind in ("restart", "shutdown"):
                self.identified = False
            return msg

    def identify(self) -> int:
        """Send the handshake every ``init_retry_s`` until ``***identified***``; returns the
        number of handshakes sent. SCRConnectionError after ``connect_timeout_s``."""
        deadline = time.monotonic() + self.connect_timeout_s
        attempts = 0
        while True:
            now = time.monotonic()
            if now >= deadline:
                raise SCRConnectionError(
                    f"no SCR server answered at {self.where} within {self.connect_timeout_s:g} s "
                    f"({attempts} handshake(s) sent): start one (kerb serve --port {self.port}, "
                    "or TORCS with the scr_server robot) or check host and port"
                )
            self._send(self.init_message)
            attempts += 1
            retry_at = min(now + self.init_retry_s, deadline)
            while time.monotonic() < retry_at:
                data = self._recv(retry_at - time.monotonic())
                if data is None:
                    continue
                msg = self._decode(data)
                if msg is not None and msg.kind == "identified":
                    self.identified = True
                    return attempts
                self.stray_messages += 1

    def send_actions(self, actions: codec.Actions) -> None:
        """Send one reply (``%.3f`` numbers)."""
        self._send(codec.format_actions(actions))

    def restart(self, timeout_s: float | None = None) -> bool:
        """Ask for a restart (``meta 1``) and wait up to ``timeout_s`` [s] for ``***restart***``
        or ``***shutdown***``; True when one came. The client must then :meth:`identify`."""
        timeout = self.reply_timeout_s if timeout_s is None else float(timeout_s)
        self.send_actions(codec.Actions(meta=1))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            data = self._recv(deadline - time.monotonic())
            if data is None:
                continue
            msg = self._decode(data)
            if msg is not None and msg.kind in ("restart", "shutdown"):
                self.identified = False
                return True
            self.stray_messages += 1
        self.identified = False
        return False
