"""Rendering: egocentric bird's-eye images for pixel observations, top-down scenes, GIFs.

Every image here is a rectangular *view* of the world: an origin (x, y) [m] and a heading yaw
[rad, counter-clockwise from +x] that points up in the image; the view covers ``ahead_m`` in
front of the origin, ``behind_m`` behind it and ``side_m`` to each side. Pixel (row, col) samples
the world at its centre: ``forward = ahead_m - (row + 0.5) * m_per_row`` and
``left = side_m - (col + 0.5) * m_per_col`` metres from the origin, with
``m_per_row = (ahead_m + behind_m) / height_px`` and ``m_per_col = 2 side_m / width_px``. Row 0
is the far end ahead, column 0 is the left side.

The road is rasterised piece by piece (rows of :attr:`Track.table`), not located pixel by pixel:
each piece near the view is cut into chunks about a road width long, and only the pixels in a
chunk's bounding box are tested, with the piece's exact curvilinear coordinates (the formulas of
``track.piece_local``). A pixel takes the piece whose centreline is nearest relative to its half
width, as ``track.locate_global`` does, so road that comes back into view (a hairpin) is drawn,
the image depends on no tracking state, and a pixel no piece claims is off-road: pixels far from
the track are never computed, only filled. Where a piece end misses the next piece's start (a
closure gap) both ends get round caps, so the road is everything within WIDTH / 2 of the
centreline. Kerbs are a band inside each road edge with stripes alternating along s, so road
plus kerb covers exactly ``|t| < WIDTH / 2``.

Cars are filled rectangles ``car_length`` x ``car_width`` [m] centred on their (x, y), long side
along their yaw.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from numba import njit, prange

from kerb.fileio import atomic_path
from kerb.sim._jit import serial_and_parallel
from kerb.sim._params import ParamLayout
from kerb.sim.track import CURV, CX, CY, H0, LEN, S0, WIDTH, X0, Y0, Track

# --- colours (uint8 RGB) ---------------------------------------------------------------------

OFFROAD_RGB = (48, 118, 48)
"""Grass beyond the road edges."""
ROAD_RGB = (96, 96, 96)
"""Asphalt."""
KERB_RED_RGB = (190, 30, 30)
"""Red kerb stripes."""
KERB_WHITE_RGB = (230, 230, 230)
"""White kerb stripes."""
MARKING_RGB = (250, 250, 250)
"""Dashed centre line."""
START_LINE_RGB = (255, 255, 255)
"""Start/finish line across the road at s = 0."""
CAR_RGB = (40, 90, 235)
"""Other cars in the egocentric and chase views."""
EGO_RGB = (255, 0, 0)
"""The ego car in the egocentric and chase views."""
TRAIL_RGB = (255, 210, 0)
"""Trail polyline in the scene view."""

DEFAULT_CAR_LENGTH_M = 4.5
DEFAULT_CAR_WIDTH_M = 1.8
NOSE_SHADE = 0.55
"""Colour factor of the front quarter of cars in the scene view (shows their heading)."""

# --- view parameters: float64 vector, the numba-side form of a view ------------------------


@dataclass(frozen=True)
class _ViewVector:
    """What the kernels read of a view (packed by :data:`_VIEW` into a float64 vector)."""

    height_px: int
    width_px: int
    ahead_m: float
    """Metres shown ahead of the origin."""
    behind_m: float
    """Metres shown behind the origin."""
    side_m: float
    """Metres shown each side of the origin."""
    kerb_m: float
    """Kerb band width inside each road edge [m]."""
    stripe_m: float
    """Kerb stripe length along s [m]."""
    centre_line: bool
    """Draw the dashed centre line (1.0)."""
    dash_m: float
    """Centre-line dash length (and gap) along s [m]."""
    start_line: bool
    """Draw the start line (1.0)."""


_VIEW = ParamLayout(_ViewVector, derived=("mark_hw", "start_len"))
"""Columns of a view vector: the fields of :class:`_ViewVector`, then the centre-line half
width [m] and the start-line length along s [m], both derived from the pixel size."""
_V_H = _VIEW["height_px"]
_V_W = _VIEW["width_px"]
_V_AHEAD = _VIEW["ahead_m"]
_V_BEHIND = _VIEW["behind_m"]
_V_SIDE = _VIEW["side_m"]
_V_KERB = _VIEW["kerb_m"]
_V_STRIPE = _VIEW["stripe_m"]
_V_CENTRE = _VIEW["centre_line"]
_V_DASH = _VIEW["dash_m"]
_V_START = _VIEW["start_line"]
_V_MARK_HW = _VIEW["mark_hw"]
_V_START_LEN = _VIEW["start_len"]


def _view_params(
    height_px: int,
    width_px: int,
    ahead_m: float,
    behind_m: float,
    side_m: float,
    kerb_m: float,
    stripe_m: float,
    centre_line: bool,
    dash_m: float,
    start_line: bool,
) -> np.ndarray:
    m_row = (ahead_m + behind_m) / height_px
    m_col = 2.0 * side_m / width_px
    view = _ViewVector(
        height_px, width_px, ahead_m, behind_m, side_m, kerb_m, stripe_m, centre_line, dash_m,
        start_line,
    )  # fmt: skip
    p = _VIEW.pack(
        view,
        # One pixel wide across a road that runs up the image; at least 0.2 m wide zoomed in.
        mark_hw=max(0.1, 0.5 * m_col),
        start_len=max(2.0, 2.0 * max(m_row, m_col)),
    )
    p.setflags(write=False)
    return p


@dataclass(frozen=True)
class EgoView:
    """An egocentric view: the car at a fixed pixel, facing up.

    The default, 64 x 64 px over 48 m x 32 m (0.75 m/px along the car, 0.5 m/px across), puts the
    car's centre at row 52.8, column 31.5 (continuous pixel coordinates, pixel centres at
    integers), 40 m of road visible ahead and 8 m behind.
    """

    height_px: int = 64
    width_px: int = 64
    ahead_m: float = 40.0
    """Distance shown ahead of the car's centre [m]."""
    behind_m: float = 8.0
    """Distance shown behind the car's centre [m]."""
    side_m: float = 16.0
    """Distance shown to each side of the car's centre [m]."""
    kerb_m: float = 1.0
    """Width of the kerb band inside each road edge [m]."""
    stripe_m: float = 3.0
    """Length of each red or white kerb stripe along the track [m]."""
    centre_line: bool = True
    """Draw the dashed centre line."""
    dash_m: float = 3.0
    """Centre-line dash length, and gap between dashes, along the track [m]."""
    start_line: bool = False
    """Draw the start/finish line."""

    def __post_init__(self) -> None:
        if self.height_px < 1 or self.width_px < 1:
            raise ValueError(f"view size must be >= 1 px, got {self.height_px}x{self.width_px}")
        if not (self.ahead_m + self.behind_m > 0.0 and self.side_m > 0.0):
            raise ValueError(
                f"view must cover an area: ahead_m + behind_m = {self.ahead_m + self.behind_m}, "
                f"side_m = {self.side_m}"
            )
        if not (self.kerb_m >= 0.0 and self.stripe_m > 0.0 and self.dash_m > 0.0):
            raise ValueError("kerb_m must be >= 0, stripe_m and dash_m > 0")

    @property
    def m_per_row(self) -> float:
        """Metres per pixel along the car (image rows) [m/px]."""
        return (self.ahead_m + self.behind_m) / self.height_px

    @property
    def m_per_col(self) -> float:
        """Metres per pixel across the car (image columns) [m/px]."""
        return 2.0 * self.side_m / self.width_px

    @property
    def ego_pixel(self) -> tuple[float, float]:
        """(row, col) of the car's centre in continuous pixel coordinates (centres at integers)."""
        return self.ahead_m / self.m_per_row - 0.5, self.width_px / 2.0 - 0.5

    @property
    def shape(self) -> tuple[int, int, int]:
        """Image shape (height_px, width_px, 3)."""
        return self.height_px, self.width_px, 3

    @cached_property
    def params(self) -> np.ndarray:
        """The view as the read-only float64 vector the numba kernels take."""
        return _view_params(
            self.height_px,
            self.width_px,
            self.ahead_m,
            self.behind_m,
            self.side_m,
            self.kerb_m,
            self.stripe_m,
            self.centre_line,
            self.dash_m,
            self.start_line,
        )

    def allocate(self, batch: int | None = None) -> np.ndarray:
        """A zeroed uint8 image (H, W, 3), or a batch (batch, H, W, 3), for this view."""
        shape = self.shape if batch is None else (batch, *self.shape)
        return np.zeros(shape, dtype=np.uint8)


CHASE_VIEW = EgoView(height_px=256, width_px=256, ahead_m=80.0, behind_m=40.0, side_m=60.0)
"""Chase camera for GIFs: 256 x 256 px over 120 m x 120 m (0.47 m/px), ego a third up."""


# --- numba kernels ---------------------------------------------------------------------------


@njit(cache=True)
def _frame(view: np.ndarray, ox: float, oy: float, yaw: float) -> tuple[float, ...]:
    """(x00, y00, dx/dcol, dx/drow, dy/dcol, dy/drow, m_per_col, m_per_row): world position of
    pixel (0, 0)'s centre and its change per column and per row."""
    h = view[_V_H]
    w = view[_V_W]
    m_row = (view[_V_AHEAD] + view[_V_BEHIND]) / h
    m_col = 2.0 * view[_V_SIDE] / w
    c = math.cos(yaw)
    s = math.sin(yaw)
    f0 = view[_V_AHEAD] - 0.5 * m_row
    l0 = view[_V_SIDE] - 0.5 * m_col
    x00 = ox + f0 * c - l0 * s
    y00 = oy + f0 * s + l0 * c
    return x00, y00, m_col * s, -m_row * c, -m_col * c, -m_row * s, m_col, m_row


@njit(cache=True)
def _to_pixel(
    view: np.ndarray, ox: float, oy: float, yaw: float, x: float, y: float
) -> tuple[float, float]:
    """Continuous (row, col) of world point (x, y); pixel centres are at integers."""
    m_row = (view[_V_AHEAD] + view[_V_BEHIND]) / view[_V_H]
    m_col = 2.0 * view[_V_SIDE] / view[_V_W]
    dx = x - ox
    dy = y - oy
    c = math.cos(yaw)
    s = math.sin(yaw)
    fwd = dx * c + dy * s
    left = -dx * s + dy * c
    return (view[_V_AHEAD] - fwd) / m_row - 0.5, (view[_V_SIDE] - left) / m_col - 0.5


@njit(cache=True)
def _pixel_box(
    view: np.ndarray, row: float, col: float, radius: float
) -> tuple[int, int, int, int]:
    """(r0, r1, c0, c1), inclusive and clipped: the pixels whose centres may lie within
    ``radius`` metres of continuous pixel (row, col). Empty when r0 > r1 or c0 > c1."""
    h = int(view[_V_H])
    w = int(view[_V_W])
    m_row = (view[_V_AHEAD] + view[_V_BEHIND]) / h
    m_col = 2.0 * view[_V_SIDE] / w
    rr = radius / m_row
    rc = radius / m_col
    r0 = max(0, int(math.ceil(row - rr)))
    r1 = min(h - 1, int(math.floor(row + rr)))
    c0 = max(0, int(math.ceil(col - rc)))
    c1 = min(w - 1, int(math.floor(col + rc)))
    return r0, r1, c0, c1


@njit(cache=True)
def _put(out: np.ndarray, r: int, c: int, rgb: tuple[int, int, int]) -> None:
    out[r, c, 0] = rgb[0]
    out[r, c, 1] = rgb[1]
    out[r, c, 2] = rgb[2]


@njit(cache=True)
def _road_colour(
    view: np.ndarray, s: float, t: float, dist: float, half: float, in_span: bool
) -> tuple[int, int, int]:
    """Colour of a road point at centreline distance ``s`` [m], offset ``t`` [m] and distance
    ``dist`` = |t| (or to a piece end, in a cap) [m] from a centreline of half width ``half``."""
    if view[_V_START] > 0.0 and in_span and 0.0 <= s < view[_V_START_LEN]:
        return START_LINE_RGB
    if dist >= half - view[_V_KERB]:
        if int(math.floor(s / view[_V_STRIPE])) % 2 == 0:
            return KERB_RED_RGB
        return KERB_WHITE_RGB
    if (
        view[_V_CENTRE] > 0.0
        and in_span
        and -view[_V_MARK_HW] <= t < view[_V_MARK_HW]
        and (s % (2.0 * view[_V_DASH])) < view[_V_DASH]
    ):
        return MARKING_RGB
    return ROAD_RGB


_JOIN_TOL_M = 1e-6
"""Piece ends closer than this [m] (and headings within it [rad]) join smoothly."""


@njit(cache=True)
def _joint_open(table: np.ndarray, i: int) -> bool:
    """Whether the end of piece ``i`` misses the start of the next piece (position or heading)."""
    k = table[i, CURV]
    length = table[i, LEN]
    h = table[i, H0] + k * length
    if k == 0.0:
        x = table[i, X0] + length * math.cos(h)
        y = table[i, Y0] + length * math.sin(h)
    else:
        x = table[i, CX] + math.sin(h) / k
        y = table[i, CY] - math.cos(h) / k
    j = (i + 1) % table.shape[0]
    gap = math.hypot(x - table[j, X0], y - table[j, Y0])
    turn = abs((h - table[j, H0] + math.pi) % (2.0 * math.pi) - math.pi)
    return gap > _JOIN_TOL_M or turn > _JOIN_TOL_M


@njit(cache=True)
def _draw_road(
    table: np.ndarray, ox: float, oy: float, yaw: float, view: np.ndarray, out: np.ndarray
) -> None:
    """Rasterise road, kerbs and markings of every piece near the view into ``out``."""
    h = int(view[_V_H])
    w = int(view[_V_W])
    x00, y00, dxc, dxr, dyc, dyr, _, _ = _frame(view, ox, oy, yaw)
    best = np.ones((h, w), dtype=np.float32)  # nearest centreline so far, in half widths
    # Bounding circle of the view, to cull pieces.
    fc = 0.5 * (view[_V_AHEAD] - view[_V_BEHIND])
    vx = ox + fc * math.cos(yaw)
    vy = oy + fc * math.sin(yaw)
    vr = math.hypot(0.5 * (view[_V_AHEAD] + view[_V_BEHIND]), view[_V_SIDE])
    for i in range(table.shape[0]):
        length = table[i, LEN]
        half = 0.5 * table[i, WIDTH]
        # Every road point of the piece (caps included) is within length + 2 half of its start.
        reach = vr + length + 2.0 * half
        if (table[i, X0] - vx) ** 2 + (table[i, Y0] - vy) ** 2 > reach * reach:
            continue
        k = table[i, CURV]
        h0 = table[i, H0]
        ch = math.cos(h0)
        sh = math.sin(h0)
        cx = table[i, CX]
        cy = table[i, CY]
        theta_mid = 0.0
        if k != 0.0:
            h_mid = h0 + 0.5 * k * length
            theta_mid = math.atan2(-math.cos(h_mid) / k, math.sin(h_mid) / k)
        # Round caps only where a piece end does not join the next piece's start smoothly
        # (a closure gap); elsewhere the neighbouring piece's span starts on the same normal.
        cap_start = _joint_open(table, (i - 1) % table.shape[0])
        cap_end = _joint_open(table, i)
        r_in = 1.0 / abs(k) - half if k != 0.0 else 0.0
        r_out = 1.0 / abs(k) + half if k != 0.0 else 0.0
        n_chunks = max(1, int(math.ceil(length / max(2.0 * half, 1e-3))))
        step = length / n_chunks
        for j in range(n_chunks):
            ua = j * step
            ub = ua + step
            um = ua + 0.5 * step
            if k == 0.0:
                mx = table[i, X0] + um * ch
                my = table[i, Y0] + um * sh
            else:
                hm = h0 + k * um
                mx = cx + math.sin(hm) / k
                my = cy - math.cos(hm) / k
            # Arc points u +- du, t from the chunk's middle are within
            # sqrt(t^2 + (1 + |k t|) du^2); a cap reaches half beyond the end.
            spread = math.sqrt(1.0 + half * abs(k)) * 0.5 * step
            radius = math.sqrt(half * half + spread * spread)
            lo = ua
            hi = ub
            if j == 0:
                lo = -1e300 if cap_start else -_JOIN_TOL_M
            if j == n_chunks - 1:
                hi = 1e300 if cap_end else length + _JOIN_TOL_M
            if (j == 0 and cap_start) or (j == n_chunks - 1 and cap_end):
                radius = max(radius, spread + half)
            pr, pc = _to_pixel(view, ox, oy, yaw, mx, my)
            r0, r1, c0, c1 = _pixel_box(view, pr, pc, radius)
            for r in range(r0, r1 + 1):
                for c in range(c0, c1 + 1):
                    x = x00 + c * dxc + r * dxr
                    y = y00 + c * dyc + r * dyr
                    if k == 0.0:
                        dx = x - table[i, X0]
                        dy = y - table[i, Y0]
                        t = -dx * sh + dy * ch
                        if abs(t) >= half:
                            continue
                        u = dx * ch + dy * sh
                    else:
                        qx = x - cx
                        qy = y - cy
                        rho2 = qx * qx + qy * qy
                        if rho2 >= r_out * r_out or (r_in > 0.0 and rho2 <= r_in * r_in):
                            continue
                        rho = math.sqrt(rho2)
                        t = 1.0 / k - math.copysign(rho, k)
                        dth = (math.atan2(qy, qx) - theta_mid + math.pi) % (2.0 * math.pi)
                        u = 0.5 * length + (dth - math.pi) / k
                    if u < lo or u > hi:
                        continue
                    in_span = True
                    if u < -_JOIN_TOL_M:
                        dist = math.sqrt(u * u + t * t)
                        s = table[i, S0]
                        in_span = False
                    elif u > length + _JOIN_TOL_M:
                        dist = math.sqrt((u - length) ** 2 + t * t)
                        s = table[i, S0] + length
                        in_span = False
                    else:
                        dist = abs(t)
                        s = table[i, S0] + min(max(u, 0.0), length)
                    q = dist / half
                    if q < best[r, c]:
                        best[r, c] = q
                        _put(out, r, c, _road_colour(view, s, t, dist, half, in_span))


@njit(cache=True)
def _draw_car(
    view: np.ndarray,
    ox: float,
    oy: float,
    yaw: float,
    out: np.ndarray,
    x: float,
    y: float,
    car_yaw: float,
    length: float,
    width: float,
    r_: int,
    g_: int,
    b_: int,
    nose: bool,
) -> None:
    """Fill the rectangle of a car centred at (x, y) [m] heading ``car_yaw`` [rad]; with ``nose``
    its front quarter is shaded darker."""
    pr, pc = _to_pixel(view, ox, oy, yaw, x, y)
    r0, r1, c0, c1 = _pixel_box(view, pr, pc, 0.5 * math.hypot(length, width))
    if r0 > r1 or c0 > c1:
        return
    x00, y00, dxc, dxr, dyc, dyr, _, _ = _frame(view, ox, oy, yaw)
    ca = math.cos(car_yaw)
    sa = math.sin(car_yaw)
    hl = 0.5 * length
    hw = 0.5 * width
    for r in range(r0, r1 + 1):
        for c in range(c0, c1 + 1):
            dx = x00 + c * dxc + r * dxr - x
            dy = y00 + c * dyc + r * dyr - y
            lx = dx * ca + dy * sa
            ly = -dx * sa + dy * ca
            if abs(lx) <= hl and abs(ly) <= hw:
                if nose and lx > 0.5 * hl:
                    out[r, c, 0] = int(r_ * NOSE_SHADE)
                    out[r, c, 1] = int(g_ * NOSE_SHADE)
                    out[r, c, 2] = int(b_ * NOSE_SHADE)
                else:
                    out[r, c, 0] = r_
                    out[r, c, 1] = g_
                    out[r, c, 2] = b_


@njit(cache=True)
def _check_image(view: np.ndarray, out: np.ndarray) -> None:
    if out.shape[0] != int(view[_V_H]) or out.shape[1] != int(view[_V_W]) or out.shape[2] != 3:
        raise ValueError("output image shape does not match the view (H, W, 3)")


@njit(cache=True)
def _fill(out: np.ndarray, rgb: tuple[int, int, int]) -> None:
    for r in range(out.shape[0]):
        for c in range(out.shape[1]):
            _put(out, r, c, rgb)


@njit(cache=True)
def _render_view(
    table: np.ndarray,
    ox: float,
    oy: float,
    yaw: float,
    xs: np.ndarray,
    ys: np.ndarray,
    yaws: np.ndarray,
    lo: int,
    hi: int,
    skip: int,
    car_length: float,
    car_width: float,
    view: np.ndarray,
    out: np.ndarray,
) -> None:
    """Egocentric image at (ox, oy, yaw): track, cars lo..hi-1 except ``skip``, the ego."""
    _fill(out, OFFROAD_RGB)
    _draw_road(table, ox, oy, yaw, view, out)
    for j in range(lo, hi):
        if j != skip:
            _draw_car(
                view, ox, oy, yaw, out, xs[j], ys[j], yaws[j], car_length, car_width,
                CAR_RGB[0], CAR_RGB[1], CAR_RGB[2], False,
            )  # fmt: skip
    _draw_car(
        view, ox, oy, yaw, out, ox, oy, yaw, car_length, car_width,
        EGO_RGB[0], EGO_RGB[1], EGO_RGB[2], False,
    )  # fmt: skip


@njit(cache=True)
def _render_ego_kernel(
    table: np.ndarray,
    ego_x: float,
    ego_y: float,
    ego_yaw: float,
    cars_x: np.ndarray,
    cars_y: np.ndarray,
    cars_yaw: np.ndarray,
    view: np.ndarray,
    car_length: float,
    car_width: float,
    out: np.ndarray,
) -> None:
    _check_image(view, out)
    _render_view(
        table, ego_x, ego_y, ego_yaw, cars_x, cars_y, cars_yaw, 0, cars_x.shape[0], -1,
        car_length, car_width, view, out,
    )  # fmt: skip


@njit(cache=True)
def _group_of(group_start: np.ndarray, car: int) -> int:
    """Index g with group_start[g] <= car < group_start[g + 1]."""
    lo = 0
    hi = group_start.shape[0] - 2
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if group_start[mid] <= car:
            lo = mid
        else:
            hi = mid - 1
    return lo


@njit(cache=True)
def _check_batch(
    group_start: np.ndarray, ego_index: np.ndarray, n_cars: int, view: np.ndarray, out: np.ndarray
) -> None:
    if out.ndim != 4 or out.shape[0] != ego_index.shape[0]:
        raise ValueError("out must be (B, H, W, 3) with B = len(ego_index)")
    if out.shape[1] != int(view[_V_H]) or out.shape[2] != int(view[_V_W]) or out.shape[3] != 3:
        raise ValueError("output image shape does not match the view (H, W, 3)")
    if group_start.shape[0] < 2 or group_start[0] != 0 or group_start[-1] != n_cars:
        raise ValueError("group_start must run from 0 to the number of cars")
    for b in range(ego_index.shape[0]):
        if not 0 <= ego_index[b] < n_cars:
            raise ValueError("ego_index out of range")


def _render_batch_impl(
    table: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    group_start: np.ndarray,
    ego_index: np.ndarray,
    view: np.ndarray,
    car_length: float,
    car_width: float,
    out: np.ndarray,
) -> None:
    """Images (B, H, W, 3) of cars ``ego_index`` (B,), each with the other cars of its group."""
    _check_batch(group_start, ego_index, x.shape[0], view, out)
    for b in prange(ego_index.shape[0]):
        e = ego_index[b]
        g = _group_of(group_start, e)
        _render_view(
            table, x[e], y[e], yaw[e], x, y, yaw, group_start[g], group_start[g + 1], e,
            car_length, car_width, view, out[b],
        )  # fmt: skip


_render_batch_serial, _render_batch_parallel = serial_and_parallel(_render_batch_impl)


@njit(cache=True)
def _draw_polyline(
    view: np.ndarray,
    ox: float,
    oy: float,
    yaw: float,
    pts: np.ndarray,
    out: np.ndarray,
    thick: int,
) -> None:
    """Polyline through world points ``pts`` (M, 2) [m], ``thick`` px wide, in TRAIL_RGB."""
    h = out.shape[0]
    w = out.shape[1]
    for j in range(pts.shape[0] - 1):
        r_a, c_a = _to_pixel(view, ox, oy, yaw, pts[j, 0], pts[j, 1])
        r_b, c_b = _to_pixel(view, ox, oy, yaw, pts[j + 1, 0], pts[j + 1, 1])
        if not (math.isfinite(r_a) and math.isfinite(c_a) and math.isfinite(r_b)):
            continue
        if not math.isfinite(c_b):
            continue
        n = int(max(abs(r_b - r_a), abs(c_b - c_a))) + 1
        if n > 4 * (h + w):  # a jump far across (or out of) the image: skip the segment
            continue
        for m in range(n + 1):
            f = m / n
            r = int(math.floor(r_a + f * (r_b - r_a) + 0.5)) - thick // 2
            c = int(math.floor(c_a + f * (c_b - c_a) + 0.5)) - thick // 2
            for dr in range(thick):
                for dc in range(thick):
                    if 0 <= r + dr < h and 0 <= c + dc < w:
                        _put(out, r + dr, c + dc, TRAIL_RGB)


@njit(cache=True)
def _downsample(src: np.ndarray, factor: int, out: np.ndarray) -> None:
    """Box-filter ``src`` (H * factor, W * factor, 3) uint8 into ``out`` (H, W, 3)."""
    norm = factor * factor
    for r in range(out.shape[0]):
        for c in range(out.shape[1]):
            for ch in range(3):
                acc = 0
                for i in range(factor):
                    for j in range(factor):
                        acc += src[r * factor + i, c * factor + j, ch]
                out[r, c, ch] = (acc + norm // 2) // norm


# --- public API --------------------------------------------------------------------------------


def render_ego(
    table: np.ndarray,
    piece_hint: int,
    ego_x: float,
    ego_y: float,
    ego_yaw: float,
    cars_x: np.ndarray,
    cars_y: np.ndarray,
    cars_yaw: np.ndarray,
    view: EgoView,
    car_length: float,
    car_width: float,
    out: np.ndarray,
) -> np.ndarray:
    """Fill ``out`` (view.height_px, view.width_px, 3) uint8 with the egocentric image of the car
    at (ego_x, ego_y) [m] heading ``ego_yaw`` [rad]; returns ``out``.

    ``cars_*`` (N,) float64 are the other cars (world x, y [m], yaw [rad]) drawn in CAR_RGB; the ego
    is drawn last in EGO_RGB at :attr:`EgoView.ego_pixel`, facing up. ``table`` is
    :attr:`Track.table`. ``piece_hint`` (the ego's piece in the simulator) is accepted for the
    simulator's calling convention; the image does not depend on it.
    """
    del piece_hint
    _render_ego_kernel(
        table, float(ego_x), float(ego_y), float(ego_yaw),
        np.asarray(cars_x, dtype=np.float64), np.asarray(cars_y, dtype=np.float64),
        np.asarray(cars_yaw, dtype=np.float64), view.params, float(car_length),
        float(car_width), out,
    )  # fmt: skip
    return out


def render_ego_batch(
    table: np.ndarray,
    pieces: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    group_start: np.ndarray,
    ego_index: np.ndarray,
    view: EgoView,
    car_length: float,
    car_width: float,
    out: np.ndarray,
    parallel: bool = True,
) -> np.ndarray:
    """Fill ``out`` (B, H, W, 3) uint8 with the egocentric image of each car ``ego_index[b]``;
    returns ``out``.

    ``x``, ``y``, ``yaw`` (N,) float64 are every car's pose [m, m, rad]; ``group_start``
    (G + 1,) int64 delimits groups (group g = cars group_start[g] .. group_start[g + 1] - 1); each
    ego sees the other cars of its own group only. ``ego_index`` (B,) int64. ``parallel`` picks
    the numba-parallel compilation (threads over egos) or the serial one; both give identical
    images. ``pieces`` (the cars' pieces in the simulator) is accepted for the simulator's
    calling convention; the images do not depend on it.
    """
    del pieces
    kernel = _render_batch_parallel if parallel else _render_batch_serial
    kernel(
        table, np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64),
        np.asarray(yaw, dtype=np.float64), np.asarray(group_start, dtype=np.int64),
        np.asarray(ego_index, dtype=np.int64), view.params, float(car_length),
        float(car_width), out,
    )  # fmt: skip
    return out


def render_chase(
    table: np.ndarray,
    pieces: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    group_start: np.ndarray,
    ego_index: int,
    car_length: float = DEFAULT_CAR_LENGTH_M,
    car_width: float = DEFAULT_CAR_WIDTH_M,
    view: EgoView = CHASE_VIEW,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Chase-camera frame (H, W, 3) uint8 of car ``ego_index`` and the cars of its group: the
    egocentric renderer with a wide view (default :data:`CHASE_VIEW`, 120 m x 120 m at 256 px).
    Arguments as :func:`render_ego_batch`; returns ``out`` (allocated when ``None``)."""
    if out is None:
        out = view.allocate()
    render_ego_batch(
        table, pieces, x, y, yaw, group_start, np.array([ego_index], dtype=np.int64), view,
        car_length, car_width, out[None], parallel=False,
    )  # fmt: skip
    return out


class SceneRenderer:
    """Top-down view of a whole track, north (+y) up, equal metres per pixel on both axes.

    The background (road, kerbs, start line; box-filtered from ``supersample`` x the resolution)
    is computed once; :meth:`draw` copies it and adds cars and an optional trail.
    """

    def __init__(
        self,
        track: Track,
        width_px: int = 512,
        height_px: int = 512,
        margin_m: float = 20.0,
        supersample: int = 2,
    ) -> None:
        if width_px < 1 or height_px < 1 or supersample < 1:
            raise ValueError("width_px, height_px and supersample must be >= 1")
        self.track = track
        self.width_px = int(width_px)
        self.height_px = int(height_px)
        xmin, ymin, xmax, ymax = track.bounds(margin_m)
        self.m_per_px = max((xmax - xmin) / self.width_px, (ymax - ymin) / self.height_px)
        """Metres per pixel on both axes [m/px]."""
        self.centre = (0.5 * (xmin + xmax), 0.5 * (ymin + ymax))
        """World point [m] at the image centre."""
        self._view = self._params(self.height_px, self.width_px)
        ss = int(supersample)
        big = np.empty((self.height_px * ss, self.width_px * ss, 3), dtype=np.uint8)
        _fill(big, OFFROAD_RGB)
        _draw_road(
            track.table, *self.centre, 0.5 * math.pi, self._params(big.shape[0], big.shape[1]), big
        )
        background = np.empty((self.height_px, self.width_px, 3), dtype=np.uint8)
        _downsample(big, ss, background)
        background.setflags(write=False)
        self.background = background
        """The static image (H, W, 3) uint8, read-only."""

    def _params(self, h: int, w: int) -> np.ndarray:
        half_h = 0.5 * self.m_per_px * self.height_px
        half_w = 0.5 * self.m_per_px * self.width_px
        return _view_params(h, w, half_h, half_h, half_w, 1.0, 3.0, False, 3.0, True)

    def world_to_pixel(
        self, x: np.ndarray | float, y: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Continuous (row, col) of world points [m]; pixel centres are at integers."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        col = (x - self.centre[0]) / self.m_per_px + 0.5 * self.width_px - 0.5
        row = (self.centre[1] - y) / self.m_per_px + 0.5 * self.height_px - 0.5
        return row, col

    def draw(
        self,
        cars_x: np.ndarray,
        cars_y: np.ndarray,
        cars_yaw: np.ndarray,
        colors: np.ndarray | None = None,
        trail: np.ndarray | None = None,
        car_length: float = DEFAULT_CAR_LENGTH_M,
        car_width: float = DEFAULT_CAR_WIDTH_M,
        min_car_px: float = 3.0,
    ) -> np.ndarray:
        """A new frame (H, W, 3) uint8: the background, the ``trail`` polyline (M, 2) [m] if given,
        and cars (N,) at x, y [m], yaw [rad] as rectangles with a darker front quarter, coloured by
        ``colors`` (N, 3) uint8 (default: the first EGO_RGB, the rest CAR_RGB) and drawn in order
        (later on top). Cars are enlarged to at least ``min_car_px`` pixels across so they stay
        visible on large tracks."""
        xs = np.atleast_1d(np.asarray(cars_x, dtype=np.float64))
        ys = np.atleast_1d(np.asarray(cars_y, dtype=np.float64))
        yaws = np.atleast_1d(np.asarray(cars_yaw, dtype=np.float64))
        if not xs.shape == ys.shape == yaws.shape:
            raise ValueError("cars_x, cars_y and cars_yaw must have the same shape")
        if colors is None:
            colors = np.tile(np.array(CAR_RGB, dtype=np.uint8), (xs.shape[0], 1))
            if xs.shape[0]:
                colors[0] = EGO_RGB
        colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        if colors.shape[0] != xs.shape[0]:
            raise ValueError(f"colors must be ({xs.shape[0]}, 3), got {colors.shape}")
        frame = self.background.copy()
        ox, oy = self.centre
        if trail is not None:
            pts = np.ascontiguousarray(trail, dtype=np.float64).reshape(-1, 2)
            _draw_polyline(self._view, ox, oy, 0.5 * math.pi, pts, frame, 2)
        scale = max(1.0, min_car_px * self.m_per_px / car_width)
        for j in range(xs.shape[0]):
            rgb = colors[j]
            _draw_car(
                self._view, ox, oy, 0.5 * math.pi, frame, xs[j], ys[j], yaws[j],
                car_length * scale, car_width * scale, int(rgb[0]), int(rgb[1]), int(rgb[2]),
                True,
            )  # fmt: skip
        return frame


def write_gif(
    frames: Sequence[np.ndarray] | np.ndarray,
    path: str | Path,
    fps: float = 25.0,
    max_frames: int = 500,
    max_side_px: int = 512,
    max_bytes: int = 10_000_000,
) -> Path:
    """Write ``frames`` ((H, W, 3) uint8 each) as a looping GIF at ``path``, atomically (a
    temporary file in the same folder, then ``os.replace``); returns the path.

    More than ``max_frames`` frames are subsampled (every k-th, with the frame rate divided by k,
    so the duration stays), frames larger than ``max_side_px`` are scaled down, and while the file
    comes out above ``max_bytes`` it is rewritten with every other frame. GIF stores frame
    delays in 1/100 s; identical consecutive frames are merged by the encoder.
    """
    import imageio.v3 as iio
    from PIL import Image

    if len(frames) == 0:
        raise ValueError("write_gif needs at least one frame")
    if fps <= 0.0 or max_frames < 1:
        raise ValueError("fps and max_frames must be > 0")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stride = max(1, math.ceil(len(frames) / max_frames))
    first = np.asarray(frames[0])
    h, w = first.shape[:2]
    scale = min(1.0, max_side_px / max(h, w))
    size = (max(1, round(w * scale)), max(1, round(h * scale)))

    def prepared(k: int) -> np.ndarray:
        out = []
        for i in range(0, len(frames), k):
            img = np.asarray(frames[i], dtype=np.uint8)[..., :3]
            if scale < 1.0:
                img = np.asarray(Image.fromarray(img).resize(size, Image.Resampling.BOX))
            out.append(img)
        return np.stack(out)

    with atomic_path(path) as tmp:
        while True:
            batch = prepared(stride)
            iio.imwrite(tmp, batch, extension=".gif", duration=1000.0 * stride / fps, loop=0)
            if os.path.getsize(tmp) <= max_bytes or batch.shape[0] <= 1:
                break
            stride *= 2
    return path
