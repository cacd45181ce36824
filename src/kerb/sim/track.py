"""Tracks in the TORCS segment model: straights and arcs, curvilinear coordinates.

A track is an ordered list of :class:`Segment` (straights, left and right arcs, arcs whose radius
changes linearly from ``radius`` to ``end_radius``), laid out from the start line heading +x.
Laying it out produces :attr:`Track.table`, one row per *piece* (a straight, or an arc of constant
curvature; a spiral becomes several constant-radius pieces with the same total length), which the
numba kernels of the simulator read. Coordinates along the track are ``s`` (metres along the
centreline from the start line) and ``t`` (metres to the left of the centreline).

This module is pure data and geometry: it reads no file and knows no named layout. The loaders
live beside it and import it, never the other way round: :mod:`kerb.sim.torcs_xml` (TORCS track
XML), :mod:`kerb.sim.layouts` (the built-in layouts, the procedural generator and
:func:`~kerb.sim.layouts.resolve_track`, which resolves a name or a path). The classmethods
:meth:`Track.from_torcs_xml`, :meth:`Track.procedural` and :meth:`Track.load` are one-line
delegations to those functions, which :mod:`kerb.sim` installs here (:func:`install_loaders`)
when the package is imported.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from kerb.errors import KerbError

# Columns of Track.table (float64, one row per piece).
S0 = 0  # centreline distance from the start line at the piece's start [m]
LEN = 1  # centreline length of the piece [m]
X0 = 2  # centreline start, world x [m]
Y0 = 3  # centreline start, world y [m]
H0 = 4  # centreline heading at the start [rad], counter-clockwise from +x
CURV = 5  # signed curvature [1/m]: + left (counter-clockwise), 0 straight
WIDTH = 6  # road width [m]
CX = 7  # arc centre, world x [m] (0 for a straight)
CY = 8  # arc centre, world y [m] (0 for a straight)
SEG = 9  # index of the Segment this piece belongs to
GRADE = 10  # road grade along the piece, rise per metre of centreline [-] (+ uphill)
N_COLS = 11

SPIRAL_STEP_RAD = math.radians(5.0)
"""A spiral (radius != end radius) is cut into constant-radius pieces of at most this arc."""


class TrackError(KerbError, ValueError):
    """A track cannot be built or read; the message names the problem."""


@dataclass(frozen=True)
class Segment:
    """One TORCS segment: ``kind`` is ``"str"``, ``"lft"`` or ``"rgt"``."""

    kind: str
    length: float = 0.0
    """Straight length [m] (straights only)."""
    radius: float = 0.0
    """Arc start radius [m] (arcs only)."""
    arc: float = 0.0
    """Arc angle [rad], positive (arcs only)."""
    end_radius: float | None = None
    """Arc end radius [m]; ``None`` means equal to ``radius``."""
    width: float | None = None
    """Road width [m]; ``None`` means the track's default width."""
    name: str = ""
    grade: float = 0.0
    """Mean road grade: height gained per metre of centreline [-] (0.1 is TORCS's 10 %)."""

    def __post_init__(self) -> None:
        label = self.name or self.kind
        if self.kind not in ("str", "lft", "rgt"):
            raise TrackError(f"segment {label!r}: unknown type {self.kind!r} (str, lft or rgt)")
        if self.kind == "str":
            if not (math.isfinite(self.length) and self.length > 0.0):
                raise TrackError(
                    f"segment {label!r}: straight length must be > 0, got {self.length}"
                )
        else:
            end = self.radius if self.end_radius is None else self.end_radius
            if not (
                math.isfinite(self.radius) and self.radius > 0.0 and math.isfinite(end) and end > 0
            ):
                raise TrackError(
                    f"segment {label!r}: arc radius must be > 0, got {self.radius}, {end}"
                )
            if not (math.isfinite(self.arc) and 0.0 < self.arc < 2.0 * math.pi + 1e-9):
                raise TrackError(f"segment {label!r}: arc must be in (0, 2 pi] rad, got {self.arc}")
        if self.width is not None and not (math.isfinite(self.width) and self.width > 0.0):
            raise TrackError(f"segment {label!r}: width must be > 0, got {self.width}")
        if not (math.isfinite(self.grade) and abs(self.grade) < 1.0):
            raise TrackError(
                f"segment {label!r}: grade must be a rise per metre in (-1, 1), got {self.grade}"
            )

    @property
    def centre_length(self) -> float:
        """Centreline length [m]; for arcs arc * (radius + end radius) / 2, the nominal length
        TORCS_TRACKS.md states. (TORCS itself draws a spiral as equal-length constant-radius
        steps; :mod:`kerb.sim.torcs_xml` reproduces that exactly when reading TORCS files.)"""
        if self.kind == "str":
            return self.length
        end = self.radius if self.end_radius is None else self.end_radius
        return self.arc * (self.radius + end) / 2.0

    @property
    def turn(self) -> float:
        """Signed heading change [rad], + left."""
        if self.kind == "str":
            return 0.0
        return self.arc if self.kind == "lft" else -self.arc


def _pieces(segment: Segment) -> list[tuple[float, float]]:
    """(length [m], signed curvature [1/m]) of the constant-curvature pieces of a segment."""
    if segment.kind == "str":
        return [(segment.length, 0.0)]
    sign = 1.0 if segment.kind == "lft" else -1.0
    r0 = segment.radius
    r1 = r0 if segment.end_radius is None else segment.end_radius
    n = 1 if abs(r1 - r0) < 1e-9 else max(1, math.ceil(segment.arc / SPIRAL_STEP_RAD))
    dtheta = segment.arc / n
    out = []
    for i in range(n):
        r = r0 + (r1 - r0) * (i + 0.5) / n
        out.append((dtheta * r, sign / r))
    return out


def _layout(segments: tuple[Segment, ...], width: float) -> np.ndarray:
    rows: list[list[float]] = []
    x = y = h = s = 0.0
    for si, seg in enumerate(segments):
        w = width if seg.width is None else seg.width
        for length, k in _pieces(seg):
            if k == 0.0:
                cx = cy = 0.0
                x1, y1, h1 = x + length * math.cos(h), y + length * math.sin(h), h
            else:
                cx, cy = x - math.sin(h) / k, y + math.cos(h) / k
                h1 = h + k * length
                x1, y1 = cx + math.sin(h1) / k, cy - math.cos(h1) / k
            rows.append([s, length, x, y, h, k, w, cx, cy, float(si), seg.grade])
            x, y, h, s = x1, y1, h1, s + length
    return np.asarray(rows, dtype=np.float64).reshape(-1, N_COLS)


# --- numba kernels over Track.table ------------------------------------------------------


@njit(cache=True)
def wrap_angle(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def piece_local(table: np.ndarray, i: int, x: float, y: float) -> tuple[float, float]:
    """(u, t): distance along piece ``i`` from its start [m] and lateral offset, + left [m]."""
    k = table[i, CURV]
    if k == 0.0:
        dx = x - table[i, X0]
        dy = y - table[i, Y0]
        c = math.cos(table[i, H0])
        sn = math.sin(table[i, H0])
        return dx * c + dy * sn, -dx * sn + dy * c
    vx = x - table[i, CX]
    vy = y - table[i, CY]
    rho = math.sqrt(vx * vx + vy * vy)
    # Radial direction at the piece's middle; angles measured from it keep arcs up to 2 pi sane.
    h_mid = table[i, H0] + 0.5 * k * table[i, LEN]
    theta_mid = math.atan2(-math.cos(h_mid) / k, math.sin(h_mid) / k)
    dtheta = wrap_angle(math.atan2(vy, vx) - theta_mid)
    u = 0.5 * table[i, LEN] + dtheta / k
    t = 1.0 / k - math.copysign(rho, k)
    return u, t


@njit(cache=True)
def locate(table: np.ndarray, x: float, y: float, hint: int) -> tuple[int, float, float]:
    """(piece, s [m], t [m]) of world point (x, y), walking from piece ``hint``.

    The walk moves to the next or previous piece while the point lies beyond the current one;
    cars move far less than a piece per step, so this is a couple of iterations. Where pieces do
    not meet exactly (a closure gap) the walk stops at the piece it would bounce back from.
    """
    n = table.shape[0]
    i = hint % n
    direction = 0
    for _ in range(n + 2):
        u, t = piece_local(table, i, x, y)
        if u < 0.0 and direction <= 0:
            i = (i - 1) % n
            direction = -1
        elif u > table[i, LEN] and direction >= 0:
            i = (i + 1) % n
            direction = 1
        else:
            u = min(max(u, 0.0), table[i, LEN])
            return i, table[i, S0] + u, t
    u, t = piece_local(table, i, x, y)
    return i, table[i, S0] + min(max(u, 0.0), table[i, LEN]), t


@njit(cache=True)
def locate_global(table: np.ndarray, x: float, y: float) -> tuple[int, float, float]:
    """(piece, s, t) of (x, y) searching every piece: the piece that contains the point with the
    smallest |t|. For resets; use :func:`locate` with a hint in the step loop."""
    best = -1
    best_t = 1e300
    best_u = 0.0
    for i in range(table.shape[0]):
        u, t = piece_local(table, i, x, y)
        if -1e-9 <= u <= table[i, LEN] + 1e-9 and abs(t) < abs(best_t):
            best, best_t, best_u = i, t, u
    if best < 0:
        # Outside every piece's span (e.g. far off track near a kink): the nearest piece ends.
        best_d = 1e300
        for i in range(table.shape[0]):
            u, t = piece_local(table, i, x, y)
            uc = min(max(u, 0.0), table[i, LEN])
            d = (u - uc) ** 2 + t * t
            if d < best_d:
                best, best_d, best_t, best_u = i, d, t, uc
    return best, table[best, S0] + min(max(best_u, 0.0), table[best, LEN]), best_t


@njit(cache=True)
def find_piece(table: np.ndarray, s: float) -> int:
    """Index of the piece holding centreline distance ``s`` (taken modulo the track length)."""
    n = table.shape[0]
    length = table[n - 1, S0] + table[n - 1, LEN]
    s = s % length
    lo, hi = 0, n - 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if table[mid, S0] <= s:
            lo = mid
        else:
            hi = mid - 1
    return lo


@njit(cache=True)
def pose_at(table: np.ndarray, s: float, t: float) -> tuple[float, float, float]:
    """World (x [m], y [m], track heading [rad]) at centreline distance ``s`` and offset ``t``."""
    i = find_piece(table, s)
    n = table.shape[0]
    length = table[n - 1, S0] + table[n - 1, LEN]
    u = (s % length) - table[i, S0]
    k = table[i, CURV]
    h0 = table[i, H0]
    if k == 0.0:
        x = table[i, X0] + u * math.cos(h0)
        y = table[i, Y0] + u * math.sin(h0)
        h = h0
    else:
        h = h0 + k * u
        x = table[i, CX] + math.sin(h) / k
        y = table[i, CY] - math.cos(h) / k
    return x - t * math.sin(h), y + t * math.cos(h), h


@njit(cache=True)
def heading_at(table: np.ndarray, i: int, s: float) -> float:
    """Track tangent heading [rad] at ``s`` inside piece ``i``."""
    return table[i, H0] + table[i, CURV] * (s - table[i, S0])


@njit(cache=True)
def _locate_many(table, xs, ys, hints, piece, s, t):  # noqa: ANN001, ANN202
    for j in range(xs.shape[0]):
        if hints[j] < 0:
            piece[j], s[j], t[j] = locate_global(table, xs[j], ys[j])
        else:
            piece[j], s[j], t[j] = locate(table, xs[j], ys[j], hints[j])


@njit(cache=True)
def _pose_many(table, s, t, x, y, h):  # noqa: ANN001, ANN202
    for j in range(s.shape[0]):
        x[j], y[j], h[j] = pose_at(table, s[j], t[j])


def oval(straight_m: float, radius_m: float, width_m: float, name: str = "oval") -> Track:
    """Two straights of ``straight_m`` joined by left half circles of ``radius_m``: the start
    line at the origin heading +x, the first bend centred at (straight_m, radius_m)."""
    half = [Segment("str", straight_m), Segment("lft", radius=radius_m, arc=math.pi)]
    return Track(name, half * 2, width=width_m)


# --- the Track object ----------------------------------------------------------------------


class Track:
    """A closed circuit laid out from TORCS-style segments.

    ``length`` is the centreline length [m]; ``width`` the default road width [m];
    ``closure_gap`` the distance [m] between the end of the last segment and the start line.
    """

    def __init__(
        self,
        name: str,
        segments: list[Segment] | tuple[Segment, ...],
        width: float = 15.0,
        *,
        category: str = "road",
        source: str = "",
    ) -> None:
        if not segments:
            raise TrackError(f"track {name!r} has no segments")
        if not (math.isfinite(width) and width > 0.0):
            raise TrackError(f"track {name!r}: width must be > 0, got {width}")
        self.name = name
        self.segments = tuple(segments)
        self.width = float(width)
        self.category = category
        self.source = source
        self.table = _layout(self.segments, self.width)
        self.table.setflags(write=False)
        last = self.table[-1]
        self.length = float(last[S0] + last[LEN])
        x_end, y_end, _ = self._end_pose()
        self.closure_gap = math.hypot(x_end, y_end)
        self.total_turn = float(sum(seg.turn for seg in self.segments))

    def _end_pose(self) -> tuple[float, float, float]:
        row = self.table[-1]
        k, length, h = row[CURV], row[LEN], row[H0]
        if k == 0.0:
            return row[X0] + length * math.cos(h), row[Y0] + length * math.sin(h), h
        h1 = h + k * length
        return row[CX] + math.sin(h1) / k, row[CY] - math.cos(h1) / k, h1

    def __repr__(self) -> str:
        return (
            f"Track({self.name!r}, {len(self.segments)} segments, length={self.length:.1f} m, "
            f"width={self.width:.1f} m)"
        )

    # --- construction -------------------------------------------------------------------

    @classmethod
    def from_torcs_xml(cls, path: str | Path) -> Track:
        """Read a TORCS track XML file (e.g. ``.../tracks/road/g-track-1/g-track-1.xml``).

        Delegates to :func:`kerb.sim.torcs_xml.read_torcs_track`."""
        return _installed_loaders().from_torcs_xml(path)

    @classmethod
    def procedural(cls, seed: int, **kwargs: float) -> Track:
        """A closed, non-self-intersecting circuit drawn from ``seed``.

        Delegates to :func:`kerb.sim.layouts.procedural_track` (``kwargs`` are its options)."""
        return _installed_loaders().procedural(seed, **kwargs)

    @classmethod
    def load(cls, spec: str | Path, seed: int | None = None) -> Track:
        """A built-in layout name, ``"random"`` (procedural from ``seed``), a TORCS track name
        found in an installed torcs-data, or a path to a TORCS track XML file.

        Delegates to :func:`kerb.sim.layouts.resolve_track` (cached: treat it as read-only)."""
        return _installed_loaders().load(spec, seed)

    # --- queries (vectorised over numpy arrays) -----------------------------------------

    def pose(self, s: np.ndarray | float, t: np.ndarray | float = 0.0) -> tuple[np.ndarray, ...]:
        """World (x, y, heading) at centreline distances ``s`` [m] and offsets ``t`` [m]."""
        s_arr, t_arr = np.broadcast_arrays(
            np.asarray(s, dtype=np.float64), np.asarray(t, dtype=np.float64)
        )
        shape = s_arr.shape
        s_flat = np.ascontiguousarray(s_arr).ravel()
        t_flat = np.ascontiguousarray(t_arr).ravel()
        x, y, h = (np.empty_like(s_flat) for _ in range(3))
        _pose_many(self.table, s_flat, t_flat, x, y, h)
        return x.reshape(shape), y.reshape(shape), h.reshape(shape)

    def to_track(
        self, x: np.ndarray | float, y: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Curvilinear (s [m], t [m, + left]) of world points, by a search over all pieces."""
        x_arr, y_arr = np.broadcast_arrays(
            np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        )
        shape = x_arr.shape
        xf = np.ascontiguousarray(x_arr).ravel()
        yf = np.ascontiguousarray(y_arr).ravel()
        piece = np.empty(xf.shape, dtype=np.int64)
        s, t = np.empty_like(xf), np.empty_like(xf)
        _locate_many(self.table, xf, yf, np.full(xf.shape, -1, dtype=np.int64), piece, s, t)
        return s.reshape(shape), t.reshape(shape)

    def piece_at(self, s: np.ndarray | float) -> np.ndarray:
        """Piece indices (rows of :attr:`table`) holding centreline distances ``s``."""
        s_arr = np.asarray(s, dtype=np.float64) % self.length
        starts = self.table[:, S0]
        return np.clip(np.searchsorted(starts, s_arr, side="right") - 1, 0, len(starts) - 1)

    def heading(self, s: np.ndarray | float) -> np.ndarray:
        """Track tangent heading [rad] at ``s``."""
        return self.pose(s)[2]

    def tangent(self, s: np.ndarray | float) -> np.ndarray:
        """Unit tangent vectors (..., 2) at ``s``."""
        h = self.heading(s)
        return np.stack([np.cos(h), np.sin(h)], axis=-1)

    def curvature(self, s: np.ndarray | float) -> np.ndarray:
        """Signed curvature [1/m] at ``s`` (+ left)."""
        return self.table[self.piece_at(s), CURV]

    def width_at(self, s: np.ndarray | float) -> np.ndarray:
        """Road width [m] at ``s``."""
        return self.table[self.piece_at(s), WIDTH]

    def centreline(self, step: float = 2.0) -> np.ndarray:
        """Points (M, 2) along the centreline every ``step`` metres, closed (not repeated)."""
        n = max(8, int(math.ceil(self.length / step)))
        s = np.linspace(0.0, self.length, n, endpoint=False)
        x, y, _ = self.pose(s)
        return np.stack([x, y], axis=1)

    def edges(self, step: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
        """Left and right road edges (M, 2) every ``step`` metres."""
        n = max(8, int(math.ceil(self.length / step)))
        s = np.linspace(0.0, self.length, n, endpoint=False)
        half = self.width_at(s) / 2.0
        xl, yl, _ = self.pose(s, half)
        xr, yr, _ = self.pose(s, -half)
        return np.stack([xl, yl], axis=1), np.stack([xr, yr], axis=1)

    def bounds(self, margin: float = 0.0) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) [m] of the road, enlarged by ``margin``."""
        left, right = self.edges(step=4.0)
        pts = np.concatenate([left, right])
        lo = pts.min(axis=0) - margin
        hi = pts.max(axis=0) + margin
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


# --- loaders (implemented by the modules that import this one) -----------------------------


@dataclass(frozen=True)
class TrackLoaders:
    """The functions behind :class:`Track`'s loading classmethods."""

    from_torcs_xml: Callable[[str | Path], Track]
    """Reads a TORCS track XML file: :func:`kerb.sim.torcs_xml.read_torcs_track`."""
    procedural: Callable[..., Track]
    """Draws a circuit from a seed: :func:`kerb.sim.layouts.procedural_track`."""
    load: Callable[[str | Path, int | None], Track]
    """Resolves a track spec: :func:`kerb.sim.layouts.resolve_track`."""


_loaders: TrackLoaders | None = None


def install_loaders(loaders: TrackLoaders) -> None:
    """Make ``loaders`` the implementation of :meth:`Track.from_torcs_xml`,
    :meth:`Track.procedural` and :meth:`Track.load` (:mod:`kerb.sim` does it on import)."""
    global _loaders
    _loaders = loaders


def _installed_loaders() -> TrackLoaders:
    if _loaders is None:
        raise RuntimeError(
            "no track loaders installed: import the kerb.sim package (its __init__ installs "
            "kerb.sim.layouts and kerb.sim.torcs_xml)"
        )
    return _loaders
