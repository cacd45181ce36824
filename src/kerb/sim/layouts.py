"""The project's own circuits, a procedural circuit generator, and track look-up by name.

Built-in layouts are kerb's own designs (not copies of TORCS tracks). Each circuit except the
oval is a *filleted polygon*: corner points with a radius per corner; every corner becomes an
arc tangent to both of its edges, joined by straights. Such a circuit closes exactly by
construction (its heading turns by the polygon's exterior angles, +-360 degrees in all), and a
corner's fillet fits when the tangent lengths ``radius * tan(turn / 2)`` of the two corners of
every edge add up to no more than the edge. :func:`procedural_track` draws such polygons at
random (star-shaped around the origin), and :func:`validate_circuit` checks any track for
closure, total turn, curvature radius and self-intersection.

:func:`resolve_track` turns a user's track spec (a built-in name, ``"random"``, an installed
TORCS track name, or a path to a TORCS XML file) into a :class:`Track`.

This is a loader module: it imports :mod:`kerb.sim.track` (pure geometry) and
:mod:`kerb.sim.torcs_xml`, and neither imports it. :func:`procedural_track` and
:func:`resolve_track` are the implementations of ``Track.procedural`` and ``Track.load``
(installed by :mod:`kerb.sim`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from kerb.sim.torcs_xml import find_torcs_track, read_torcs_track, torcs_data_dirs
from kerb.sim.track import Segment, Track, TrackError

MIN_RADIUS = 15.0
"""Smallest curvature radius [m] of kerb's circuits (and the default for validation)."""

CLEARANCE_MARGIN = 3.0
"""Default clearance [m] between road edges of non-neighbouring parts of a circuit."""

MAX_CLOSURE_GAP = 0.01
"""Default largest closure gap [m] of a valid circuit."""


# --- filleted polygons ---------------------------------------------------------------------


def fillet_polygon(
    points: Sequence[Sequence[float]] | np.ndarray,
    radii: Sequence[float] | np.ndarray,
    *,
    start_edge: int = 0,
    start_fraction: float = 0.5,
    min_straight: float = 0.0,
) -> list[Segment]:
    """Segments of the closed polygon ``points`` (N, 2) [m] with corner ``i`` rounded to an arc
    of radius ``radii[i]`` [m], tangent to both of its edges.

    The lap starts on edge ``start_edge`` (from point ``start_edge`` to the next), at
    ``start_fraction`` of that edge's straight part, and runs in the order of the points (a
    counter-clockwise polygon gives a counter-clockwise circuit). Collinear corners get no arc.
    Raises :class:`TrackError` if two fillets overlap on an edge (their tangent lengths add up
    to more than the edge length minus ``min_straight`` [m]), or a corner folds back on itself.
    """
    pts = np.asarray(points, dtype=np.float64)
    rad = np.asarray(radii, dtype=np.float64)
    n = len(pts)
    if pts.ndim != 2 or pts.shape[1] != 2 or n < 3:
        raise TrackError(f"a polygon needs at least 3 points (N, 2), got shape {pts.shape}")
    if rad.shape != (n,):
        raise TrackError(f"need one radius per corner: {n} points, {rad.size} radii")
    if not 0.0 <= start_fraction <= 1.0:
        raise TrackError(f"start_fraction must be in [0, 1], got {start_fraction}")
    edges = np.roll(pts, -1, axis=0) - pts  # edge i: point i -> point i+1
    lengths = np.hypot(edges[:, 0], edges[:, 1])
    if np.any(lengths <= 1e-9):
        raise TrackError("polygon has two equal consecutive points")
    dirs = edges / lengths[:, None]
    d_in = np.roll(dirs, 1, axis=0)  # corner i sits between edge i-1 and edge i
    cross = d_in[:, 0] * dirs[:, 1] - d_in[:, 1] * dirs[:, 0]
    dot = np.sum(d_in * dirs, axis=1)
    turns = np.arctan2(cross, dot)
    if np.any(np.abs(turns) > math.pi - 1e-6):
        raise TrackError("polygon folds back on itself at a corner (turn of 180 degrees)")
    if np.any(rad[np.abs(turns) > 1e-12] <= 0.0):
        raise TrackError("corner radii must be > 0")
    tangents = rad * np.tan(np.abs(turns) / 2.0)
    straights = lengths - tangents - np.roll(tangents, -1)
    for i in range(n):
        if straights[i] < min_straight - 1e-9:
            j = (i + 1) % n
            raise TrackError(
                f"fillets of corners {i} and {j} do not fit edge {i}: tangent lengths "
                f"{tangents[i]:.1f} m + {tangents[j]:.1f} m > {lengths[i] - min_straight:.1f} m"
            )
    straights = np.maximum(straights, 0.0)

    k = start_edge % n
    head = straights[k] * start_fraction
    out: list[Segment] = []

    def straight(length: float, label: str) -> None:
        if length > 1e-9:
            out.append(Segment("str", length=float(length), name=label))

    straight(straights[k] - head, f"straight {k + 1}")
    for step in range(1, n + 1):
        i = (k + step) % n
        turn = float(turns[i])
        if abs(turn) > 1e-12:
            kind = "lft" if turn > 0.0 else "rgt"
            out.append(Segment(kind, radius=float(rad[i]), arc=abs(turn), name=f"turn {i + 1}"))
        straight(straights[i] if i != k else head, f"straight {i + 1}")
    return out


def polygon_circuit(
    name: str,
    points: Sequence[Sequence[float]] | np.ndarray,
    radii: Sequence[float] | np.ndarray,
    width: float,
    *,
    category: str = "road",
    source: str = "kerb:builtin",
    start_edge: int = 0,
    start_fraction: float = 0.5,
) -> Track:
    """A :class:`Track` from a filleted polygon (see :func:`fillet_polygon`), ``width`` [m]."""
    segments = fillet_polygon(points, radii, start_edge=start_edge, start_fraction=start_fraction)
    return Track(name, segments, width, category=category, source=source)


# --- validation ----------------------------------------------------------------------------


def validate_circuit(
    track: Track,
    *,
    min_radius: float = MIN_RADIUS,
    margin: float = CLEARANCE_MARGIN,
    max_gap: float = MAX_CLOSURE_GAP,
    step: float = 1.0,
) -> None:
    """Check that ``track`` is a drivable closed circuit; raise :class:`TrackError` naming the
    first problem found.

    * closed: closure gap <= ``max_gap`` [m], total turn +-360 degrees (within 1e-6 rad);
    * every arc's radius (and end radius) >= ``min_radius`` [m];
    * not self-intersecting: centreline points sampled every ``step`` [m] that are not
      neighbours are more than ``width + margin`` [m] apart (``width`` the larger road width of
      the two places), so their road edges are at least ``margin`` apart (less at most
      ``step``, the sampling error). Points are neighbours when less than
      ``pi / 2 * (width + margin)`` apart along the track: any curve of radius >=
      ``(width + margin) / 2`` has its points that far apart along the track at least
      ``width + margin`` apart in the plane, so only a real crossing or near pass is reported.
    """
    if track.closure_gap > max_gap:
        raise TrackError(
            f"track {track.name!r} is not closed: gap {track.closure_gap:.4f} m > {max_gap} m"
        )
    turns = track.total_turn / (2.0 * math.pi)
    if abs(abs(turns) - 1.0) > 1e-6 / (2.0 * math.pi):
        raise TrackError(
            f"track {track.name!r} turns by {math.degrees(track.total_turn):.4f} degrees, not +-360"
        )
    for seg in track.segments:
        if seg.kind == "str":
            continue
        r = min(seg.radius, seg.radius if seg.end_radius is None else seg.end_radius)
        if r < min_radius - 1e-9:
            raise TrackError(
                f"track {track.name!r}: segment {seg.name or seg.kind!r} has radius {r:.2f} m "
                f"< {min_radius} m"
            )
    _check_clearance(track, margin=margin, step=step)


def min_clearance(track: Track, *, margin: float = CLEARANCE_MARGIN, step: float = 1.0) -> float:
    """Smallest distance [m] between road edges of non-neighbouring parts of ``track``
    (centreline distance minus road width; neighbours as in :func:`validate_circuit`).

    Exact, without comparing every pair of the ``length / step`` points: a k-d tree gives the
    pairs within a search radius r, and a gap found among them that is at most
    ``r - max width`` is the minimum (every pair farther apart has a larger gap); otherwise r
    doubles, up to the circuit's diameter."""
    n = max(8, int(math.ceil(track.length / step)))
    s = np.linspace(0.0, track.length, n, endpoint=False)
    x, y, _ = track.pose(s)
    pts = np.stack([x, y], axis=1)
    widths = track.width_at(s)
    w_max = float(widths.max())
    window = 0.5 * math.pi * (w_max + margin)
    tree = cKDTree(pts)
    extent = float(np.hypot(*(pts.max(axis=0) - pts.min(axis=0))))
    radius = w_max + margin + 2.0 * step
    while True:
        pairs = tree.query_pairs(radius, output_type="ndarray")
        best = math.inf
        if len(pairs):
            i, j = pairs[:, 0], pairs[:, 1]
            ds = np.abs(s[i] - s[j])
            far = np.minimum(ds, track.length - ds) >= window
            if far.any():
                i, j = i[far], j[far]
                d = np.hypot(pts[i, 0] - pts[j, 0], pts[i, 1] - pts[j, 1])
                best = float(np.min(d - np.maximum(widths[i], widths[j])))
        if best <= radius - w_max or radius > extent:
            return best
        radius *= 2.0


def _check_clearance(track: Track, *, margin: float, step: float) -> None:
    clearance = min_clearance(track, margin=margin, step=step)
    if clearance <= margin:
        raise TrackError(
            f"track {track.name!r} comes too close to itself: road edges {clearance:.2f} m "
            f"apart, need more than {margin} m"
        )


# --- built-in layouts ----------------------------------------------------------------------


@dataclass(frozen=True)
class Layout:
    """A built-in layout: a name, a one-line description and a builder."""

    name: str
    description: str
    build: Callable[[], Track]


def _oval() -> Track:
    straight, radius = 600.0, 160.0
    segments = [
        Segment("str", length=straight / 2.0, name="front straight a"),
        Segment("lft", radius=radius, arc=math.pi, name="turns 1-2"),
        Segment("str", length=straight, name="back straight"),
        Segment("lft", radius=radius, arc=math.pi, name="turns 3-4"),
        Segment("str", length=straight / 2.0, name="front straight b"),
    ]
    return Track("oval", segments, 15.0, category="oval", source="kerb:builtin")


def _sweeper() -> Track:
    points = [
        (0, 0),
        (950, 0),
        (1350, 300),
        (1250, 750),
        (800, 620),
        (350, 900),
        (-200, 600),
    ]
    radii = [200, 240, 170, 200, 260, 180, 150]
    return polygon_circuit("sweeper", points, radii, 14.0)


def _hairpins() -> Track:
    # A hairpin is two 90-degree corners of radius R on an edge of length 2 R.
    points = [
        (0, 0),
        (650, 0),
        (650, 320),
        (614, 320),
        (614, 110),
        (578, 110),
        (578, 380),
        (330, 380),
        (330, 140),
        (294, 140),
        (294, 380),
        (60, 380),
        (-90, 170),
    ]
    radii = [50, 40, 18, 18, 18, 18, 40, 25, 18, 18, 30, 45, 50]
    return polygon_circuit("hairpins", points, radii, 12.0)


def _chicanes() -> Track:
    points = [
        (0, 0),
        (380, 0),
        (410, 30),
        (450, 30),
        (480, 0),
        (900, 0),
        (900, 500),
        (600, 500),
        (570, 470),
        (520, 470),
        (490, 500),
        (0, 500),
    ]
    radii = [60, 30, 30, 30, 30, 70, 70, 30, 30, 30, 30, 60]
    return polygon_circuit("chicanes", points, radii, 12.0, start_edge=0, start_fraction=0.4)


def _training() -> Track:
    points = [
        (0, 0),
        (800, 0),
        (1000, 180),
        (900, 380),
        (700, 300),
        (560, 520),
        (620, 700),
        (380, 760),
        (300, 560),
        (120, 620),
        (-120, 420),
        (-80, 150),
    ]
    radii = [90, 120, 60, 45, 40, 35, 30, 25, 40, 60, 70, 80]
    return polygon_circuit("training", points, radii, 12.0)


def _test() -> Track:
    # Listed clockwise: the held-out circuit mostly turns right, unlike "training".
    points = [
        (0, 0),
        (-150, 320),
        (100, 560),
        (300, 420),
        (520, 600),
        (820, 560),
        (760, 380),
        (940, 180),
        (860, -60),
        (600, -40),
        (430, 140),
        (260, -80),
    ]
    radii = [70, 50, 40, 35, 60, 45, 35, 55, 40, 30, 25, 45]
    return polygon_circuit("test", points, radii, 12.0, start_edge=8)


def _esses() -> Track:
    points = [
        (0, 0),
        (300, 0),
        (420, 90),
        (540, 0),
        (660, 90),
        (780, 0),
        (900, 120),
        (820, 330),
        (660, 260),
        (520, 360),
        (360, 270),
        (200, 360),
        (40, 300),
        (-60, 160),
    ]
    radii = [50, 40, 40, 40, 40, 45, 50, 40, 40, 40, 40, 40, 45, 50]
    return polygon_circuit("esses", points, radii, 10.0)


_LAYOUTS: tuple[Layout, ...] = (
    Layout("oval", "Speed oval: two 600 m straights and two 180-degree R160 turns.", _oval),
    Layout(
        "sweeper",
        "Fast sweeper circuit: long straights and wide corners (R150-R260), one bend right.",
        _sweeper,
    ),
    Layout(
        "hairpins",
        "Technical circuit: three tight R18 hairpins, short straights and slow corners.",
        _hairpins,
    ),
    Layout(
        "chicanes",
        "Rectangle of long straights, each broken by a left-right-right-left chicane (R30).",
        _chicanes,
    ),
    Layout(
        "training",
        "Mixed training circuit, anticlockwise: fast, medium and slow corners of both directions.",
        _training,
    ),
    Layout(
        "test",
        "Held-out test circuit, clockwise, other corners than 'training' (both directions).",
        _test,
    ),
    Layout(
        "esses",
        "Narrow (10 m) zig-zag circuit: strings of alternating left-right bends (R40-R50).",
        _esses,
    ),
)

_BY_NAME: dict[str, Layout] = {layout.name: layout for layout in _LAYOUTS}


@functools.cache
def builtin_track(name: str) -> Track:
    """The built-in layout ``name`` (built once, then cached: treat it as read-only)."""
    try:
        layout = _BY_NAME[name]
    except KeyError:
        raise TrackError(
            f"unknown built-in layout {name!r}; built-ins: {', '.join(builtin_names())}"
        ) from None
    return layout.build()


BUILTIN: dict[str, Callable[[], Track]] = {
    layout.name: functools.partial(builtin_track, layout.name) for layout in _LAYOUTS
}
"""Built-in layout name -> a function returning its (cached) :class:`Track`."""


DEFAULT_TRACK = "training"
"""The layout the environments train on unless told otherwise."""

HELD_OUT_TRACK = "test"
"""The built-in layout kept for evaluation: policies trained on the default never see it."""


def builtin_names() -> list[str]:
    """Names of the built-in layouts, in a fixed order."""
    return [layout.name for layout in _LAYOUTS]


def describe(name: str) -> str:
    """One-line description of the built-in layout ``name``."""
    try:
        return _BY_NAME[name].description
    except KeyError:
        raise TrackError(
            f"unknown built-in layout {name!r}; built-ins: {', '.join(builtin_names())}"
        ) from None


# --- procedural circuits -------------------------------------------------------------------


def _draw_polygon(
    rng: np.random.Generator,
    n: int,
    size: float,
    min_radius: float,
    max_corner_radius: float,
    min_straight: float,
) -> tuple[np.ndarray, np.ndarray] | None:
    """A random star-shaped polygon with corner radii that fit, or None for a bad draw."""
    # Angles: evenly spread, jittered, sorted: the polygon is star-shaped around the origin,
    # hence simple; radial distances vary to give concave corners (turns the other way).
    base = np.arange(n) * (2.0 * math.pi / n)
    angles = np.sort(base + rng.uniform(-0.35, 0.35, n) * (2.0 * math.pi / n))
    dist = size * rng.uniform(0.45, 1.0, n)
    pts = np.stack([dist * np.cos(angles), dist * np.sin(angles)], axis=1)
    edges = np.roll(pts, -1, axis=0) - pts
    lengths = np.hypot(edges[:, 0], edges[:, 1])
    dirs = edges / lengths[:, None]
    d_in = np.roll(dirs, 1, axis=0)
    turns = np.arctan2(
        d_in[:, 0] * dirs[:, 1] - d_in[:, 1] * dirs[:, 0], np.sum(d_in * dirs, axis=1)
    )
    if np.any(np.abs(turns) > math.radians(150.0)):
        return None
    # Log-uniform corner radii, then shrink pairs that overlap on an edge.
    radii = np.exp(rng.uniform(math.log(min_radius), math.log(max_corner_radius), n))
    half_tan = np.tan(np.abs(turns) / 2.0)
    for _ in range(3):
        tangents = radii * half_tan
        need = tangents + np.roll(tangents, -1)
        room = lengths - min_straight
        if np.all(need <= room):
            break
        scale = np.minimum(1.0, np.where(need > 0.0, room / np.maximum(need, 1e-12), 1.0))
        radii = radii * np.minimum(scale, np.roll(scale, 1))
    tangents = radii * half_tan
    if np.any(tangents + np.roll(tangents, -1) > lengths - min_straight + 1e-9):
        return None
    if np.any(radii < min_radius):
        return None
    return pts, radii


PROCEDURAL_SIZE_M = (250.0, 450.0)
"""Range of a procedural circuit's size [m] when the caller does not set it."""


def procedural_track(
    seed: int,
    *,
    width: float = 12.0,
    corners: int | None = None,
    size: float | None = None,
    min_radius: float = MIN_RADIUS,
    max_corner_radius: float = 120.0,
    min_length: float = 1000.0,
    max_length: float = 4000.0,
    max_tries: int = 500,
) -> Track:
    """A closed, non-self-intersecting circuit drawn from ``seed`` (same seed, same track).

    A star-shaped polygon of ``corners`` points (random in 6-12 when ``None``) at random angles
    and distances up to ``size`` [m] (random in :data:`PROCEDURAL_SIZE_M` when ``None``) from
    the origin is filleted with log-uniform corner radii in [``min_radius``,
    ``max_corner_radius``] [m] and run in a random direction; draws are repeated, with the
    same generator, until one passes :func:`validate_circuit` and is
    ``min_length``-``max_length`` [m] long. The road is ``width`` [m] wide; the lap starts on
    the longest straight. Raises :class:`TrackError` if ``max_tries`` draws fail.
    """
    if not (math.isfinite(width) and width > 0.0):
        raise TrackError(f"width must be > 0, got {width}")
    rng = np.random.default_rng(seed)
    for _ in range(max_tries):
        n = int(corners) if corners is not None else int(rng.integers(6, 13))
        radius = float(size) if size is not None else float(rng.uniform(*PROCEDURAL_SIZE_M))
        drawn = _draw_polygon(rng, n, radius, min_radius, max_corner_radius, 10.0)
        if drawn is None:
            continue
        pts, radii = drawn
        if rng.random() < 0.5:  # clockwise: mirror the polygon in the x axis
            pts = pts * np.array([1.0, -1.0])
        edges = np.roll(pts, -1, axis=0) - pts
        start_edge = int(np.argmax(np.hypot(edges[:, 0], edges[:, 1])))
        try:
            track = polygon_circuit(
                f"random-{seed}",
                pts,
                radii,
                width,
                source=f"kerb:procedural(seed={seed})",
                start_edge=start_edge,
                start_fraction=0.3,
            )
            if not min_length <= track.length <= max_length:
                continue
            validate_circuit(track, min_radius=min_radius)
        except TrackError:
            continue
        return track
    raise TrackError(f"no valid circuit for seed {seed} in {max_tries} draws")


@functools.lru_cache(maxsize=256)
def _procedural_cached(seed: int) -> Track:
    return procedural_track(seed)


# --- look-up -------------------------------------------------------------------------------


@functools.lru_cache(maxsize=64)
def _torcs_cached(path: str, mtime_ns: int, size: int) -> Track:
    return read_torcs_track(path)


def _read_cached(path: Path) -> Track:
    try:
        st = path.stat()
    except OSError:
        return read_torcs_track(path)
    return _torcs_cached(str(path.resolve()), st.st_mtime_ns, st.st_size)


def resolve_track(spec: str | Path, seed: int | None = None) -> Track:
    """The track named by ``spec``; results are cached, so treat them as read-only.

    ``spec`` is, in this order of precedence:

    * a built-in layout name (:func:`builtin_names`);
    * ``"random"``: :func:`procedural_track` from ``seed`` (``seed=None`` means seed 0), or
      ``"random:N"`` for seed ``N``;
    * a :class:`~pathlib.Path`, a string ending in ``.xml``, or the path of an existing file:
      a TORCS track XML file;
    * the name of a track in an installed torcs-data (:func:`find_torcs_track`), e.g.
      ``"g-track-1"`` or ``"road/g-track-1"``.

    Raises :class:`TrackError` for anything else, listing the built-in names and saying whether
    torcs-data was found.
    """
    if isinstance(spec, Path):
        return _read_cached(spec)
    if not isinstance(spec, str):
        raise TrackError(f"track spec must be a name or a path, got {type(spec).__name__}")
    name = spec.strip()
    if name in _BY_NAME:
        return builtin_track(name)
    if name == "random" or name.startswith("random:"):
        if name == "random":
            chosen = 0 if seed is None else int(seed)
        else:
            try:
                chosen = int(name.partition(":")[2])
            except ValueError:
                raise TrackError(
                    f"bad track spec {spec!r}: expected random:<integer seed>"
                ) from None
        return _procedural_cached(chosen)
    if name.lower().endswith(".xml") or Path(name).expanduser().is_file():
        return _read_cached(Path(name).expanduser())
    found = find_torcs_track(name)
    if found is not None:
        return _read_cached(found)
    dirs = torcs_data_dirs()
    if dirs:
        torcs = "not a track of the installed torcs-data in " + ", ".join(str(d) for d in dirs)
    else:
        torcs = (
            "no torcs-data found (install Debian's torcs-data or set KERB_TORCS_DATA) to use "
            "TORCS tracks by name"
        )
    raise TrackError(
        f"unknown track {spec!r}: not a built-in layout ({', '.join(builtin_names())}), "
        f"not 'random', not an XML file; {torcs}"
    )
