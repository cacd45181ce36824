"""The segment model against closed-form geometry."""

import math

import numpy as np
import pytest

from kerb.sim.track import Segment, Track, TrackError, locate
from kerb.sim.track import oval as make_oval

RAD = math.radians


def oval(width: float = 12.0) -> Track:
    return make_oval(200.0, 50.0, width)


def test_oval_length_and_closure() -> None:
    tr = oval()
    assert tr.length == pytest.approx(400.0 + 2 * math.pi * 50.0)
    assert tr.closure_gap < 1e-9
    assert math.degrees(tr.total_turn) == pytest.approx(360.0)


def test_pose_on_straight_and_arc_closed_form() -> None:
    tr = oval()
    x, y, h = tr.pose(np.array([100.0, 200.0 + 50.0 * math.pi / 2]), np.array([3.0, -2.0]))
    # On the first straight: heading +x, left offset is +y.
    assert (x[0], y[0], h[0]) == pytest.approx((100.0, 3.0, 0.0))
    # Quarter way round the first bend (centre (200, 50)): the point is at (250, 50),
    # heading +y; 2 m to the right of the centreline is 2 m further from the centre.
    assert (x[1], y[1], h[1]) == pytest.approx((252.0, 50.0, math.pi / 2))


def test_world_track_round_trip() -> None:
    tr = oval()
    rng = np.random.default_rng(0)
    s = rng.uniform(0, tr.length, 500)
    t = rng.uniform(-6, 6, 500)
    x, y, _ = tr.pose(s, t)
    s2, t2 = tr.to_track(x, y)
    ds = (s2 - s + tr.length / 2) % tr.length - tr.length / 2
    assert np.abs(ds).max() < 1e-9
    assert np.abs(t2 - t).max() < 1e-9


def test_locate_walks_from_a_hint() -> None:
    tr = oval()
    x, y, _ = tr.pose(np.array([300.0]), np.array([1.0]))
    piece, s, t = locate(tr.table, x[0], y[0], 0)
    assert piece == 1
    assert s == pytest.approx(300.0)
    assert t == pytest.approx(1.0)


def test_curvature_and_tangent() -> None:
    tr = Track("r", [Segment("rgt", radius=40.0, arc=2 * math.pi)], width=10.0)
    assert tr.curvature(10.0) == pytest.approx(-1 / 40)
    tangent = tr.tangent(np.array([0.0, 40.0 * math.pi / 2]))
    assert tangent[0] == pytest.approx([1.0, 0.0])
    assert tangent[1] == pytest.approx([0.0, -1.0], abs=1e-12)


def test_spiral_length_is_torcs_mean_radius() -> None:
    seg = Segment("lft", radius=50.0, end_radius=100.0, arc=math.pi / 2)
    tr = Track("spiral", [seg])
    assert tr.length == pytest.approx(math.pi / 2 * 75.0)
    assert seg.centre_length == pytest.approx(tr.length)
    # The curvature decreases along the spiral.
    k = tr.curvature(np.linspace(1, tr.length - 1, 10))
    assert np.all(np.diff(k) <= 0)


def test_g_track_1_from_segments_matches_torcs_length() -> None:
    d = RAD
    segs = [
        Segment("str", 15), Segment("str", 134.9929), Segment("str", 187.715), Segment("str", 15),
        Segment("lft", radius=100, arc=d(30)), Segment("str", 20),
        Segment("lft", radius=100, arc=d(90)), Segment("str", 10),
        Segment("rgt", radius=200, arc=d(90)), Segment("str", 25),
        Segment("lft", radius=60, arc=d(90)), Segment("str", 50),
        Segment("lft", radius=60, arc=d(125.676055)), Segment("lft", radius=60, arc=d(14.323944)),
        Segment("str", 50), Segment("rgt", radius=80, arc=d(40)), Segment("str", 58.8),
        Segment("str", 150), Segment("str", 150), Segment("str", 50),
        Segment("rgt", radius=100, arc=d(10)), Segment("str", 105), Segment("str", 15),
        Segment("lft", radius=70.012, arc=d(150)),
    ]  # fmt: skip
    tr = Track("g-track-1", segs)
    assert tr.length == pytest.approx(2057.6, abs=0.5)
    assert tr.closure_gap < 0.05


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"kind": "bend"}, "unknown type"),
        ({"kind": "str", "length": -1.0}, "length"),
        ({"kind": "lft", "radius": 0.0, "arc": 1.0}, "radius"),
        ({"kind": "rgt", "radius": 10.0, "arc": 0.0}, "arc"),
        ({"kind": "str", "length": 5.0, "width": 0.0}, "width"),
    ],
)
def test_bad_segments_are_named(kwargs: dict, message: str) -> None:
    with pytest.raises(TrackError, match=message):
        Segment(**kwargs)


def test_empty_track_is_an_error() -> None:
    with pytest.raises(TrackError, match="no segments"):
        Track("empty", [])


def test_track_module_imports_no_loader() -> None:
    """kerb.sim.track is pure geometry: the loaders (layouts, torcs_xml) import it, never the
    other way round, not even inside a function (it imports nothing of kerb.sim)."""
    import ast
    from pathlib import Path

    import kerb.sim.track as track_module

    tree = ast.parse(Path(track_module.__file__).read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add(node.module or "")
    assert not {m for m in imported if m == "kerb.sim" or m.startswith("kerb.sim.")}, imported
    # The classmethods still work: kerb.sim installed the loaders when it was imported.
    assert Track.load("oval").name == "oval"
    assert Track.procedural(5).segments == Track.load("random:5").segments
