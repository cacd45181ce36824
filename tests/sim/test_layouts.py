"""Built-in layouts, procedural circuits, track look-up and track pictures."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from kerb.sim.layouts import (
    BUILTIN,
    CLEARANCE_MARGIN,
    builtin_names,
    builtin_track,
    describe,
    fillet_polygon,
    min_clearance,
    polygon_circuit,
    procedural_track,
    resolve_track,
    validate_circuit,
)
from kerb.sim.torcs_xml import TORCS_DATA_ENV, find_torcs_track
from kerb.sim.track import Segment, Track, TrackError
from kerb.viz.track_plot import plot_track

SMALL_XML = """<?xml version="1.0"?>
<!DOCTYPE params SYSTEM "params.dtd" [<!ENTITY default-surfaces SYSTEM "surfaces.xml">]>
<params name="loop"><section name="Header"><attstr name="category" val="road"/></section>
<section name="Main Track"><attnum name="width" unit="m" val="12"/>
<section name="Track Segments">
<section name="s1"><attstr name="type" val="str"/><attnum name="lg" unit="m" val="300"/></section>
<section name="t1"><attstr name="type" val="lft"/><attnum name="radius" unit="m" val="60"/>
<attnum name="arc" unit="deg" val="180"/></section>
<section name="s2"><attstr name="type" val="str"/><attnum name="lg" unit="m" val="300"/></section>
<section name="t2"><attstr name="type" val="lft"/><attnum name="radius" unit="m" val="60"/>
<attnum name="arc" unit="deg" val="180"/></section>
</section></section>&default-surfaces;</params>
"""


def _signature(track: Track) -> tuple:
    return tuple(
        (s.kind, round(s.length, 9), round(s.radius, 9), round(s.arc, 12)) for s in track.segments
    )


# --- built-in layouts ----------------------------------------------------------------------


def test_builtin_catalogue() -> None:
    names = builtin_names()
    assert len(names) >= 6
    assert {"oval", "training", "test"} <= set(names)
    assert list(BUILTIN) == names
    for name in names:
        assert describe(name).strip()
        assert BUILTIN[name]() is builtin_track(name)  # cached
    with pytest.raises(TrackError, match="built-ins: oval"):
        describe("nope")


@pytest.mark.parametrize("name", builtin_names())
def test_builtin_is_a_valid_circuit(name: str) -> None:
    track = builtin_track(name)
    validate_circuit(track)  # closed, +-360 degrees, radii >= 15 m, no self-intersection
    assert track.name == name
    assert track.closure_gap < 0.01
    assert abs(abs(track.total_turn) - 2.0 * math.pi) < 1e-9
    assert 10.0 <= track.width <= 15.0
    assert 1000.0 <= track.length <= 4000.0
    assert min(s.radius for s in track.segments if s.kind != "str") >= 15.0


def test_training_and_test_differ() -> None:
    training, test = builtin_track("training"), builtin_track("test")
    assert _signature(training) != _signature(test)
    assert abs(training.length - test.length) > 1.0
    assert training.total_turn > 0.0 > test.total_turn  # anticlockwise / clockwise
    for track in (training, test):
        kinds = {s.kind for s in track.segments}
        assert {"lft", "rgt"} <= kinds


def test_fillets_must_fit() -> None:
    square = [(0, 0), (100, 0), (100, 100), (0, 100)]
    segments = fillet_polygon(square, [20, 20, 20, 20])
    track = Track("square", segments, 10.0)
    assert track.closure_gap < 1e-9
    assert track.length == pytest.approx(4 * 60.0 + 2 * math.pi * 20.0)
    with pytest.raises(TrackError, match="do not fit edge"):
        fillet_polygon(square, [20, 90, 20, 20])
    with pytest.raises(TrackError, match="folds back"):
        fillet_polygon([(0, 0), (100, 0), (50, 0)], [10, 10, 10])


def test_validate_reports_problems() -> None:
    open_track = Track("open", [Segment("str", length=100.0), Segment("lft", radius=50, arc=3)])
    with pytest.raises(TrackError, match="not closed"):
        validate_circuit(open_track)
    tight = polygon_circuit("tight", [(0, 0), (200, 0), (200, 200), (0, 200)], [10] * 4, 10.0)
    with pytest.raises(TrackError, match="radius 10.00 m < 15"):
        validate_circuit(tight)
    # Two straights 15 m apart with a 12 m road: edges 3 m apart, not more than the margin.
    narrow = polygon_circuit("narrow", [(0, 0), (400, 0), (400, 15), (0, 15)], [7.5] * 4, 12.0)
    with pytest.raises(TrackError, match="too close to itself"):
        validate_circuit(narrow, min_radius=5.0)
    validate_circuit(narrow, min_radius=5.0, margin=2.5)
    # A figure eight closes but turns by 0 degrees.
    eight = polygon_circuit(
        "eight", [(0, 0), (300, 300), (300, 0), (0, 300)], [40] * 4, 10.0, start_fraction=0.2
    )
    with pytest.raises(TrackError, match="turns by"):
        validate_circuit(eight)


# --- procedural circuits -------------------------------------------------------------------


def test_procedural_tracks_are_valid_and_deterministic() -> None:
    signatures = set()
    directions = set()
    for seed in range(30):
        track = procedural_track(seed)
        validate_circuit(track)
        assert track.width == 12.0
        assert 1000.0 <= track.length <= 4000.0
        assert track.closure_gap < 0.01
        again = procedural_track(seed)
        assert again.segments == track.segments
        signatures.add(_signature(track))
        directions.add(track.total_turn > 0.0)
    assert len(signatures) == 30
    assert directions == {True, False}


def test_procedural_options() -> None:
    wide = procedural_track(7, width=15.0, corners=8)
    validate_circuit(wide)
    assert wide.width == 15.0
    assert wide.name == "random-7"
    assert sum(1 for s in wide.segments if s.kind != "str") <= 8
    with pytest.raises(TrackError, match="width"):
        procedural_track(0, width=-1.0)


# --- resolve_track -------------------------------------------------------------------------


def test_resolve_builtin_and_random() -> None:
    assert resolve_track("training") is builtin_track("training")
    assert Track.load("oval") is builtin_track("oval")
    assert resolve_track("random", seed=3).segments == procedural_track(3).segments
    assert resolve_track("random").segments == procedural_track(0).segments  # seed None -> 0
    assert resolve_track("random:5").segments == procedural_track(5).segments
    assert resolve_track("random", seed=4) is resolve_track("random", seed=4)  # cached
    assert Track.procedural(2).segments == procedural_track(2).segments
    with pytest.raises(TrackError, match="random:<integer seed>"):
        resolve_track("random:x")


def test_resolve_xml_paths(tmp_path: Path) -> None:
    path = tmp_path / "loop.xml"
    path.write_text(SMALL_XML, encoding="utf-8")
    by_str = resolve_track(str(path))
    by_path = resolve_track(path)
    assert by_str.segments == by_path.segments
    assert by_str.name == "loop"
    assert by_str.length == pytest.approx(600.0 + 120.0 * math.pi)
    assert Track.from_torcs_xml(path).segments == by_str.segments
    other = tmp_path / "loop-file"  # an existing file without the .xml suffix
    other.write_text(SMALL_XML, encoding="utf-8")
    assert resolve_track(str(other)).segments == by_str.segments
    with pytest.raises(TrackError, match="no such file"):
        resolve_track(str(tmp_path / "absent.xml"))


def test_resolve_installed_torcs_name(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(TORCS_DATA_ENV, raising=False)
    if find_torcs_track("g-track-1") is None:
        pytest.skip("torcs-data is not installed")
    track = resolve_track("g-track-1")
    assert track.name == "g-track-1"
    assert abs(track.length - 2057.6) < 0.5
    assert resolve_track("road/g-track-1") is track


def test_resolve_unknown_names(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(TORCS_DATA_ENV, str(tmp_path / "nowhere"))
    with pytest.raises(TrackError) as err:
        resolve_track("monza")
    message = str(err.value)
    assert "'monza'" in message
    for name in builtin_names():
        assert name in message
    assert "no torcs-data found" in message
    (tmp_path / "data" / "tracks").mkdir(parents=True)
    monkeypatch.setenv(TORCS_DATA_ENV, str(tmp_path / "data"))
    with pytest.raises(TrackError, match="not a track of the installed torcs-data in"):
        resolve_track("monza")


# --- plot_track ----------------------------------------------------------------------------


def test_plot_track_writes_png(tmp_path: Path) -> None:
    track = builtin_track("training")
    out = plot_track(track, tmp_path / "track.png")
    assert out == tmp_path / "track.png"
    with Image.open(out) as img:
        img.load()
        assert img.format == "PNG"
        assert img.size == (800, 800)
    s = np.linspace(0.0, track.length, 400, endpoint=False)
    x, y, _ = track.pose(s, 1.5 * np.sin(s / 50.0))
    traj = np.stack([x, y], axis=1)
    speeds = 20.0 + 10.0 * np.cos(s / 200.0)
    out2 = plot_track(
        track, tmp_path / "sub" / "lap.png", trajectory=traj, speeds=speeds, title="a lap"
    )
    with Image.open(out2) as img:
        img.load()
        assert img.size == (800, 800)
        assert out2.stat().st_size > 10_000
    # Written atomically: no temporary files are left behind.
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["lap.png", "track.png"]
    with pytest.raises(ValueError, match=r"\(M, 2\)"):
        plot_track(track, tmp_path / "bad.png", trajectory=np.zeros((5, 3)))
    assert not (tmp_path / "bad.png").exists()


def _brute_force_clearance(track: Track, margin: float = CLEARANCE_MARGIN) -> float:
    n = max(8, int(math.ceil(track.length)))
    s = np.linspace(0.0, track.length, n, endpoint=False)
    x, y, _ = track.pose(s)
    w = track.width_at(s)
    d = np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :])
    ds = np.abs(s[:, None] - s[None, :])
    near = np.minimum(ds, track.length - ds) < 0.5 * math.pi * (w.max() + margin)
    return float(np.where(near, np.inf, d - np.maximum(w[:, None], w[None, :])).min())


def test_min_clearance_is_the_minimum_over_every_pair_of_points() -> None:
    """The k-d tree search gives the all-pairs minimum, for a pass at 3 m and a far one."""
    narrow = polygon_circuit("narrow", [(0, 0), (400, 0), (400, 15), (0, 15)], [7.5] * 4, 12.0)
    assert min_clearance(narrow) == pytest.approx(_brute_force_clearance(narrow), abs=1e-9)
    assert min_clearance(narrow) == pytest.approx(3.0, abs=0.05)
    for seed in (0, 5):
        track = procedural_track(seed)
        assert min_clearance(track) == pytest.approx(_brute_force_clearance(track), abs=1e-9)
