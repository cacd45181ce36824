"""Reading TORCS track XML: units, spirals, errors, and every installed torcs-data track."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from kerb.sim.torcs_xml import (
    TORCS_DATA_ENV,
    find_torcs_track,
    list_torcs_tracks,
    read_torcs_info,
    read_torcs_track,
    torcs_data_dirs,
    unit_to_si,
)
from kerb.sim.track import GRADE, Segment, Track, TrackError

# Largest closure gap [m] of an installed track. The largest found is wheel-2's 0.26 m (then
# forza's 0.15 m, whose arcs in the file add up to 359.984 degrees): small errors in the data
# themselves. A layout error shows up as metres: laying the spirals out with the nominal length
# arc * (radius + end radius) / 2 instead of TORCS's sub-segments leaves gaps of 6.7-217 m.
MAX_TORCS_GAP = 0.3

# g-track-1 as listed in /work/shared/TORCS_TRACKS.md: (type, length or radius [m], arc [deg]).
G_TRACK_1 = [
    ("str", 15, 0),
    ("str", 134.9929, 0),
    ("str", 187.715, 0),
    ("str", 15, 0),
    ("lft", 100, 30),
    ("str", 20, 0),
    ("lft", 100, 90),
    ("str", 10, 0),
    ("rgt", 200, 90),
    ("str", 25, 0),
    ("lft", 60, 90),
    ("str", 50, 0),
    ("lft", 60, 125.676055),
    ("lft", 60, 14.323944),
    ("str", 50, 0),
    ("rgt", 80, 40),
    ("str", 58.8, 0),
    ("str", 150, 0),
    ("str", 150, 0),
    ("str", 50, 0),
    ("rgt", 100, 10),
    ("str", 105, 0),
    ("str", 15, 0),
    ("lft", 70.012, 150),
]


@pytest.fixture
def installed(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, str, Path]]:
    """The installed torcs-data tracks (standard locations); skip when there are none."""
    monkeypatch.delenv(TORCS_DATA_ENV, raising=False)
    tracks = list_torcs_tracks()
    if not tracks:
        pytest.skip("torcs-data is not installed")
    return tracks


def _torcs(name: str) -> Track:
    path = find_torcs_track(name)
    if path is None:
        pytest.skip(f"TORCS track {name} is not installed")
    return read_torcs_track(path)


# --- installed tracks ----------------------------------------------------------------------


def test_g_track_1_matches_torcs(installed: list) -> None:
    track = _torcs("g-track-1")
    assert track.name == "g-track-1"
    assert track.category == "road"
    assert track.width == 15.0
    assert abs(track.length - 2057.6) < 0.5  # TORCS shows 2.058 km
    assert math.degrees(track.total_turn) == pytest.approx(360.0, abs=1e-6)
    assert track.closure_gap < 0.01
    assert len(track.segments) == len(G_TRACK_1) == 24
    for seg, (kind, size, arc_deg) in zip(track.segments, G_TRACK_1, strict=True):
        assert seg.kind == kind
        if kind == "str":
            assert seg.length == pytest.approx(size, abs=0.01)
        else:
            assert seg.radius == pytest.approx(size, abs=0.001)
            assert math.degrees(seg.arc) == pytest.approx(arc_deg, abs=1e-6)
            assert seg.end_radius is None
    info = read_torcs_info(track.source)
    assert info.title == "CG Speedway number 1"
    assert info.version == 4


def test_aalborg_is_clockwise(installed: list) -> None:
    track = _torcs("aalborg")
    assert math.degrees(track.total_turn) == pytest.approx(-360.0, abs=1e-6)
    assert track.width == 10.0
    assert track.closure_gap < 0.01


def test_michigan_feet_are_converted(installed: list) -> None:
    track = _torcs("michigan")
    assert track.category == "oval"
    first = track.segments[0]
    assert (first.kind, first.name) == ("lft", "0")
    assert first.radius == pytest.approx(1970 * 0.304801, rel=1e-12)  # 1970 ft, TORCS's foot
    assert math.degrees(first.arc) == pytest.approx(34.0)
    assert track.length == pytest.approx(2311.79, abs=0.05)
    assert math.degrees(track.total_turn) == pytest.approx(360.0, abs=1e-6)
    assert track.closure_gap < 0.01


def test_every_installed_track_imports_and_closes(installed: list) -> None:
    problems = []
    for name, category, path in installed:
        track = read_torcs_track(path)
        turn = math.degrees(track.total_turn)
        # wheel-2 is a figure eight (it crosses itself on a bridge): it turns by 0 degrees.
        closest = min((-360.0, 0.0, 360.0), key=lambda t: abs(t - turn))
        if track.closure_gap >= MAX_TORCS_GAP or abs(turn - closest) > 0.02:
            problems.append(f"{name}: gap {track.closure_gap:.3f} m, turn {turn:.4f} deg")
        assert track.category == category
        assert track.length > 900.0
    assert not problems, problems


def test_spiral_tracks_close_like_torcs(installed: list) -> None:
    # These tracks use "end radius"; laid out as TORCS does they close within centimetres.
    for name in ("alpine-1", "brondehach", "corkscrew", "e-track-2", "wheel-1"):
        track = _torcs(name)
        assert track.closure_gap < 0.02, name
        assert abs(abs(math.degrees(track.total_turn)) - 360.0) < 1e-3, name
    assert _torcs("alpine-1").length == pytest.approx(6355.6, abs=0.5)


def test_find_and_list(installed: list) -> None:
    keys = [(category, name) for name, category, _ in installed]
    assert keys == sorted(keys)
    assert len({name for name, _, _ in installed}) == len(installed)
    assert find_torcs_track("road/g-track-1") == find_torcs_track("g-track-1")
    assert find_torcs_track("oval/g-track-1") is None
    assert find_torcs_track("no-such-track") is None


# --- synthetic files -----------------------------------------------------------------------

SYNTHETIC = """<?xml version="1.0" encoding="UTF-8"?>
<!DOCTYPE params SYSTEM "../../../../src/libs/tgf/params.dtd" [
<!ENTITY default-surfaces SYSTEM "../../../data/tracks/surfaces.xml">
]>
<params name="synthetic" type="param" mode="mw">
  <section name="Surfaces">
    &default-surfaces;
  </section>
  <section name="Header">
    <attstr name="name" val="Synthetic &amp; Small"/>
    <attstr name="category" val="dirt"/>
    <attnum name="version" val="4"/>
  </section>
  <section name="Main Track">
    <attnum name="width" unit="ft" val="40"/>
    <attnum name="profil steps length" val="5" unit="m"/>
    <section name="Track Segments">
      <section name="a">
        <attstr name="type" val="str"/>
        <attnum name="lg" unit="km" val="0.25"/>
        <section name="Right Side"><attnum name="width" val="4.0"/></section>
      </section>
      <section name="b">
        <attstr name="type" val="lft"/>
        <attnum name="radius" unit="m" val="50"/>
        <attnum name="arc" unit="deg" val="180"/>
      </section>
      <section name="not a segment">
        <attnum name="lg" val="999"/>
      </section>
      <section name="c">
        <attstr name="type" val="str"/>
        <attnum name="lg" unit="cm" val="25000"/>
        <attnum name="width" unit="m" val="11"/>
      </section>
      <section name="d">
        <attstr name="type" val="lft"/>
        <attnum name="radius" val="50"/>
        <attnum name="arc" val="3.141592653589793"/>
      </section>
    </section>
  </section>
</params>
"""


def _write(tmp_path: Path, text: str, name: str = "synthetic.xml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_synthetic_reads_exact_segments(tmp_path: Path) -> None:
    path = _write(tmp_path, SYNTHETIC)
    track = read_torcs_track(path)
    assert track.name == "synthetic"
    assert track.category == "dirt"
    assert track.source == str(path)
    assert track.width == pytest.approx(40 * 0.304801)
    assert track.segments == (
        Segment("str", length=250.0, name="a"),
        Segment("lft", radius=50.0, arc=math.pi, name="b"),
        Segment("str", length=250.0, width=11.0, name="c"),
        Segment("lft", radius=50.0, arc=math.pi, width=11.0, name="d"),
    )
    assert track.length == pytest.approx(500.0 + 100.0 * math.pi)
    assert track.closure_gap < 1e-9
    assert read_torcs_info(path).title == "Synthetic & Small"
    # A directory holding <name>/<name>.xml reads the same.
    track_dir = tmp_path / "synthetic-dir"
    track_dir.mkdir()
    _write(track_dir, SYNTHETIC, "synthetic-dir.xml")
    assert read_torcs_track(track_dir).segments == track.segments


def test_heights_chain_from_z_start_z_end_and_grade(tmp_path: Path) -> None:
    """Each segment's grade is its height change over its length: ``grade`` in percent from
    where the previous one ended, ``z end`` (or the mean of its sides) from ``z start``, and a
    segment with neither stays level."""
    body = """
      <section name="up"><attstr name="type" val="str"/><attnum name="lg" val="200"/>
        <attnum name="grade" unit="%" val="5"/></section>
      <section name="flat"><attstr name="type" val="lft"/><attnum name="radius" val="50"/>
        <attnum name="arc" unit="deg" val="180"/></section>
      <section name="down"><attstr name="type" val="str"/><attnum name="lg" val="100"/>
        <attnum name="z end left" val="2"/><attnum name="z end right" val="4"/></section>
      <section name="rest"><attstr name="type" val="lft"/><attnum name="radius" val="50"/>
        <attnum name="arc" unit="deg" val="90"/><attnum name="z start" val="3"/>
        <attnum name="z end" val="0"/></section>
      <section name="last"><attstr name="type" val="str"/><attnum name="lg" val="100"/></section>
    """
    track = read_torcs_track(_segments_file(tmp_path, body))
    grades = [seg.grade for seg in track.segments]
    assert grades == pytest.approx([0.05, 0.0, (3.0 - 10.0) / 100.0, -3.0 / (25.0 * math.pi), 0.0])
    # The table carries each piece's grade for the simulator.
    assert list(track.table[:, GRADE]) == pytest.approx(grades)
    steep = '<section name="x"><attstr name="type" val="str"/><attnum name="lg" val="10"/>'
    with pytest.raises(TrackError, match="grade >= 100 %"):
        read_torcs_track(
            _segments_file(tmp_path, steep + '<attnum name="z end" val="12"/></section>')
        )


def _spiral_file(tmp_path: Path, extra: str) -> Path:
    return _write(
        tmp_path,
        f"""<params name="s"><section name="Main Track"><section name="Track Segments">
        <section name="sp"><attstr name="type" val="lft"/>
          <attnum name="radius" unit="m" val="100"/><attnum name="end radius" unit="m" val="50"/>
          <attnum name="arc" unit="deg" val="90"/>{extra}</section>
        </section></section></params>""",
    )


def test_spiral_is_laid_out_as_torcs_steps(tmp_path: Path) -> None:
    track = read_torcs_track(_spiral_file(tmp_path, '<attnum name="profil steps" val="3"/>'))
    radii = [seg.radius for seg in track.segments]
    assert radii == pytest.approx([100.0, 75.0, 50.0])
    assert sum(seg.arc for seg in track.segments) == pytest.approx(math.pi / 2)
    # Equal-length steps whose arcs add up to the arc: length = arc * harmonic mean of radii.
    lengths = [seg.centre_length for seg in track.segments]
    assert lengths == pytest.approx([lengths[0]] * 3)
    assert track.length == pytest.approx(math.pi / 2 * 3 / (1 / 100 + 1 / 75 + 1 / 50))
    assert all(seg.name == "sp" for seg in track.segments)


def test_spiral_steps_from_step_length(tmp_path: Path) -> None:
    # Nominal length 75 m * pi / 2 = 117.8 m; steps of 10 m: int(11.78) + 1 = 12 steps.
    path = _spiral_file(tmp_path, '<attnum name="profil steps length" unit="m" val="10"/>')
    track = read_torcs_track(path)
    assert len(track.segments) == 12
    assert track.segments[0].radius == pytest.approx(100.0)
    assert track.segments[-1].radius == pytest.approx(50.0)


def test_one_step_spiral_turns_like_torcs(tmp_path: Path) -> None:
    # One step: TORCS draws radius 100 over the nominal length 75 * pi / 2 m: 67.5 degrees.
    track = read_torcs_track(_spiral_file(tmp_path, '<attstr name="profil" val="linear"/>'))
    (seg,) = track.segments
    assert seg.radius == 100.0
    assert math.degrees(seg.arc) == pytest.approx(67.5)
    assert track.length == pytest.approx(75.0 * math.pi / 2)


def test_unit_conversion() -> None:
    assert unit_to_si(1.0, "ft") == pytest.approx(0.304801)
    assert unit_to_si(180.0, "deg") == pytest.approx(math.pi)
    assert unit_to_si(2.0, "km") == 2000.0
    assert unit_to_si(5.0, "%") == pytest.approx(0.05)
    assert unit_to_si(3.0, None) == 3.0
    assert unit_to_si(1.0, "lbf/in") == pytest.approx(0.45359237 * 9.80665 / 0.0254)
    with pytest.raises(TrackError, match="unknown unit"):
        unit_to_si(1.0, "furlong")


def _segments_file(tmp_path: Path, body: str) -> Path:
    return _write(
        tmp_path,
        f"""<params name="bad"><section name="Main Track"><section name="Track Segments">
        {body}</section></section></params>""",
        "bad.xml",
    )


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ('<section name="x"><attstr name="type" val="zig"/></section>', "unknown type 'zig'"),
        (
            '<section name="x"><attstr name="type" val="lft"/>'
            '<attnum name="radius" val="-5"/><attnum name="arc" unit="deg" val="90"/></section>',
            "radius must be > 0",
        ),
        (
            '<section name="x"><attstr name="type" val="rgt"/>'
            '<attnum name="radius" val="50"/></section>',
            "without 'arc'",
        ),
        (
            '<section name="x"><attstr name="type" val="rgt"/>'
            '<attnum name="arc" unit="deg" val="50"/></section>',
            "without 'radius'",
        ),
        ('<section name="x"><attstr name="type" val="str"/></section>', "without 'lg'"),
        (
            '<section name="x"><attstr name="type" val="str"/>'
            '<attnum name="lg" val="ten"/></section>',
            "not a number",
        ),
        (
            '<section name="x"><attstr name="type" val="str"/>'
            '<attnum name="lg" unit="deg" val="10"/></section>',
            "has unit 'deg'",
        ),
        (
            '<section name="x"><attstr name="type" val="str"/>'
            '<attnum name="lg" unit="parsec" val="10"/></section>',
            "has unit 'parsec'",
        ),
        (
            '<section name="x"><attstr name="type" val="lft"/><attnum name="radius" val="50"/>'
            '<attnum name="end radius" val="40"/><attnum name="arc" unit="deg" val="50"/>'
            '<attnum name="profil steps" val="0"/></section>',
            "'profil steps' must be >= 1",
        ),
        ("", "holds no segments"),
    ],
)
def test_bad_segments_raise(tmp_path: Path, body: str, message: str) -> None:
    path = _segments_file(tmp_path, body)
    with pytest.raises(TrackError, match=message) as err:
        read_torcs_track(path)
    assert str(path) in str(err.value)


def test_bad_files_raise(tmp_path: Path) -> None:
    missing = tmp_path / "missing.xml"
    with pytest.raises(TrackError, match="no such file") as err:
        read_torcs_track(missing)
    assert str(missing) in str(err.value)
    garbage = _write(tmp_path, "this is <not xml", "garbage.xml")
    with pytest.raises(TrackError, match="not a well-formed XML file"):
        read_torcs_track(garbage)
    html = _write(tmp_path, "<html><body/></html>", "page.xml")
    with pytest.raises(TrackError, match="expected <params>"):
        read_torcs_track(html)
    no_main = _write(tmp_path, '<params><section name="Header"/></params>', "nomain.xml")
    with pytest.raises(TrackError, match="no 'Main Track' section"):
        read_torcs_track(no_main)
    no_segments = _write(
        tmp_path,
        '<params><section name="Main Track"><attnum name="width" val="9"/></section></params>',
        "noseg.xml",
    )
    with pytest.raises(TrackError, match="no 'Track Segments' section") as err:
        read_torcs_track(no_segments)
    assert "noseg.xml" in str(err.value)


def test_data_dir_override(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    track_dir = tmp_path / "tracks" / "road" / "synthetic"
    track_dir.mkdir(parents=True)
    path = _write(track_dir, SYNTHETIC)
    monkeypatch.setenv(TORCS_DATA_ENV, str(tmp_path))
    assert torcs_data_dirs() == [tmp_path]
    assert list_torcs_tracks() == [("synthetic", "road", path)]
    assert find_torcs_track("synthetic") == path
    assert find_torcs_track("road/synthetic") == path
    assert find_torcs_track("g-track-1") is None
    monkeypatch.setenv(TORCS_DATA_ENV, str(tmp_path / "nowhere"))
    assert torcs_data_dirs() == []
    assert list_torcs_tracks() == []
