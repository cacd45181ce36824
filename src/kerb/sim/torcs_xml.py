"""Read TORCS track XML files into :class:`~kerb.sim.track.Track`.

Only the centreline geometry is read: the ordered segments of ``Main Track / Track Segments``
(``Main Track / segments`` in version 0-3 files), their type (``str``, ``lft``, ``rgt``), length,
radius, end radius and arc, the road width and each segment's mean grade. Banking, sides,
barriers, pits and surfaces are ignored. The standard library parses the file; the
``<!DOCTYPE ... [<!ENTITY ...>]>`` preamble and the entity references it declares
(``&default-surfaces;`` etc.) are removed before parsing, so nothing outside the file is ever
read or fetched.

How this follows TORCS 1.3 (``src/modules/track/track3.cpp`` / ``track4.cpp`` and
``src/libs/tgf/params.cpp``):

* **Units.** Every ``attnum`` may carry a ``unit``; values are converted to SI with TORCS's own
  table (``ft``/``feet`` = 0.304801 m, as TORCS, so lengths match what TORCS reports; ``deg``,
  ``km``, ``cm``, ``mm``, ``in``, ``%`` ...). A value without a unit is already SI: an ``arc``
  without a unit is in radians.
* **Width.** TORCS reads the road width once, from ``Main Track / width`` (default 15 m), and
  gives it to every segment; it has no per-segment road width (only the side strips have one, and
  a side strip without a width keeps the previous segment's end width). As a kerb extension a
  ``width`` given directly in a segment section sets the road width from that segment on, and
  segments without one keep the previous width (the rule TORCS applies to side widths). No track
  in torcs-data uses it, so they read exactly as in TORCS.
* **Spirals.** A curve whose ``end radius`` differs from ``radius`` is laid out by TORCS as
  ``steps`` constant-radius sub-segments, ``steps`` coming from ``profil steps``, else from
  ``profil steps length`` (the segment's, else ``Main Track``'s) as ``int(length / step) + 1``,
  where ``length = arc * (radius + end radius) / 2``; a ``linear`` profile has one step. With
  ``n > 1`` steps the radii go linearly from ``radius`` to ``end radius`` (both included), all
  sub-segments have the same length and their arcs add up to ``arc``; with one step TORCS draws
  a single arc of radius ``radius`` and length ``length``, which turns by ``length / radius``
  rather than ``arc``. The reader emits these sub-segments (constant-radius :class:`Segment`
  objects carrying the TORCS segment's name), so the lap length and the closure of the layout
  are those of TORCS.
* **Elevation.** A segment starts at ``z start`` (or the mean of ``z start left`` and
  ``z start right``) when given, else where the previous one ended (0 m for the first), and ends
  at ``z end`` (or the mean of its left and right), else ``z start + grade * length`` when a
  ``grade`` is given, else at its start height, as TORCS's ``track4.cpp`` chains the heights.
  Its :attr:`~kerb.sim.track.Segment.grade` is (end - start) / length (the sub-segments of a
  spiral share it). TORCS smooths the height between segments with a spline (``profil``); kerb
  keeps each segment's mean slope, so the height climbed over each segment is TORCS's.
* A segment section without a ``type`` is skipped, as TORCS does.

Bad input raises :class:`~kerb.sim.track.TrackError` naming the file and the problem.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kerb.sim.track import Segment, Track, TrackError

TORCS_DATA_ENV = "KERB_TORCS_DATA"
"""Environment variable: TORCS data directories (``os.pathsep``-separated) to use instead of the
standard install locations. Each holds ``tracks/<category>/<name>/<name>.xml`` (or is itself the
``tracks`` directory)."""

TORCS_ROOT_ENV = "KERB_TORCS_ROOT"
"""Environment variable: a directory that stands for ``/`` wherever kerb looks for an installed
TORCS (these data directories, and :mod:`kerb.torcs.bridge`'s launcher, libraries and headers):
``KERB_TORCS_ROOT=$(mktemp -d)`` makes an installed TORCS invisible. Explicit locations
(``KERB_TORCS_DATA``, ...) still apply."""

STANDARD_DATA_DIRS: tuple[str, ...] = (
    "/usr/share/games/torcs",
    "/usr/local/share/games/torcs",
    "/usr/share/torcs",
    "/usr/local/share/torcs",
    "/opt/torcs/share/games/torcs",
)
"""Where TORCS installs its data (Debian/Ubuntu ``torcs-data``, source builds, other distros)."""

DEFAULT_WIDTH = 15.0
"""Road width [m] when ``Main Track`` gives none (TORCS's default)."""

_LENGTH_UNITS = {
    "m": 1.0,
    "km": 1000.0,
    "cm": 0.01,
    "mm": 0.001,
    "ft": 0.304801,
    "feet": 0.304801,
    "in": 0.0254,
    "inch": 0.0254,
    "inches": 0.0254,
}
_ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}
_RATIO_UNITS = {"%": 0.01, "percent": 0.01}
_OTHER_UNITS = {
    "kg": 1.0,
    "s": 1.0,
    "Pa": 1.0,
    "N": 1.0,
    "l": 1.0,
    "h": 3600.0,
    "hour": 3600.0,
    "hours": 3600.0,
    "day": 86400.0,
    "days": 86400.0,
    "lbs": 0.45359237,
    "lb": 0.45359237,
    "lbf": 0.45359237 * 9.80665,
    "slug": 14.59484546,
    "slugs": 14.59484546,
    "kPa": 1000.0,
    "MPa": 1.0e6,
    "PSI": 6894.76,
    "psi": 6894.76,
    "rpm": 0.104719755,
    "RPM": 0.104719755,
    "mph": 0.44704,
    "MPH": 0.44704,
}
_UNITS = {**_LENGTH_UNITS, **_ANGLE_UNITS, **_RATIO_UNITS, **_OTHER_UNITS}

_DOCTYPE = re.compile(rb"<!DOCTYPE[^\[>]*(?:\[.*?\])?\s*>", re.DOTALL)
_ENTITY_REF = re.compile(
    rb"&(?!(?:amp|lt|gt|quot|apos|#[0-9]+|#x[0-9A-Fa-f]+);)[A-Za-z_:][\w.:-]*;"
)

_SEGMENT_LISTS = ("Track Segments", "segments")  # TORCS version 4, versions 0-3


@dataclass(frozen=True)
class TorcsTrackInfo:
    """The ``Header`` of a TORCS track file."""

    name: str
    """Internal name: the file name without ``.xml`` (e.g. ``"g-track-1"``)."""
    title: str
    """Header ``name`` (e.g. ``"CG Speedway number 1"``)."""
    category: str
    """Header ``category`` (``"road"``, ``"oval"``, ``"dirt"``; TORCS's default ``"road"``)."""
    version: int
    """Track file version (3 and 4 in torcs-data)."""
    author: str
    description: str
    path: Path


# --- low-level reading -------------------------------------------------------------------


def unit_to_si(value: float, unit: str | None) -> float:
    """``value`` given in ``unit`` converted to SI, as TORCS's ``GfParmUnit2SI``.

    Compound units combine names with ``.`` (product), ``/`` (what follows divides) and ``2``
    (square), e.g. ``"lbf/in"`` or ``"kg.m/s2"``. Raises :class:`TrackError` for an unknown unit
    name (TORCS would silently take it as 1).
    """
    if not unit:
        return value
    factor = 1.0
    invert = False
    name = ""

    def apply(part: str, inv: bool) -> None:
        nonlocal factor
        if not part:
            return
        if part not in _UNITS:
            raise TrackError(f"unknown unit {unit!r}")
        factor = factor / _UNITS[part] if inv else factor * _UNITS[part]

    for ch in unit:
        if ch == ".":
            apply(name, invert)
            name = ""
        elif ch == "/":
            apply(name, invert)
            name = ""
            invert = True
        elif ch == "2":
            apply(name, invert)
            apply(name, invert)
            name = ""
        else:
            name += ch
    apply(name, invert)
    return value * factor


def _clean_xml(data: bytes) -> bytes:
    """The file's bytes without the DOCTYPE block and without non-XML entity references."""
    return _ENTITY_REF.sub(b"", _DOCTYPE.sub(b"", data, count=1))


def _parse(path: Path) -> tuple[ET.Element, Path]:
    """The root element of the file at ``path`` (or of ``<dir>/<dir>.xml``) and the file's path."""
    if not path.exists():
        raise TrackError(f"{path}: no such file")
    if path.is_dir():
        candidate = path / f"{path.name}.xml"
        if not candidate.is_file():
            raise TrackError(f"{path}: a directory without {path.name}.xml")
        path = candidate
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise TrackError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    try:
        root = ET.fromstring(_clean_xml(data))
    except ET.ParseError as exc:
        raise TrackError(f"{path}: not a well-formed XML file ({exc})") from exc
    if root.tag != "params":
        raise TrackError(
            f"{path}: not a TORCS parameter file (root element <{root.tag}>, expected <params>)"
        )
    return root, path


def _section(parent: ET.Element, name: str) -> ET.Element | None:
    """The direct child ``<section name=name>`` of ``parent`` (the last one if repeated)."""
    found = None
    for child in parent:
        if child.tag == "section" and child.get("name") == name:
            found = child
    return found


def _attr(section: ET.Element, tag: str, name: str) -> ET.Element | None:
    found = None
    for child in section:
        if child.tag == tag and child.get("name") == name:
            found = child
    return found


def _str(section: ET.Element | None, name: str, default: str) -> str:
    """An ``attstr`` value directly in ``section``; ``default`` if absent or empty."""
    if section is None:
        return default
    elem = _attr(section, "attstr", name)
    if elem is None:
        return default
    value = elem.get("val", "")
    return value if value else default


def _num(
    section: ET.Element | None,
    name: str,
    default: float | None,
    where: str,
    allowed: dict[str, float] | None = None,
) -> float | None:
    """An ``attnum`` value directly in ``section``, converted to SI; ``default`` if absent.

    ``allowed`` restricts the unit to one dimension (lengths, angles); ``where`` names the
    place for error messages.
    """
    if section is None:
        return default
    elem = _attr(section, "attnum", name)
    if elem is None:
        return default
    text = (elem.get("val") or "").strip()
    if not text:
        raise TrackError(f"{where}: {name!r} has no value")
    try:
        value = float(int(text, 16)) if text.lower().startswith("0x") else float(text)
    except ValueError:
        raise TrackError(f"{where}: {name!r} is not a number: {text!r}") from None
    unit = elem.get("unit") or None
    if unit is not None and allowed is not None and unit not in allowed:
        kinds = ", ".join(sorted(allowed))
        raise TrackError(f"{where}: {name!r} has unit {unit!r}, expected one of {kinds}")
    try:
        value = unit_to_si(value, unit)
    except TrackError as exc:
        raise TrackError(f"{where}: {name!r}: {exc}") from None
    if not math.isfinite(value):
        raise TrackError(f"{where}: {name!r} is not finite: {text!r}")
    return value


def _torcs_steps(length: float, steps_attr: float, step_len: float) -> int:
    """TORCS's sub-segment count for a spline profile, in TORCS's float32 arithmetic."""
    steps = int(steps_attr)
    if steps == 1 and step_len:
        steps = int(np.float32(length) / np.float32(step_len)) + 1
    return steps


def _spiral_pieces(
    radius: float, end_radius: float, arc: float, steps: int
) -> list[tuple[float, float]]:
    """(radius [m], arc [rad]) of the constant-radius sub-segments TORCS lays a spiral out as."""
    length = (radius + end_radius) / 2.0 * arc
    if steps == 1:
        return [(radius, length / radius)]
    cur_length = length / steps
    dradius = (end_radius - radius) / (steps - 1)
    radii = [radius + i * dradius for i in range(steps)]
    cur_length *= arc / sum(cur_length / r for r in radii)
    return [(r, cur_length / r) for r in radii]


def _side_mean(sec: ET.Element, name: str, where: str) -> float | None:
    """``name`` (``z start``, ``z end``) of a section [m], else the mean of its ``left`` and
    ``right`` values when both are given, else the one given; None without any."""
    both = _num(sec, name, None, where, _LENGTH_UNITS)
    if both is not None:
        return both
    sides = [_num(sec, f"{name} {side}", None, where, _LENGTH_UNITS) for side in ("left", "right")]
    given = [z for z in sides if z is not None]
    return sum(given) / len(given) if given else None


def _heights(sec: ET.Element, where: str, z_prev: float, length: float) -> tuple[float, float]:
    """(start, end) height [m] of a segment section that follows one ending at ``z_prev``
    (see the module docstring)."""
    z0 = _side_mean(sec, "z start", where)
    z0 = z_prev if z0 is None else z0
    z1 = _side_mean(sec, "z end", where)
    if z1 is None:
        grade = _num(sec, "grade", None, where, _RATIO_UNITS)
        z1 = z0 + grade * length if grade is not None else z0
    return z0, z1


def _read_segment(
    sec: ET.Element, where: str, width: float | None, global_step_len: float, z_prev: float = 0.0
) -> tuple[list[Segment], float]:
    """The :class:`Segment` objects of one segment section (none for a section without type;
    several for a spiral), with road ``width`` [m] (``None``: the track's), and the height [m]
    at its end, the previous section ending at ``z_prev``."""
    pieces = _segment_shapes(sec, where, width, global_step_len)
    if not pieces:
        return [], z_prev
    length = sum(p.centre_length for p in pieces)
    z0, z1 = _heights(sec, where, z_prev, length)
    grade = (z1 - z0) / length
    if not abs(grade) < 1.0:
        raise TrackError(f"{where}: climbs {z1 - z0:.1f} m over {length:.1f} m (grade >= 100 %)")
    return [dataclasses.replace(p, grade=grade) for p in pieces], z1


def _segment_shapes(
    sec: ET.Element, where: str, width: float | None, global_step_len: float
) -> list[Segment]:
    """The flat :class:`Segment` objects of one segment section (see :func:`_read_segment`)."""
    name = sec.get("name", "")
    kind = _str(sec, "type", "")
    if not kind:
        return []
    if kind not in ("str", "lft", "rgt"):
        raise TrackError(f"{where}: unknown type {kind!r} (expected str, lft or rgt)")
    if kind == "str":
        lg = _num(sec, "lg", None, where, _LENGTH_UNITS)
        if lg is None:
            raise TrackError(f"{where}: straight without 'lg' (length)")
        if lg <= 0.0:
            raise TrackError(f"{where}: straight length 'lg' must be > 0, got {lg}")
        return [Segment("str", length=lg, width=width, name=name)]
    radius = _num(sec, "radius", None, where, _LENGTH_UNITS)
    if radius is None:
        raise TrackError(f"{where}: curve without 'radius'")
    end_radius = _num(sec, "end radius", radius, where, _LENGTH_UNITS)
    arc = _num(sec, "arc", None, where, _ANGLE_UNITS)
    if arc is None:
        raise TrackError(f"{where}: curve without 'arc'")
    if radius <= 0.0 or end_radius is None or end_radius <= 0.0:
        raise TrackError(f"{where}: radius must be > 0, got {radius}, end {end_radius}")
    if arc <= 0.0:
        raise TrackError(f"{where}: arc must be > 0, got {arc} rad")
    if end_radius == radius:
        return [Segment(kind, radius=radius, arc=arc, width=width, name=name)]
    steps = 1
    if _str(sec, "profil", "spline") == "spline":
        length = (radius + end_radius) / 2.0 * arc
        steps_attr = _num(sec, "profil steps", 1.0, where) or 0.0
        step_len = _num(sec, "profil steps length", global_step_len, where, _LENGTH_UNITS)
        steps = _torcs_steps(length, steps_attr, step_len or 0.0)
    if steps < 1:
        raise TrackError(f"{where}: 'profil steps' must be >= 1, got {steps}")
    return [
        Segment(kind, radius=r, arc=a, width=width, name=name)
        for r, a in _spiral_pieces(radius, end_radius, arc, steps)
    ]


# --- public API ----------------------------------------------------------------------------


def read_torcs_info(path: str | Path) -> TorcsTrackInfo:
    """The header of the TORCS track file at ``path`` (no geometry is read)."""
    root, file_path = _parse(Path(path))
    return _info(root, file_path)


def _info(root: ET.Element, path: Path) -> TorcsTrackInfo:
    header = _section(root, "Header")
    version = _num(header, "version", 0.0, f"{path}: Header")
    return TorcsTrackInfo(
        name=path.stem,
        title=_str(header, "name", "no name"),
        category=_str(header, "category", "road"),
        version=int(version or 0.0),
        author=_str(header, "author", "none"),
        description=_str(header, "description", ""),
        path=path,
    )


def read_torcs_track(path: str | Path) -> Track:
    """Read the TORCS track XML file at ``path`` (or a track directory holding ``<name>.xml``).

    The returned :class:`Track` is named after the file (``g-track-1``), has the header's
    category, the ``Main Track`` width [m] and ``source`` set to the file's path. Its segments
    are the TORCS segments in file order, except that spirals become TORCS's constant-radius
    sub-segments (see the module docstring). Raises :class:`TrackError` for a missing or
    unreadable file, malformed XML, a file without segments, or a bad segment.
    """
    root, path = _parse(Path(path))
    info = _info(root, path)
    file_label = str(path)
    main = _section(root, "Main Track")
    if main is None:
        raise TrackError(f"{file_label}: no 'Main Track' section")
    preferred = _SEGMENT_LISTS if info.version >= 4 else _SEGMENT_LISTS[::-1]
    seg_list = None
    for list_name in preferred:
        seg_list = _section(main, list_name)
        if seg_list is not None:
            break
    if seg_list is None:
        raise TrackError(f"{file_label}: no 'Track Segments' section in 'Main Track'")

    where_main = f"{file_label}: Main Track"
    width = _num(main, "width", DEFAULT_WIDTH, where_main, _LENGTH_UNITS)
    if width is None or width <= 0.0:
        raise TrackError(f"{where_main}: width must be > 0, got {width}")
    global_step_len = _num(main, "profil steps length", 0.0, where_main, _LENGTH_UNITS) or 0.0

    segments: list[Segment] = []
    current_width: float | None = None
    z_end = 0.0
    for sec in seg_list:
        if sec.tag != "section":
            continue
        where = f"{file_label}: segment {sec.get('name', '')!r}"
        seg_width = _num(sec, "width", None, where, _LENGTH_UNITS)
        if seg_width is not None:
            if seg_width <= 0.0:
                raise TrackError(f"{where}: width must be > 0, got {seg_width}")
            current_width = seg_width
        try:
            read, z_end = _read_segment(sec, where, current_width, global_step_len, z_end)
            segments.extend(read)
        except TrackError as exc:
            if str(exc).startswith(file_label):
                raise
            raise TrackError(f"{file_label}: {exc}") from None  # Segment names the segment
    if not segments:
        raise TrackError(f"{file_label}: 'Track Segments' holds no segments")
    return Track(info.name, segments, width, category=info.category, source=str(path))


def _tracks_root(data_dir: Path) -> Path:
    tracks = data_dir / "tracks"
    return tracks if tracks.is_dir() else data_dir


def torcs_data_dirs() -> list[Path]:
    """Existing TORCS data directories: those in ``$KERB_TORCS_DATA`` when it is set (and then
    only those), else the standard install locations (:data:`STANDARD_DATA_DIRS`), under
    ``$KERB_TORCS_ROOT`` when that is set."""
    env = os.environ.get(TORCS_DATA_ENV)
    root = os.environ.get(TORCS_ROOT_ENV)
    standard = [os.path.join(root, d.lstrip("/")) if root else d for d in STANDARD_DATA_DIRS]
    candidates = [p for p in env.split(os.pathsep) if p] if env else standard
    out: list[Path] = []
    for c in candidates:
        p = Path(c).expanduser()
        if p.is_dir() and p not in out:
            out.append(p)
    return out


def list_torcs_tracks() -> list[tuple[str, str, Path]]:
    """``(name, category, path)`` of every installed TORCS track, sorted by category and name.

    The category is the directory the track is installed under (``road``, ``oval``, ``dirt``);
    a name found in several data directories is listed once, from the first.
    """
    seen: dict[str, tuple[str, str, Path]] = {}
    for data_dir in torcs_data_dirs():
        root = _tracks_root(data_dir)
        for cat_dir in sorted(p for p in root.iterdir() if p.is_dir()):
            for track_dir in sorted(p for p in cat_dir.iterdir() if p.is_dir()):
                xml = track_dir / f"{track_dir.name}.xml"
                if xml.is_file() and track_dir.name not in seen:
                    seen[track_dir.name] = (track_dir.name, cat_dir.name, xml)
    return sorted(seen.values(), key=lambda t: (t[1], t[0]))


def find_torcs_track(name: str) -> Path | None:
    """Path of the installed TORCS track ``name`` (``"g-track-1"`` or ``"road/g-track-1"``),
    or ``None`` when no installed torcs-data has it."""
    category, _, short = name.rpartition("/")
    for track_name, track_cat, path in list_torcs_tracks():
        if track_name == short and (not category or category == track_cat):
            return path
    return None
