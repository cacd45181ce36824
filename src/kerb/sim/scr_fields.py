"""The SCR sensor set: names, sizes and the column layout of ``World.sensors``.

One row of ``World.sensors`` holds every SCR sensor of one car, in the order the SCR server sends
them; :data:`SLICES` maps a sensor name to its columns. Units are those of SCR: radians, metres,
seconds, km/h, rpm, rad/s, litres.
"""

from __future__ import annotations

FIELDS: tuple[tuple[str, int], ...] = (
    ("angle", 1),  # track tangent heading minus car yaw [rad], in [-pi, pi)
    ("curLapTime", 1),  # [s]
    ("damage", 1),  # damage points
    ("distFromStart", 1),  # [m] along the centreline from the start line
    ("distRaced", 1),  # [m] driven since the race start
    ("fuel", 1),  # [l]
    ("gear", 1),  # -1, 0, 1..6
    ("lastLapTime", 1),  # [s], 0 before the first lap
    ("opponents", 36),  # [m], nearest opponent per 10-degree sector, max 200
    ("racePos", 1),  # 1-based position in the race
    ("rpm", 1),  # engine [rev/min]
    ("speedX", 1),  # [km/h], car frame forward
    ("speedY", 1),  # [km/h], car frame left
    ("speedZ", 1),  # [km/h], car frame up
    ("track", 19),  # [m], range to the road edge along each rangefinder, max 200, -1 off track
    ("trackPos", 1),  # 2 * (offset from the centreline, + left) / road width
    ("wheelSpinVel", 4),  # [rad/s], FL, FR, RL, RR
    ("z", 1),  # [m], height of the car's centre of mass above the road surface
    ("focus", 5),  # [m], 5 rangefinders 1 degree apart around the focus direction, -1 when unset
)

NAMES: tuple[str, ...] = tuple(name for name, _ in FIELDS)
SIZES: dict[str, int] = dict(FIELDS)


def _slices() -> dict[str, slice]:
    out: dict[str, slice] = {}
    start = 0
    for name, size in FIELDS:
        out[name] = slice(start, start + size)
        start += size
    return out


SLICES: dict[str, slice] = _slices()
N_SENSORS: int = sum(SIZES.values())
"""Columns of one sensor row (79)."""

# Column indices of the scalar sensors, for numba kernels that fill a row.
COL = {name: SLICES[name].start for name in NAMES}

MAX_RANGE_M = 200.0
"""Range of the track, focus and opponents sensors [m]."""

DEFAULT_TRACK_ANGLES_DEG: tuple[float, ...] = tuple(float(a) for a in range(-90, 91, 10))
"""SCR's fallback rangefinder angles [deg]; positive angles point to the car's right."""

GYM_TORCS_TRACK_ANGLES_DEG: tuple[float, ...] = (
    -45,
    -19,
    -12,
    -7,
    -4,
    -2.5,
    -1.7,
    -1,
    -0.5,
    0,
    0.5,
    1,
    1.7,
    2.5,
    4,
    7,
    12,
    19,
    45,
)
"""The angles the well-known Python SCR client asks for [deg]."""
