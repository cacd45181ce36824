"""Encoding and decoding of SCR messages (the TORCS ``scr_server`` UDP protocol).

Messages are ASCII text, one UDP datagram each, at most :data:`MAX_DATAGRAM` bytes:

* sensors (server -> client): ``(angle 0.01)(curLapTime 3.2)...(focus -1 -1 -1 -1 -1)`` in the
  order of :data:`kerb.sim.scr_fields.FIELDS`, terminated by a NUL byte;
* actions (client -> server): ``(accel a)(brake b)(gear g)(steer s)(clutch c)(focus f)(meta m)``;
* the handshake ``SCR(init a1 ... a19)`` (client) and the control strings ``***identified***``,
  ``***restart***`` and ``***shutdown***`` (server, NUL-terminated).

Sensor values are written with :data:`SENSOR_DIGITS` (7) significant digits (``%.7g``: the
precision of a float32, e.g. 1 cm of ``distRaced`` at 12 km, 10 um of a 12 m rangefinder); TORCS
itself writes 6 (C++ stream default). Magnitudes below :data:`SENSOR_ZERO_BELOW` are written as
``0`` (a car at rest would otherwise report speeds like ``7.39e-176``). A row whose message would
not fit in the datagram limit is written with fewer digits, one at a time, so
:func:`format_sensors` always returns a valid datagram. Actions are written as the well-known
Python client writes them: ``%.3f`` for every number, gear and meta included.

Actions are read as TORCS's ``scr_server`` reads them where clients rely on it: ``(focus -90 -45
0 45 90)`` (snakeoil3 sends five values) is focus -90, the first value; ``meta`` restarts the
race only when it equals 1 (``1``, ``1.000``), not for any value >= 0.5.

Parsers never fail on content: unknown groups and malformed groups (non-numeric or non-finite
values, wrong value counts) are skipped and counted in a :class:`ParseReport`; missing groups
take defaults. Only a datagram longer than :data:`MAX_DATAGRAM` bytes raises :class:`SCRError`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from kerb.errors import KerbError
from kerb.sim.scr_fields import (
    DEFAULT_TRACK_ANGLES_DEG,
    FIELDS,
    MAX_RANGE_M,
    N_SENSORS,
    SIZES,
    SLICES,
)

MAX_DATAGRAM = 1000
"""Largest SCR datagram [bytes], the terminating NUL included."""
SENSOR_DIGITS = 7
"""Significant digits of sensor values in :func:`format_sensors` (before any shortening)."""
ACTION_DECIMALS = 3
"""Decimals of every action value in :func:`format_actions` (the Python client's ``%.3f``)."""
SENSOR_ZERO_BELOW = 1e-12
"""Sensor magnitudes below this are written as 0 [the sensor's unit]: float64 round-off and the
exponential decay of a car coming to rest (speeds like 7.39e-176 km/h), far below the resolution
of any SCR sensor (the finest, angle [rad] and trackPos, mean something down to about 1e-7), and
values a float32 client could not even hold (below 1.2e-38). -0 is written as 0 too."""
DEFAULT_ID = "SCR"
"""Client id of the handshake (the server only checks this prefix)."""

IDENTIFIED = b"***identified***"
"""Server's answer to a valid ``SCR(init ...)``."""
RESTART = b"***restart***"
"""Server's answer to ``meta 1``: the race restarts, the client must identify again."""
SHUTDOWN = b"***shutdown***"
"""Server's message when the race ends (laps done, quit)."""
_CONTROL = {IDENTIFIED: "identified", RESTART: "restart", SHUTDOWN: "shutdown"}

SENSOR_DEFAULTS = np.zeros(N_SENSORS)
"""Values of sensor groups missing from a message: 0, except racePos 1, opponents 200 m (none
seen), track and focus -1 (no reading)."""
SENSOR_DEFAULTS[SLICES["racePos"]] = 1.0
SENSOR_DEFAULTS[SLICES["opponents"]] = MAX_RANGE_M
SENSOR_DEFAULTS[SLICES["track"]] = -1.0
SENSOR_DEFAULTS[SLICES["focus"]] = -1.0
SENSOR_DEFAULTS.setflags(write=False)

SENSOR_RANGES: dict[str, tuple[float, float]] = {
    "angle": (-math.pi, math.pi),
    "gear": (-1.0, 6.0),
    "opponents": (0.0, MAX_RANGE_M),
    "racePos": (1.0, math.inf),
    "track": (-1.0, MAX_RANGE_M),
    "focus": (-1.0, MAX_RANGE_M),
}
"""Documented ranges that :func:`parse_sensors` clips to (other sensors are not clipped)."""

ACTION_RANGES: dict[str, tuple[float, float]] = {
    "accel": (0.0, 1.0),
    "brake": (0.0, 1.0),
    "gear": (-1.0, 6.0),
    "steer": (-1.0, 1.0),
    "clutch": (0.0, 1.0),
}
"""Ranges that :func:`parse_actions` clips to; focus is kept (outside [-90, 90]: no reading)."""

_GROUP = re.compile(r"\(([^()]*)\)")


class SCRError(KerbError, ValueError):
    """A message that breaks the SCR protocol (too long for a datagram, not a message at all)."""


@dataclass(frozen=True)
class ParseReport:
    """What a parser found besides the values: the groups it used, skipped or missed."""

    groups: int = 0
    """Groups parsed and used."""
    unknown: int = 0
    """Groups with a name the message type does not have (skipped)."""
    unknown_names: tuple[str, ...] = ()
    """Distinct unknown group names, in order of appearance."""
    malformed: int = 0
    """Groups with non-numeric or non-finite values or the wrong number of values (skipped)."""
    clipped: int = 0
    """Values moved into their documented range."""
    stray: int = 0
    """Non-blank characters outside any ``(...)`` group (ignored)."""
    missing: tuple[str, ...] = ()
    """Known groups absent from the message (defaults used)."""

    @property
    def clean(self) -> bool:
        """True when nothing was skipped, clipped or missing."""
        return not (self.unknown or self.malformed or self.clipped or self.stray or self.missing)


@dataclass(frozen=True)
class Actions:
    """One client reply: the car controls and the meta command, with SCR's defaults."""

    accel: float = 0.0
    """Throttle in [0, 1]."""
    brake: float = 0.0
    """Brake pedal in [0, 1]."""
    gear: int = 1
    """Gear -1 (reverse), 0 (neutral), 1..6."""
    steer: float = 0.0
    """Steering in [-1, 1], +1 = full left (full lock about 0.366 rad)."""
    clutch: float = 0.0
    """Clutch pedal in [0, 1], 1 = disengaged."""
    focus: float = 0.0
    """Focus direction [deg] in [-90, 90]; any other value asks for no focus reading."""
    meta: int = 0
    """1 asks the server to restart the race (any other value: no restart)."""


# --- datagram text ----------------------------------------------------------------------------


def _text(data: bytes | bytearray | memoryview | str) -> str:
    """The message as text without trailing NULs and whitespace; SCRError when too long."""
    raw = data.encode("utf-8", "replace") if isinstance(data, str) else bytes(data)
    if len(raw) > MAX_DATAGRAM:
        raise SCRError(
            f"SCR datagram of {len(raw)} bytes exceeds the protocol's {MAX_DATAGRAM} bytes"
        )
    return raw.decode("latin-1").rstrip("\x00 \t\r\n\f\v")


def _groups(text: str) -> tuple[list[tuple[str, list[str]]], int, int]:
    """(name, value tokens) of each ``(...)`` group, the count of empty groups and the count of
    stray non-blank characters outside groups."""
    out: list[tuple[str, list[str]]] = []
    empty = 0
    for inner in _GROUP.findall(text):
        tokens = inner.split()
        if tokens:
            out.append((tokens[0], tokens[1:]))
        else:
            empty += 1
    stray = sum(1 for c in _GROUP.sub("", text) if not c.isspace())
    return out, empty, stray


def _numbers(tokens: list[str]) -> list[float] | None:
    """Finite floats of ``tokens``, or None if any token is not a finite decimal number."""
    try:
        # float() also takes "1_000", "inf" and "nan": the first is refused here, the others
        # by the finiteness check.
        values = [float(tok) for tok in tokens if "_" not in tok]
    except ValueError:
        return None
    if len(values) != len(tokens) or not all(map(math.isfinite, values)):
        return None
    return values


def control_message(data: bytes | bytearray | memoryview | str) -> str | None:
    """``"identified"``, ``"restart"`` or ``"shutdown"`` for the server's control strings, else
    None (SCRError for an oversized datagram)."""
    return _CONTROL.get(_text(data).strip().encode("latin-1"))


# --- sensors ----------------------------------------------------------------------------------


def _sensor_template(digits: int) -> str:
    spec = f"%.{digits}g"
    return "".join(f"({name} {' '.join([spec] * size)})" for name, size in FIELDS)


_SENSOR_TEMPLATES = {d: _sensor_template(d) for d in range(1, 18)}


def format_sensors(row: np.ndarray | Sequence[float], digits: int | None = None) -> bytes:
    """The sensor message of one SCR row (79,), NUL-terminated, at most 1000 bytes.

    ``digits``: significant digits of every value; None writes :data:`SENSOR_DIGITS` and drops
    digits (down to 1) until the message fits; an explicit count that does not fit is an
    SCRError. Values are printed with ``%.<digits>g``; magnitudes below
    :data:`SENSOR_ZERO_BELOW` (and -0) as ``0``.
    """
    values = np.asarray(row, dtype=np.float64)
    if values.shape != (N_SENSORS,):
        raise SCRError(f"an SCR sensor row has {N_SENSORS} values, got shape {values.shape}")
    values = np.where(np.abs(values) < SENSOR_ZERO_BELOW, 0.0, values)
    items = tuple(values.tolist())
    candidates = range(SENSOR_DIGITS, 0, -1) if digits is None else (int(digits),)
    for d in candidates:
        if d not in _SENSOR_TEMPLATES:
            raise SCRError(f"digits must be in 1..17, got {d}")
        msg = (_SENSOR_TEMPLATES[d] % items).encode("ascii") + b"\x00"
        if len(msg) <= MAX_DATAGRAM:
            return msg
    raise SCRError(
        f"sensor message with {candidates[-1]} digits is {len(msg)} bytes, over {MAX_DATAGRAM}"
    )


def _sensor_bounds() -> tuple[np.ndarray, np.ndarray]:
    lo = np.full(N_SENSORS, -np.inf)
    hi = np.full(N_SENSORS, np.inf)
    for name, (a, b) in SENSOR_RANGES.items():
        lo[SLICES[name]] = a
        hi[SLICES[name]] = b
    return lo, hi


_SENSOR_LO, _SENSOR_HI = _sensor_bounds()


def parse_sensors(
    data: bytes | bytearray | memoryview | str,
) -> tuple[np.ndarray, ParseReport]:
    """(row (79,) float64, report) of a sensor message; absent groups take
    :data:`SENSOR_DEFAULTS`, values are clipped to :data:`SENSOR_RANGES`."""
    groups, empty, stray = _groups(_text(data))
    row = SENSOR_DEFAULTS.copy()
    seen: set[str] = set()
    unknown_names: list[str] = []
    unknown = 0
    malformed = empty
    for name, tokens in groups:
        size = SIZES.get(name)
        if size is None:
            unknown += 1
            if name not in unknown_names:
                unknown_names.append(name)
            continue
        values = _numbers(tokens)
        if values is None or len(values) != size:
            malformed += 1
            continue
        row[SLICES[name]] = values
        seen.add(name)
    # The defaults lie inside the ranges: only parsed values can be clipped.
    clipped = int(np.count_nonzero((row < _SENSOR_LO) | (row > _SENSOR_HI)))
    if clipped:
        np.clip(row, _SENSOR_LO, _SENSOR_HI, out=row)
    report = ParseReport(
        groups=len(seen),
        unknown=unknown,
        unknown_names=tuple(unknown_names),
        malformed=malformed,
        clipped=clipped,
        stray=stray,
        missing=tuple(name for name, _ in FIELDS if name not in seen),
    )
    return row, report


# --- actions ----------------------------------------------------------------------------------

_ACTION_NAMES = ("accel", "brake", "gear", "steer", "clutch", "focus", "meta")


def format_actions(actions: Actions) -> bytes:
    """``(accel a)(brake b)(gear g)(steer s)(clutch c)(focus f)(meta m)``, every number ``%.3f``
    like the well-known Python client (no NUL: clients send the bare text)."""
    return "".join(
        f"({name} {float(getattr(actions, name)):.{ACTION_DECIMALS}f})" for name in _ACTION_NAMES
    ).encode("ascii")


def parse_actions_with_report(
    data: bytes | bytearray | memoryview | str,
) -> tuple[Actions, ParseReport]:
    """(actions, report) of a client reply; see :func:`parse_actions`."""
    groups, empty, stray = _groups(_text(data))
    values: dict[str, float] = {}
    unknown_names: list[str] = []
    unknown = 0
    malformed = empty
    clipped = 0
    for name, tokens in groups:
        if name not in _ACTION_NAMES:
            unknown += 1
            if name not in unknown_names:
                unknown_names.append(name)
            continue
        # TORCS reads the first value of focus: (focus -90 -45 0 45 90) is -90.
        nums = _numbers(tokens[:1] if name == "focus" else tokens)
        if nums is None or len(nums) != 1:
            malformed += 1
            continue
        v = nums[0]
        if name in ACTION_RANGES:
            lo, hi = ACTION_RANGES[name]
            if v < lo or v > hi:
                clipped += 1
                v = min(max(v, lo), hi)
        values[name] = v
    defaults = Actions()
    acts = Actions(
        accel=values.get("accel", defaults.accel),
        brake=values.get("brake", defaults.brake),
        gear=int(math.floor(values["gear"] + 0.5)) if "gear" in values else defaults.gear,
        steer=values.get("steer", defaults.steer),
        clutch=values.get("clutch", defaults.clutch),
        focus=values.get("focus", defaults.focus),
        meta=int(values["meta"] == 1.0) if "meta" in values else defaults.meta,
    )
    report = ParseReport(
        groups=len(values),
        unknown=unknown,
        unknown_names=tuple(unknown_names),
        malformed=malformed,
        clipped=clipped,
        stray=stray,
        missing=tuple(n for n in _ACTION_NAMES if n not in values),
    )
    return acts, report


def parse_actions(data: bytes | bytearray | memoryview | str) -> Actions:
    """The :class:`Actions` of a client reply. Tolerant: floats where integers are meant
    (``(gear 2.000)``: rounded; ``(meta 1.000)``: meta is 1 for a value equal to 1 and 0 for any
    other, as TORCS restarts only on meta == 1), focus with several values takes the first (as
    TORCS), missing fields take the defaults, unknown and malformed groups are skipped, values
    are clipped to :data:`ACTION_RANGES`. SCRError only for a datagram over 1000 bytes."""
    return parse_actions_with_report(data)[0]


# --- handshake --------------------------------------------------------------------------------


def _angle_text(a: float) -> str:
    return f"{float(a):g}"


def format_init(angles: Sequence[float] = DEFAULT_TRACK_ANGLES_DEG, id: str = DEFAULT_ID) -> bytes:
    """``SCR(init a1 ... a19)``: the client's identification with its 19 rangefinder angles
    [deg, + to the car's right]."""
    angles = [float(a) for a in angles]
    if len(angles) != SIZES["track"] or not all(math.isfinite(a) for a in angles):
        raise SCRError(f"the handshake needs 19 finite rangefinder angles, got {angles}")
    if not id or any(c in id for c in "() \t\r\n\x00"):
        raise SCRError(f"client id must be non-empty, without parentheses or blanks: {id!r}")
    msg = f"{id}(init {' '.join(_angle_text(a) for a in angles)})".encode("ascii")
    if len(msg) > MAX_DATAGRAM:
        raise SCRError(f"init message of {len(msg)} bytes exceeds {MAX_DATAGRAM}")
    return msg


def is_init(data: bytes | bytearray | memoryview | str, id: str = DEFAULT_ID) -> bool:
    """True when the datagram starts with the client id (all the server checks, as TORCS)."""
    return _text(data).lstrip().startswith(id)


def parse_init(data: bytes | bytearray | memoryview | str) -> tuple[str, tuple[float, ...]]:
    """(id, 19 angles [deg]) of a handshake; missing or malformed angles (not 19 finite
    numbers) fall back to -90, -80, ..., 90. The id is the text before the first ``(``."""
    text = _text(data)
    head, _, _ = text.partition("(")
    client_id = head.strip()
    angles: tuple[float, ...] = DEFAULT_TRACK_ANGLES_DEG
    groups, _, _ = _groups(text)
    for name, tokens in groups:
        if name == "init":
            nums = _numbers(tokens)
            if nums is not None and len(nums) == SIZES["track"]:
                angles = tuple(nums)
            break
    return client_id, angles
