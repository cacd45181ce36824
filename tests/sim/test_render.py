"""Renderers against geometry: egocentric images, batches, the top-down scene, GIF writing."""

from __future__ import annotations

import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from kerb.sim import render as R
from kerb.sim.track import WIDTH, Segment, Track, locate_global
from kerb.sim.track import oval as make_oval

CAR_L = 4.5
CAR_W = 1.8
NO_CARS = np.zeros(0)


@pytest.fixture(scope="module")
def oval() -> Track:
    return make_oval(200.0, 50.0, 12.0)


@pytest.fixture(scope="module")
def twisty() -> Track:
    """Closed by point symmetry: chicanes on the straights, spiral (clothoid-like) half turns."""
    half = [
        Segment("str", 60),
        Segment("lft", radius=40, arc=0.4),
        Segment("rgt", radius=40, arc=0.8),
        Segment("lft", radius=40, arc=0.4),
        Segment("str", 60),
        Segment("lft", radius=30, arc=math.pi / 2, end_radius=60),
        Segment("lft", radius=60, arc=math.pi / 2, end_radius=30),
    ]
    return Track("twisty", half + half, width=12.0)


def rgb(colour: tuple[int, int, int]) -> np.ndarray:
    return np.array(colour, dtype=np.uint8)


def is_colour(img: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    return np.all(img == rgb(colour), axis=-1)


def pixel_centres(view: R.EgoView) -> tuple[np.ndarray, np.ndarray]:
    """(forward, left) [m] of every pixel centre relative to the ego, (H, W) each."""
    r, c = np.mgrid[0 : view.height_px, 0 : view.width_px]
    fwd = view.ahead_m - (r + 0.5) * view.m_per_row
    left = view.side_m - (c + 0.5) * view.m_per_col
    return fwd, left


def ego_image(
    track: Track,
    s: float,
    t: float,
    dyaw: float = 0.0,
    view: R.EgoView | None = None,
    cars: tuple[np.ndarray, np.ndarray, np.ndarray] = (NO_CARS, NO_CARS, NO_CARS),
) -> np.ndarray:
    view = view or R.EgoView()
    x, y, h = track.pose(s, t)
    out = view.allocate()
    R.render_ego(
        track.table, 0, float(x), float(y), float(h) + dyaw, *cars, view, CAR_L, CAR_W, out
    )
    return out


# --- egocentric view -----------------------------------------------------------------------


def test_view_geometry() -> None:
    v = R.EgoView()
    assert v.m_per_row == pytest.approx(0.75)
    assert v.m_per_col == pytest.approx(0.5)
    row, col = v.ego_pixel
    assert row == pytest.approx(40.0 / 0.75 - 0.5)
    assert col == pytest.approx(31.5)
    assert v.params.dtype == np.float64 and not v.params.flags.writeable
    assert v.allocate().shape == (64, 64, 3) and v.allocate(5).shape == (5, 64, 64, 3)
    with pytest.raises(ValueError):
        R.EgoView(side_m=0.0)


@pytest.mark.parametrize("t_ego", [0.0, 3.0, -4.5])
def test_straight_road_columns(oval: Track, t_ego: float) -> None:
    view = R.EgoView()
    img = ego_image(oval, 100.0, t_ego)  # the 200 m straight: s in [92, 140] is in view
    _, left = pixel_centres(view)
    # The centreline is t_ego to the ego's right; the road is |left + t_ego| < 6 m.
    expected = np.abs(left[0] + t_ego) < 6.0
    n_road = round(12.0 / view.m_per_col)
    assert expected.sum() == n_road
    on_track = ~is_colour(img, R.OFFROAD_RGB)
    for r in range(view.height_px):
        np.testing.assert_array_equal(on_track[r], expected, err_msg=f"row {r}")
    cols = np.flatnonzero(expected)
    kerb_cols = np.r_[cols[:2], cols[-2:]]  # 1 m of kerb at 0.5 m/px each side
    ego = is_colour(img, R.EGO_RGB)  # at t = -4.5 the car's right side is on the kerb
    kerb = is_colour(img, R.KERB_RED_RGB) | is_colour(img, R.KERB_WHITE_RGB)
    assert (kerb | ego)[:, kerb_cols].all()
    assert not kerb[:, cols[2:-2]].any()
    road = is_colour(img, R.ROAD_RGB) | ego
    assert road[:, cols[2]].all() and road[:, cols[-3]].all()
    if t_ego == 0.0:
        # Symmetric about the image centre line.
        np.testing.assert_array_equal(on_track, on_track[:, ::-1])
    # The road shifts right by t_ego / (m/px) columns.
    centre = 0.5 * (cols[0] + cols[-1])
    assert centre == pytest.approx(31.5 + t_ego / view.m_per_col)


def test_kerb_stripes_follow_s(oval: Track) -> None:
    view = R.EgoView()
    s_ego = 100.0
    img = ego_image(oval, s_ego, 0.0)
    fwd, _ = pixel_centres(view)
    s = s_ego + fwd[:, 0]
    red = np.floor(s / 3.0) % 2 == 0
    clear = np.abs(s / 3.0 - np.round(s / 3.0)) > 1e-6
    kerb_col = 20  # left edge column for t = 0
    col_red = is_colour(img[:, kerb_col], R.KERB_RED_RGB)
    np.testing.assert_array_equal(col_red[clear], red[clear])
    assert col_red.any() and (~col_red).any()


def test_yawed_ego_sees_slanted_edges(oval: Track) -> None:
    view = R.EgoView()
    d = 0.2  # ego yawed left of the track: the road leans to the right going up
    img = ego_image(oval, 100.0, 0.0, dyaw=d)
    fwd, _ = pixel_centres(view)
    on_track = ~is_colour(img, R.OFFROAD_RGB)
    rows = [r for r in range(view.height_px) if on_track[r].any()]
    first = np.array([np.flatnonzero(on_track[r])[0] for r in rows], dtype=float)
    last = np.array([np.flatnonzero(on_track[r])[-1] for r in rows], dtype=float)
    # Track offset of an ego-frame point: t = fwd sin d + left cos d; edges at t = +-6.
    f = fwd[rows, 0]
    left_edge = (6.0 - f * math.sin(d)) / math.cos(d)
    right_edge = (-6.0 - f * math.sin(d)) / math.cos(d)
    col_left = (view.side_m - left_edge) / view.m_per_col - 0.5
    col_right = (view.side_m - right_edge) / view.m_per_col - 0.5
    inside = (col_left > 0.5) & (col_right < view.width_px - 1.5)
    assert inside.sum() > 40
    assert np.abs(first[inside] - col_left[inside]).max() <= 1.0
    assert np.abs(last[inside] - col_right[inside]).max() <= 1.0
    slope = np.polyfit(np.asarray(rows, dtype=float)[inside], first[inside], 1)[0]
    expected = -math.tan(d) * view.m_per_row / view.m_per_col
    assert slope == pytest.approx(expected, rel=0.05)


def test_ego_drawn_at_fixed_pixel(oval: Track) -> None:
    view = R.EgoView()
    img = ego_image(oval, 100.0, 2.0, dyaw=0.3)
    fwd, left = pixel_centres(view)
    expected = (np.abs(fwd) <= CAR_L / 2) & (np.abs(left) <= CAR_W / 2)
    np.testing.assert_array_equal(is_colour(img, R.EGO_RGB), expected)


def test_car_ahead_in_same_lane(oval: Track) -> None:
    view = R.EgoView()
    cx, cy, ch = oval.pose(np.array([110.0]), np.array([-3.0]))
    img = ego_image(oval, 100.0, -3.0, cars=(cx, cy, ch))
    fwd, left = pixel_centres(view)
    expected = (np.abs(fwd - 10.0) <= CAR_L / 2) & (np.abs(left) <= CAR_W / 2)
    car = is_colour(img, R.CAR_RGB)
    np.testing.assert_array_equal(car, expected)
    rows = np.flatnonzero(car.any(axis=1))
    # 10 m ahead of the ego at 0.75 m/px: rows centred on (40 - 10) / 0.75 - 0.5 = 39.5.
    assert rows[0] == 37 and rows[-1] == 42


def test_groups_see_only_their_cars(oval: Track) -> None:
    view = R.EgoView()
    s = np.array([100.0, 110.0, 100.0, 120.0])
    t = np.array([-3.0, -3.0, 3.0, -3.0])
    x, y, yaw = oval.pose(s, t)
    group_start = np.array([0, 2, 4])
    egos = np.array([0, 2])
    out = view.allocate(2)
    R.render_ego_batch(
        oval.table, np.zeros(4, np.int64), x, y, yaw, group_start, egos, view, CAR_L, CAR_W, out
    )
    fwd, left = pixel_centres(view)
    car_a = is_colour(out[0], R.CAR_RGB)
    np.testing.assert_array_equal(
        car_a, (np.abs(fwd - 10.0) <= CAR_L / 2) & (np.abs(left) <= CAR_W / 2)
    )
    # Ego B (t = +3) sees car 3 at 20 m ahead, 6 m to its right, and not car 1 or ego A.
    car_b = is_colour(out[1], R.CAR_RGB)
    np.testing.assert_array_equal(
        car_b, (np.abs(fwd - 20.0) <= CAR_L / 2) & (np.abs(left + 6.0) <= CAR_W / 2)
    )


@pytest.mark.parametrize("t_off", [-100.0, 50.0, 1.0e6])
def test_far_off_track_is_all_offroad(oval: Track, t_off: float) -> None:
    view = R.EgoView()
    x, y, h = oval.pose(100.0, 0.0)
    out = view.allocate()
    ex = float(x) - t_off * math.sin(float(h))
    ey = float(y) + t_off * math.cos(float(h))
    if t_off == 50.0:  # the middle of the oval's infield, 44 m from either straight's edge
        assert abs(locate_global(oval.table, ex, ey)[2]) > 40.0
    R.render_ego(oval.table, 0, ex, ey, 1.0, NO_CARS, NO_CARS, NO_CARS, view, CAR_L, CAR_W, out)
    ego = is_colour(out, R.EGO_RGB)
    assert is_colour(out, R.OFFROAD_RGB)[~ego].all()
    assert ego.sum() > 0


def test_matches_locate_global(twisty: Track) -> None:
    """Road pixels are exactly those with |t| < WIDTH / 2 by a search over every piece."""
    view = R.EgoView(48, 48, 30.0, 10.0, 20.0)
    rng = np.random.default_rng(3)
    fwd, left = pixel_centres(view)
    for _ in range(6):
        s = rng.uniform(0.0, twisty.length)
        x, y, h = twisty.pose(s, rng.uniform(-6.0, 6.0))
        yaw = float(h) + rng.uniform(-1.0, 1.0)
        out = view.allocate()
        R.render_ego(
            twisty.table, 0, float(x), float(y), yaw, NO_CARS, NO_CARS, NO_CARS, view, 0, 0, out
        )
        wx = x + fwd * math.cos(yaw) - left * math.sin(yaw)
        wy = y + fwd * math.sin(yaw) + left * math.cos(yaw)
        ref = np.zeros(fwd.shape, dtype=bool)
        for idx in np.ndindex(fwd.shape):
            p, _, t = locate_global(twisty.table, wx[idx], wy[idx])
            ref[idx] = abs(t) < twisty.table[p, WIDTH] / 2.0
        np.testing.assert_array_equal(~is_colour(out, R.OFFROAD_RGB), ref)


def test_hairpin_shows_both_roads() -> None:
    """A returning road in view is drawn even where the ego's own piece still spans the pixel."""
    hairpin = Track(
        "hairpin",
        [
            Segment("str", 100),
            Segment("lft", radius=12, arc=math.pi),
            Segment("str", 100),
            Segment("lft", radius=12, arc=math.pi),
        ],
        width=12.0,
    )
    view = R.EgoView(64, 128, 40.0, 8.0, 32.0)
    img = ego_image(hairpin, 50.0, 0.0, view=view)
    _, left = pixel_centres(view)
    # Own road |left| < 6; the other straight, 24 m to the left, 18 < left < 30.
    expected = (np.abs(left[0]) < 6.0) | (np.abs(left[0] - 24.0) < 6.0)
    on_track = ~is_colour(img, R.OFFROAD_RGB)
    for r in range(view.height_px):
        np.testing.assert_array_equal(on_track[r], expected, err_msg=f"row {r}")


def test_batch_equals_single_and_serial_equals_parallel(twisty: Track) -> None:
    view = R.EgoView()
    rng = np.random.default_rng(7)
    n_groups, per = 6, 4
    n = n_groups * per
    x, y, yaw = twisty.pose(rng.uniform(0.0, 150.0, n), rng.uniform(-5.0, 5.0, n))
    yaw = yaw + rng.uniform(-0.3, 0.3, n)
    # Cars of a group close together so they see each other.
    for g in range(n_groups):
        sl = slice(g * per, (g + 1) * per)
        s = rng.uniform(0.0, twisty.length) + np.arange(per) * 8.0
        x[sl], y[sl], yaw[sl] = twisty.pose(s, rng.uniform(-4.0, 4.0, per))
    group_start = np.arange(0, n + 1, per)
    egos = np.arange(n)
    pieces = np.zeros(n, np.int64)
    par = view.allocate(n)
    ser = view.allocate(n)
    R.render_ego_batch(twisty.table, pieces, x, y, yaw, group_start, egos, view, CAR_L, CAR_W, par)
    R.render_ego_batch(
        twisty.table, pieces, x, y, yaw, group_start, egos, view, CAR_L, CAR_W, ser, parallel=False
    )
    np.testing.assert_array_equal(par, ser)
    # Strided columns of a state array, as the simulator holds them, give the same images.
    state = np.stack([x, y, yaw, x], axis=1)
    strided = view.allocate(n)
    R.render_ego_batch(
        twisty.table, pieces, state[:, 0], state[:, 1], state[:, 2], group_start, egos, view,
        CAR_L, CAR_W, strided,
    )  # fmt: skip
    np.testing.assert_array_equal(strided, par)
    seen_cars = 0
    for e in range(n):
        g = e // per
        others = [j for j in range(g * per, (g + 1) * per) if j != e]
        single = view.allocate()
        R.render_ego(
            twisty.table, 0, x[e], y[e], yaw[e], x[others], y[others], yaw[others], view,
            CAR_L, CAR_W, single,
        )  # fmt: skip
        np.testing.assert_array_equal(par[e], single)
        seen_cars += is_colour(single, R.CAR_RGB).any()
    assert seen_cars > n // 2


def test_bad_shapes_raise(oval: Track) -> None:
    view = R.EgoView()
    with pytest.raises(ValueError):
        R.render_ego(
            oval.table, 0, 0.0, 0.0, 0.0, NO_CARS, NO_CARS, NO_CARS, view, CAR_L, CAR_W,
            np.zeros((32, 64, 3), np.uint8),
        )  # fmt: skip
    with pytest.raises(ValueError):
        R.render_ego_batch(
            oval.table, np.zeros(2, np.int64), np.zeros(2), np.zeros(2), np.zeros(2),
            np.array([0, 2]), np.array([0, 1]), view, CAR_L, CAR_W, view.allocate(1),
        )  # fmt: skip


def test_render_chase(oval: Track) -> None:
    x, y, yaw = oval.pose(np.array([100.0, 130.0]), np.array([-3.0, 3.0]))
    img = R.render_chase(oval.table, None, x, y, yaw, np.array([0, 2]), 0, CAR_L, CAR_W)
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8
    assert is_colour(img, R.EGO_RGB).sum() > 0 and is_colour(img, R.CAR_RGB).sum() > 0
    row, col = R.CHASE_VIEW.ego_pixel
    assert is_colour(img[round(row), round(col)], R.EGO_RGB)


# --- scene -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene(oval: Track) -> R.SceneRenderer:
    return R.SceneRenderer(oval, width_px=512, height_px=512, margin_m=20.0)


def test_scene_background(oval: Track, scene: R.SceneRenderer) -> None:
    bg = scene.background
    assert bg.shape == (512, 512, 3) and bg.dtype == np.uint8 and not bg.flags.writeable
    xmin, ymin, xmax, ymax = oval.bounds(20.0)
    assert scene.m_per_px == pytest.approx(max(xmax - xmin, ymax - ymin) / 512)
    s = np.linspace(10.0, oval.length - 10.0, 40)
    for t in (0.0, 2.5, -2.5):
        row, col = scene.world_to_pixel(*oval.pose(s, t)[:2])
        px = bg[np.round(row).astype(int), np.round(col).astype(int)]
        assert np.all(px == rgb(R.ROAD_RGB)), t
    # Infield and corners are grass; the start line crosses the road at x in [0, 2) m.
    row, col = scene.world_to_pixel(np.array([100.0, xmin + 1.0]), np.array([50.0, ymin + 1.0]))
    assert np.all(bg[np.round(row).astype(int), np.round(col).astype(int)] == rgb(R.OFFROAD_RGB))
    row, col = scene.world_to_pixel(1.0, 0.0)
    assert np.all(bg[round(float(row)), round(float(col))] == rgb(R.START_LINE_RGB))


def test_scene_draw_car(scene: R.SceneRenderer) -> None:
    colour = np.array([[10, 200, 30]], dtype=np.uint8)
    frame = scene.draw(np.array([100.0]), np.array([0.0]), np.array([0.3]), colour, min_car_px=0.0)
    assert frame.shape == (512, 512, 3) and frame.dtype == np.uint8 and frame.flags.writeable
    r, c = np.mgrid[0:512, 0:512]
    wx = scene.centre[0] + (c - 255.5) * scene.m_per_px
    wy = scene.centre[1] - (r - 255.5) * scene.m_per_px
    dx, dy = wx - 100.0, wy - 0.0
    lx = dx * math.cos(0.3) + dy * math.sin(0.3)
    ly = -dx * math.sin(0.3) + dy * math.cos(0.3)
    expected = (np.abs(lx) <= CAR_L / 2) & (np.abs(ly) <= CAR_W / 2)
    nose = (colour[0] * R.NOSE_SHADE).astype(np.uint8)
    drawn = np.all(frame == colour[0], axis=-1) | np.all(frame == nose, axis=-1)
    np.testing.assert_array_equal(drawn, expected)
    assert expected.sum() >= 10
    changed = np.any(frame != scene.background, axis=-1)
    np.testing.assert_array_equal(changed, expected)


def test_scene_trail_and_default_colours(oval: Track, scene: R.SceneRenderer) -> None:
    trail = oval.centreline(4.0)[:40]
    xs, ys, hs = oval.pose(np.array([50.0, 300.0]), np.array([0.0, 3.0]))
    frame = scene.draw(xs, ys, hs, trail=trail)
    assert is_colour(frame, R.TRAIL_RGB).sum() > 100
    assert is_colour(frame, R.EGO_RGB).any() and is_colour(frame, R.CAR_RGB).any()
    with pytest.raises(ValueError):
        scene.draw(xs, ys, hs, colors=np.zeros((3, 3), np.uint8))


# --- GIF -----------------------------------------------------------------------------------------


def _frames(n: int, size: int = 32) -> list[np.ndarray]:
    frames = []
    for i in range(n):
        f = np.zeros((size, size, 3), np.uint8)
        f[..., 0] = (i * 37) % 256
        f[: (i % size) + 1, :, 1] = 200
        frames.append(f)
    return frames


def test_write_gif_roundtrip(tmp_path: Path) -> None:
    frames = _frames(6)
    path = R.write_gif(frames, tmp_path / "a.gif", fps=25)
    back = iio.imread(path, index=None)
    assert back.shape == (6, 32, 32, 3)
    np.testing.assert_allclose(back.astype(int), np.stack(frames).astype(int), atol=8)
    assert iio.immeta(path)["duration"] == 40
    assert [p.name for p in tmp_path.iterdir()] == ["a.gif"]


def test_write_gif_subsamples_and_shrinks(tmp_path: Path) -> None:
    path = R.write_gif(_frames(30, 64), tmp_path / "b.gif", fps=30, max_frames=10, max_side_px=32)
    back = iio.imread(path, index=None)
    assert back.shape == (10, 32, 32, 3)
    assert iio.immeta(path)["duration"] == 100  # every 3rd frame at 30 fps
    path = R.write_gif(_frames(16, 64), tmp_path / "c.gif", max_bytes=1)
    assert iio.imread(path, index=None).shape[0] == 1
    with pytest.raises(ValueError):
        R.write_gif([], tmp_path / "d.gif")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.gif", "c.gif"]


def test_closure_gap_has_round_caps() -> None:
    """Where the last piece misses the start line, both ends are capped by half discs: road is
    everything within WIDTH / 2 of the centreline polyline (checked against a dense sampling)."""
    gap_track = Track(
        "gap",
        [
            Segment("str", 200),
            Segment("lft", radius=50, arc=math.pi),
            Segment("str", 204),
            Segment("lft", radius=50, arc=math.pi),
        ],
        width=12.0,
    )
    assert gap_track.closure_gap == pytest.approx(4.0)
    view = R.EgoView(64, 64, 16.0, 16.0, 16.0)  # centred on the gap
    img = view.allocate()
    ex, ey = -2.0, 0.0  # the last arc ends at x = -4, 4 m short of the start line at x = 0
    R.render_ego(gap_track.table, 0, ex, ey, 0.0, NO_CARS, NO_CARS, NO_CARS, view, 0, 0, img)
    fwd, left = pixel_centres(view)
    wx, wy = ex + fwd, ey + left
    line = np.stack(gap_track.pose(np.arange(-40.0, 40.0, 0.02) % gap_track.length)[:2], axis=1)
    line = line[np.hypot(*(line - [ex, ey]).T) < 40.0]
    d = np.min(np.hypot(wx[..., None] - line[:, 0], wy[..., None] - line[:, 1]), axis=-1)
    on_track = ~is_colour(img, R.OFFROAD_RGB)
    clear = np.abs(d - 6.0) > 0.02
    np.testing.assert_array_equal(on_track[clear], (d < 6.0)[clear])
    in_gap = (wx > -4.0) & (wx < 0.0) & (np.abs(wy) < 6.0)  # no piece spans these points
    assert on_track[in_gap & (np.abs(wy) < 5.0)].all()
    assert not on_track[in_gap].all()  # notches between the two caps at the edges
