"""The SCR rangefinders (track, focus), the opponents sensor and TORCS's ``-noisy`` sensor noise.

Rangefinders cast a ray from the car's centre and walk the track's pieces the way TORCS's SCR
server does: inside a piece the ray leaves the piece's region either through a road edge (the
reading) or through the piece's start or end line, where it goes on in the previous or next piece.
A piece is a straight (edges: the lines at t = +-W/2) or a constant-curvature arc (edges: the
circles of radius 1/|k| -+ W/2 around the arc centre; start and end: the radial half-lines). Where
the width changes between pieces, a ray crossing the boundary line outside the new piece's half
width hits the step.

Angles. The kernels take *world* headings [rad, counter-clockwise from +x]. SCR client angles
[deg] point clockwise (+a is a degrees to the car's right), so a client angle ``a`` becomes the
car-frame offset ``-radians(a)`` and the world heading ``yaw - radians(a)``;
:func:`client_angles_to_rad` does the conversion for the rangefinder kernels.

Tables. Every kernel that takes ``table`` accepts either :attr:`kerb.sim.track.Track.table` or
:func:`sensor_table` of it: the same columns plus the per-piece geometry the rays need (start and
end tangents, end point). With the plain table that geometry is recomputed (sines and cosines)
for every further piece a ray walks into; with :func:`sensor_table` it is read, which makes the
rangefinders 1.1 to 1.6 times as fast (more on tracks of many short pieces). Both give identical
readings.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from kerb.sim._jit import serial_and_parallel
from kerb.sim.track import CURV, CX, CY, H0, LEN, N_COLS, WIDTH, X0, Y0

TRACK_NOISE = 0.1
"""Relative standard deviation of the track rangefinders' noise (TORCS ``__NOISE_STD__``)."""
OPPONENT_NOISE = 0.02
"""Relative standard deviation of the opponents sensor's noise (``__OPP_NOISE_STD__``)."""
FOCUS_NOISE = 0.01
"""Relative standard deviation of the focus rangefinders' noise (``__FOCUS_NOISE_STD__``)."""

FOCUS_COOLDOWN_S = 1.0
"""After a focus reading, SCR answers -1 for this long [s]."""
FOCUS_LIMIT_DEG = 90.0
"""Focus requests outside [-90, 90] degrees give no reading."""
N_FOCUS = 5
"""Focus rays, 1 degree apart, centred on the requested direction."""
N_SECTORS = 36
"""Opponent sectors of 10 degrees."""
MISSING = -1.0
"""The value SCR sends for a reading it does not have (off track, focus cool-down)."""

# Extra columns of sensor_table(table), after the N_COLS columns of Track.table (grade included).
TAN0_X = N_COLS  # cos of the heading at the piece's start
TAN0_Y = N_COLS + 1  # sin of the heading at the piece's start
X1 = N_COLS + 2  # centreline end, world x [m]
Y1 = N_COLS + 3  # centreline end, world y [m]
TAN1_X = N_COLS + 4  # cos of the heading at the piece's end
TAN1_Y = N_COLS + 5  # sin of the heading at the piece's end
N_SENSOR_COLS = N_COLS + 6

MAX_PIECE_STEPS = 2048
"""Bound on the pieces one ray may walk through (a guard; real rays need far fewer)."""
_PARALLEL_EPS = 1e-12  # |cos| below which a ray counts as parallel to a start/end line
_TAU_MIN = 1e-6  # [m] a ray that just entered a piece leaves it through the other line no sooner
_STEP_TOL = 1e-9  # [m] slack on the half width when a ray enters a piece
_SECTOR_PER_RAD = N_SECTORS / (2.0 * math.pi)


# --- geometry ------------------------------------------------------------------------------


@njit(cache=True)
def _compute_geometry(table, i):  # noqa: ANN001, ANN202
    """(cos h0, sin h0, x1 [m], y1 [m], cos h1, sin h1) of piece ``i``, as the track layout."""
    h0 = table[i, H0]
    k = table[i, CURV]
    length = table[i, LEN]
    c0 = math.cos(h0)
    s0 = math.sin(h0)
    if k == 0.0:
        return c0, s0, table[i, X0] + length * c0, table[i, Y0] + length * s0, c0, s0
    h1 = h0 + k * length
    c1 = math.cos(h1)
    s1 = math.sin(h1)
    return c0, s0, table[i, CX] + s1 / k, table[i, CY] - c1 / k, c1, s1


@njit(cache=True)
def _geometry(table, i, extended):  # noqa: ANN001, ANN202
    if extended:
        return (
            table[i, TAN0_X], table[i, TAN0_Y], table[i, X1], table[i, Y1],
            table[i, TAN1_X], table[i, TAN1_Y],
        )  # fmt: skip
    return _compute_geometry(table, i)


@njit(cache=True)
def _fill_sensor_table(table, out):  # noqa: ANN001, ANN202
    for i in range(table.shape[0]):
        for c in range(N_COLS):
            out[i, c] = table[i, c]
        c0, s0, x1, y1, c1, s1 = _compute_geometry(table, i)
        out[i, TAN0_X] = c0
        out[i, TAN0_Y] = s0
        out[i, X1] = x1
        out[i, Y1] = y1
        out[i, TAN1_X] = c1
        out[i, TAN1_Y] = s1


def sensor_table(table: np.ndarray) -> np.ndarray:
    """Track.table (n, N_COLS) extended with the ray geometry: (n, N_SENSOR_COLS) float64.

    The first N_COLS columns are Track.table's, so the result also works with the track kernels.
    Build it once per track; the result is read-only like Track.table.
    """
    table = np.ascontiguousarray(table, dtype=np.float64)
    if table.ndim != 2 or table.shape[1] < N_COLS:
        raise ValueError(f"expected a Track.table of shape (n, {N_COLS}), got {table.shape}")
    out = np.empty((table.shape[0], N_SENSOR_COLS), dtype=np.float64)
    _fill_sensor_table(table[:, :N_COLS], out)
    out.setflags(write=False)
    return out


def client_angles_to_rad(angles_deg: np.ndarray | list[float] | tuple[float, ...]) -> np.ndarray:
    """SCR client angles [deg, + to the car's right] as car-frame heading offsets [rad, + left]."""
    return -np.radians(np.asarray(angles_deg, dtype=np.float64))


# --- the rangefinder ray -------------------------------------------------------------------


@njit(cache=True)
def _inside_arc_wedge(a, b, span):  # noqa: ANN001, ANN202
    """Whether a point ``a`` [m] past the start line and ``b`` [m] past the end line (signed,
    along the tangents) lies in an arc's angular sector of ``span`` radians."""
    if span <= math.pi:
        return a >= 0.0 and b <= 0.0
    return a >= 0.0 or b <= 0.0


@njit(cache=True)
def _ray(table, extended, i, geometry, x, y, dx, dy, max_range):  # noqa: ANN001, ANN202, PLR0912, PLR0915
    """Distance [m] along the unit direction (dx, dy) from (x, y) in piece ``i`` (0 <= i < n)
    to the first road edge; ``geometry`` is ``_geometry(table, i, extended)``."""
    n = table.shape[0]
    px = x
    py = y
    dist = 0.0
    entered = 0  # +1: through this piece's start line (moving forward), -1: its end line
    for it in range(MAX_PIECE_STEPS):
        if it == 0:
            c0, s0, x1, y1, c1, s1 = geometry
        else:
            c0, s0, x1, y1, c1, s1 = _geometry(table, i, extended)
        x0 = table[i, X0]
        y0 = table[i, Y0]
        cx = table[i, CX]
        cy = table[i, CY]
        k = table[i, CURV]
        hw = 0.5 * table[i, WIDTH]
        # Distance to the first road edge inside this piece's band or annulus.
        if k == 0.0:
            t0 = (py - y0) * c0 - (px - x0) * s0
            if entered != 0 and abs(t0) > hw + _STEP_TOL:
                return min(dist, max_range)  # the width steps down here: the ray hits the step
            lat = dy * c0 - dx * s0
            if lat > 0.0:
                tau_edge = (hw - t0) / lat
            elif lat < 0.0:
                tau_edge = (-hw - t0) / lat
            else:
                tau_edge = math.inf
        else:
            qx = px - cx
            qy = py - cy
            qq = qx * qx + qy * qy
            r = 1.0 / abs(k)
            if entered != 0 and abs(math.sqrt(qq) - r) > hw + _STEP_TOL:
                return min(dist, max_range)
            b = qx * dx + qy * dy
            r_out = r + hw
            tau_edge = -b + math.sqrt(max(b * b - (qq - r_out * r_out), 0.0))
            r_in = r - hw
            if r_in > 0.0 and b < 0.0:
                c_in = qq - r_in * r_in
                disc = b * b - c_in
                if disc >= 0.0:
                    tau_in = c_in / (-b + math.sqrt(disc))
                    if tau_in < tau_edge:
                        tau_edge = tau_in
        tau_edge = max(tau_edge, 0.0)
        # Distance to the end line (moving forward) or the start line (moving backward).
        tau_line = math.inf
        step = 0
        along_end = dx * c1 + dy * s1
        if along_end > _PARALLEL_EPS:
            tau = ((x1 - px) * c1 + (y1 - py) * s1) / along_end
            if entered == 1:
                ok = tau > _TAU_MIN
            elif tau >= 0.0 or k == 0.0:
                ok = True
            else:  # a crossing behind the ray: only if the point already lies past the end
                a = (px - x0) * c0 + (py - y0) * s0
                ok = not _inside_arc_wedge(a, -tau * along_end, abs(k) * table[i, LEN])
            tau = max(tau, 0.0)
            if ok and k != 0.0:  # arcs: the radial half-line, not the full line
                ok = ((px + tau * dx - cx) * (x1 - cx) + (py + tau * dy - cy) * (y1 - cy)) > 0.0
            if ok:
                tau_line = tau
                step = 1
        along_start = dx * c0 + dy * s0
        if along_start < -_PARALLEL_EPS:
            tau = ((x0 - px) * c0 + (y0 - py) * s0) / along_start
            if entered == -1:
                ok = tau > _TAU_MIN
            elif tau >= 0.0 or k == 0.0:
                ok = True
            else:
                b_end = (px - x1) * c1 + (py - y1) * s1
                ok = not _inside_arc_wedge(-tau * along_start, b_end, abs(k) * table[i, LEN])
            tau = max(tau, 0.0)
            if ok and k != 0.0:
                ok = ((px + tau * dx - cx) * (x0 - cx) + (py + tau * dy - cy) * (y0 - cy)) > 0.0
            if ok and tau < tau_line:
                tau_line = tau
                step = -1
        if tau_edge <= tau_line:
            return min(dist + tau_edge, max_range)
        dist += tau_line
        if dist >= max_range:
            return max_range
        px += tau_line * dx
        py += tau_line * dy
        i = (i + step) % n
        entered = step
    return min(dist, max_range)


@njit(cache=True)
def ray_to_edge(table, piece, x, y, heading, max_range):  # noqa: ANN001, ANN201
    """Distance [m] from (x, y) [m] along world ``heading`` [rad] to the first road edge.

    ``piece`` is the row of ``table`` holding the point (as :func:`kerb.sim.track.locate`
    returns); ``table`` is Track.table or :func:`sensor_table` of it. Returns ``max_range`` [m]
    when no edge is that close.
    """
    extended = table.shape[1] >= N_SENSOR_COLS
    i = piece % table.shape[0]
    geometry = _geometry(table, i, extended)
    return _ray(table, extended, i, geometry, x, y, math.cos(heading), math.sin(heading), max_range)


# --- batched rangefinders ------------------------------------------------------------------


def _track_sensors_impl(table, piece, x, y, yaw, track_pos, angles_rad, max_range, out):  # noqa: ANN001, ANN202
    """Rangefinder distances [m] of N cars into ``out`` (N, len(angles_rad)).

    ``angles_rad`` are car-frame heading offsets [rad, counter-clockwise, + left], i.e.
    ``-radians(client angles)`` (see :func:`client_angles_to_rad`); a ray points along
    ``yaw + angles_rad[j]``. Rows of cars with |track_pos| > 1 are all -1 (SCR: off track).
    """
    extended = table.shape[1] >= N_SENSOR_COLS
    n = table.shape[0]
    m = angles_rad.shape[0]
    cos_a = np.cos(angles_rad)
    sin_a = np.sin(angles_rad)
    for i in prange(piece.shape[0]):
        if abs(track_pos[i]) > 1.0:
            for j in range(m):
                out[i, j] = MISSING
        else:
            p = piece[i] % n
            geometry = _geometry(table, p, extended)
            cy = math.cos(yaw[i])
            sy = math.sin(yaw[i])
            for j in range(m):
                dx = cy * cos_a[j] - sy * sin_a[j]  # direction yaw + angles_rad[j]
                dy = sy * cos_a[j] + cy * sin_a[j]
                out[i, j] = _ray(table, extended, p, geometry, x[i], y[i], dx, dy, max_range)


track_sensors_serial, track_sensors_parallel = serial_and_parallel(_track_sensors_impl)


def _focus_sensors_impl(table, piece, x, y, yaw, track_pos, focus_deg, next_allowed, now,  # noqa: ANN001, ANN202
                        max_range, out):  # fmt: skip
    """Focus rangefinders [m] of N cars into ``out`` (N, 5), with SCR's 1 s cool-down.

    ``focus_deg`` (N,) is the requested direction in client degrees (+ to the car's right); the
    five rays point at focus - 2 .. focus + 2 degrees. ``next_allowed`` (N,) [s] is read and
    updated: a car gets a reading when it is on track (|track_pos| <= 1), asks for a focus in
    [-90, 90] and ``now`` [s] >= next_allowed (1e-9 s slack for rounding in an accumulated
    clock); then next_allowed = now + 1 s. Otherwise the row is -1 and next_allowed is unchanged.
    Focus is not noisy here: apply :func:`add_noise` with FOCUS_NOISE to the result.
    """
    extended = table.shape[1] >= N_SENSOR_COLS
    n = table.shape[0]
    for i in prange(piece.shape[0]):
        f = focus_deg[i]
        if (
            abs(track_pos[i]) <= 1.0
            and -FOCUS_LIMIT_DEG <= f <= FOCUS_LIMIT_DEG
            and next_allowed[i] <= now + 1e-9
        ):
            p = piece[i] % n
            geometry = _geometry(table, p, extended)
            for j in range(N_FOCUS):
                heading = yaw[i] - math.radians(f + (j - N_FOCUS // 2))
                out[i, j] = _ray(
                    table, extended, p, geometry, x[i], y[i], math.cos(heading),
                    math.sin(heading), max_range,
                )  # fmt: skip
            next_allowed[i] = now + FOCUS_COOLDOWN_S
        else:
            for j in range(N_FOCUS):
                out[i, j] = MISSING


focus_sensors_serial, focus_sensors_parallel = serial_and_parallel(_focus_sensors_impl)
focus_sensors = focus_sensors_serial
"""Alias of :func:`focus_sensors_serial`."""


# --- opponents -----------------------------------------------------------------------------


@njit(cache=True)
def sector_of(bearing):  # noqa: ANN001, ANN201
    """Opponent sector (0..35) of a car-frame ``bearing`` [rad, counter-clockwise from ahead].

    Sector k covers bearings in (180 - 10(k+1), 180 - 10k] degrees: 0 is just left of straight
    behind, 17 just left of ahead, 18 just right of ahead (it holds 0), 35 just right of behind.
    """
    return int(math.floor((math.pi - bearing) * _SECTOR_PER_RAD + 1e-9)) % N_SECTORS


def _opponent_sensors_impl(x, y, yaw, group_start, max_range, out):  # noqa: ANN001, ANN202
    """Nearest-opponent distances [m] (centre to centre) per 10-degree sector into ``out``
    (N, 36); ``max_range`` where a sector holds no car of the same group within range.

    Group g holds cars ``group_start[g] .. group_start[g + 1] - 1`` (group_start: (G + 1,)
    int64, ascending, group_start[-1] == N); cars of different groups never see each other.
    """
    for g in prange(group_start.shape[0] - 1):
        lo = group_start[g]
        hi = group_start[g + 1]
        for i in range(lo, hi):
            for k in range(N_SECTORS):
                out[i, k] = max_range
        for i in range(lo, hi):
            for j in range(i + 1, hi):
                dx = x[j] - x[i]
                dy = y[j] - y[i]
                d = math.sqrt(dx * dx + dy * dy)
                if d >= max_range:
                    continue
                theta = math.atan2(dy, dx)
                k = sector_of(theta - yaw[i])
                if d < out[i, k]:
                    out[i, k] = d
                k = sector_of(theta + math.pi - yaw[j])
                if d < out[j, k]:
                    out[j, k] = d


opponent_sensors_serial, opponent_sensors_parallel = serial_and_parallel(_opponent_sensors_impl)


# --- noise ---------------------------------------------------------------------------------


def add_noise(
    values: np.ndarray,
    rel_sigma: float,
    rng: np.random.Generator,
    missing: float = MISSING,
    max_range: float = 200.0,
) -> np.ndarray:
    """A noisy copy of sensor ``values`` [m]: each multiplied by N(1, rel_sigma), as TORCS's
    ``-noisy``; entries equal to ``missing`` stay as they are, the rest are clipped to
    [0, max_range] [m]. Draws one normal per entry (missing or not) from ``rng``."""
    values = np.asarray(values, dtype=np.float64)
    factor = rng.normal(1.0, rel_sigma, size=values.shape)
    noisy = np.clip(values * factor, 0.0, max_range)
    return np.where(values == missing, values, noisy)
