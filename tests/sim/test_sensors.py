"""SCR rangefinders, focus, opponents and noise against geometry worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kerb.sim import sensors as sens
from kerb.sim.track import CX, CY, Segment, Track
from kerb.sim.track import oval as make_oval

MAX = 200.0
DEFAULT_DEG = np.arange(-90.0, 91.0, 10.0)


def straight() -> Track:
    """A 1000 m straight along +x from the origin, 10 m wide (left edge y = 5, right y = -5)."""
    return Track("straight", [Segment("str", 1000.0)], width=10.0)


def circle(radius: float = 50.0, width: float = 10.0) -> Track:
    """One left arc of 2 pi from the origin heading +x: centre (0, radius)."""
    return Track("circle", [Segment("lft", radius=radius, arc=2.0 * math.pi)], width=width)


def oval() -> Track:
    """200 m straights (y = 0 heading +x, y = 100 heading -x) joined by left half circles of
    radius 50 centred (200, 50) and (0, 50); 10 m wide."""
    return make_oval(200.0, 50.0, 10.0)


def one_ray(table: np.ndarray, x: float, y: float, yaw: float, client_deg: float,
            max_range: float = MAX, t: float = 0.0, piece: int = 0) -> float:  # fmt: skip
    out = np.empty((1, 1))
    sens.track_sensors_serial(
        table, np.array([piece]), np.array([x]), np.array([y]), np.array([yaw]),
        np.array([t]), sens.client_angles_to_rad([client_deg]), max_range, out,
    )  # fmt: skip
    return float(out[0, 0])


def ray_circle(px: float, py: float, h: float, cx: float, cy: float, radius: float) -> tuple:
    """(near, far) ray parameters where the ray meets the circle, or None."""
    qx, qy = px - cx, py - cy
    dx, dy = math.cos(h), math.sin(h)
    b = qx * dx + qy * dy
    disc = b * b - (qx * qx + qy * qy - radius * radius)
    if disc < 0.0:
        return None
    return -b - math.sqrt(disc), -b + math.sqrt(disc)


# --- straight road ---------------------------------------------------------------------------


def test_straight_left_right_ahead() -> None:
    tb = straight().table
    assert one_ray(tb, 500.0, 2.0, 0.0, -90.0) == pytest.approx(3.0, abs=1e-12)
    assert one_ray(tb, 500.0, 2.0, 0.0, 90.0) == pytest.approx(7.0, abs=1e-12)
    assert one_ray(tb, 500.0, 2.0, 0.0, 0.0) == MAX
    for a in (2.5, 10.0, 30.0, 45.0, 60.0, 89.0):
        assert one_ray(tb, 500.0, 2.0, 0.0, a) == pytest.approx(
            min(7.0 / math.sin(math.radians(a)), MAX), rel=1e-12
        )
        assert one_ray(tb, 500.0, 2.0, 0.0, -a) == pytest.approx(
            min(3.0 / math.sin(math.radians(a)), MAX), rel=1e-12
        )


def test_straight_yawed_car_matches_line_intersection() -> None:
    tb = straight().table
    yaw = math.radians(10.0)
    out = np.empty((1, 19))
    sens.track_sensors_serial(
        tb, np.array([0]), np.array([400.0]), np.array([2.0]), np.array([yaw]),
        np.array([0.4]), sens.client_angles_to_rad(DEFAULT_DEG), MAX, out,
    )  # fmt: skip
    for j, a in enumerate(DEFAULT_DEG):
        h = yaw - math.radians(a)
        sn = math.sin(h)
        expected = MAX  # parallel to the edges
        if sn > 1e-12:
            expected = (5.0 - 2.0) / sn  # the left edge y = 5
        elif sn < -1e-12:
            expected = (-5.0 - 2.0) / sn  # the right edge y = -5
        assert out[0, j] == pytest.approx(min(expected, MAX), rel=1e-12), a


def test_backward_rays_on_a_straight() -> None:
    tb = straight().table
    # Straight behind, 150 m from the piece start: the ray leaves the piece at u = 0 and the
    # (open) track's "previous" piece is the same straight; with a 100 m range it never gets there.
    assert one_ray(tb, 150.0, 1.0, 0.0, 180.0, max_range=100.0) == 100.0
    # Backward and to the right: hits y = -5 after 6 / sin(30 deg) = 12 m.
    assert one_ray(tb, 150.0, 1.0, 0.0, 150.0) == pytest.approx(12.0, rel=1e-12)


def test_off_track_rows_are_missing() -> None:
    tb = straight().table
    n = 4
    out = np.zeros((n, 19))
    track_pos = np.array([1.2, -1.0001, 1.0, 0.0])
    sens.track_sensors_serial(
        tb, np.zeros(n, dtype=np.int64), np.full(n, 300.0), np.array([6.0, -5.0, 5.0, 0.0]),
        np.zeros(n), track_pos, sens.client_angles_to_rad(DEFAULT_DEG), MAX, out,
    )  # fmt: skip
    assert np.all(out[:2] == -1.0)
    assert out[2, 0] == pytest.approx(0.0, abs=1e-12)  # on the left edge: the left ray reads 0
    assert out[2, 18] == pytest.approx(10.0)
    assert np.all(out[3] > 0.0)


# --- circle ----------------------------------------------------------------------------------


def test_circle_on_centreline() -> None:
    r, w = 50.0, 10.0
    c = circle(r, w)
    tb = c.table
    for s in (0.0, 10.0, 100.0, c.length - 1e-9, 0.5 * c.length):
        x, y, h = (float(v) for v in c.pose(s, 0.0))
        ahead = math.sqrt((r + w / 2) ** 2 - r**2)
        assert one_ray(tb, x, y, h, 0.0) == pytest.approx(ahead, rel=1e-12)
        assert one_ray(tb, x, y, h, 180.0) == pytest.approx(ahead, rel=1e-12)
        assert one_ray(tb, x, y, h, -90.0) == pytest.approx(w / 2, rel=1e-12)
        assert one_ray(tb, x, y, h, 90.0) == pytest.approx(w / 2, rel=1e-12)


def test_circle_generic_angles_closed_form() -> None:
    r, w = 50.0, 10.0
    c = circle(r, w)
    tb = c.table
    cx, cy = tb[0, CX], tb[0, CY]
    rng = np.random.default_rng(3)
    for _ in range(300):
        s = rng.uniform(0.0, c.length)
        t = rng.uniform(-4.9, 4.9)
        x, y, h = (float(v) for v in c.pose(s, t))
        yaw = h + rng.uniform(-0.5, 0.5)
        a = rng.uniform(-180.0, 180.0)
        heading = yaw - math.radians(a)
        inner = ray_circle(x, y, heading, cx, cy, r - w / 2)
        if inner is not None and inner[0] >= 0.0:
            expected = inner[0]
        else:
            expected = ray_circle(x, y, heading, cx, cy, r + w / 2)[1]
        got = one_ray(tb, x, y, yaw, a, t=t / (w / 2))
        assert got == pytest.approx(expected, rel=1e-9, abs=1e-9), (s, t, a)


# --- oval: rays across piece boundaries ------------------------------------------------------


def test_oval_forward_ray_into_the_arc() -> None:
    tb = oval().table
    # On the first straight at y = 2 heading +x: the ray enters the arc at x = 200 and hits its
    # outer circle (radius 55 about (200, 50)): x = 200 + sqrt(55^2 - 48^2).
    expected = 50.0 + math.sqrt(55.0**2 - 48.0**2)
    assert one_ray(tb, 150.0, 2.0, 0.0, 0.0, t=0.4) == pytest.approx(expected, rel=1e-12)
    # Backward from x = 50: through the start line into the last arc (about (0, 50)).
    assert one_ray(tb, 50.0, 2.0, 0.0, 180.0, t=0.4) == pytest.approx(expected, rel=1e-12)


def test_oval_ray_hits_inner_circle_of_the_arc() -> None:
    tb = oval().table
    # From (150, -3) aiming 9 degrees left: the line meets the inner circle (radius 45).
    h = math.radians(9.0)
    near, _ = ray_circle(150.0, -3.0, h, 200.0, 50.0, 45.0)
    # It is in the arc's half (x > 200) and it leaves the straight through its end line.
    assert 150.0 + near * math.cos(h) > 200.0
    assert -3.0 + 50.0 * math.tan(h) < 5.0
    assert one_ray(tb, 150.0, -3.0, h, 0.0, t=-0.6) == pytest.approx(near, rel=1e-12)


def test_oval_ray_through_three_pieces() -> None:
    tb = oval().table
    # On the first arc at polar angle 80 deg (radius 50), heading -x: y stays 50 + 50 sin 80,
    # the ray crosses the top straight and hits the outer circle of the second arc.
    phi = math.radians(80.0)
    x, y = 200.0 + 50.0 * math.cos(phi), 50.0 + 50.0 * math.sin(phi)
    expected = x + math.sqrt(55.0**2 - (y - 50.0) ** 2)
    yaw = math.pi  # heading -x; client angle 0
    assert one_ray(tb, x, y, yaw, 0.0, max_range=500.0, piece=1) == pytest.approx(
        expected, rel=1e-12
    )
    assert one_ray(tb, x, y, yaw, 0.0, piece=1) == MAX


def test_oval_car_on_a_piece_boundary() -> None:
    o = oval()
    for s in (0.0, 200.0, 200.0 + 50.0 * math.pi, 400.0 + 50.0 * math.pi):
        for t in (-3.0, 0.0, 2.5):
            x, y, h = (float(v) for v in o.pose(s, t))
            piece = int(o.piece_at(s))
            for prev in (piece, (piece - 1) % 4):  # either side of the line
                assert one_ray(o.table, x, y, h, -90.0, piece=prev) == pytest.approx(5.0 - t)
                assert one_ray(o.table, x, y, h, 90.0, piece=prev) == pytest.approx(5.0 + t)


def test_width_steps() -> None:
    segs = [Segment("str", 100.0), Segment("str", 100.0, width=8.0), Segment("str", 100.0)]
    tb = Track("steps", segs, width=12.0).table
    # y = 5 is on the 12 m road but outside the 8 m one: the forward ray hits the step at x = 100.
    assert one_ray(tb, 50.0, 5.0, 0.0, 0.0) == pytest.approx(50.0, rel=1e-12)
    # y = 3 fits the narrow piece: the ray goes on to the range.
    assert one_ray(tb, 50.0, 3.0, 0.0, 0.0) == MAX
    # 45 degrees left from (90, 0) meets the wide road's edge y = 6 before the step.
    assert one_ray(tb, 90.0, 0.0, 0.0, -45.0) == pytest.approx(6.0 * math.sqrt(2.0), rel=1e-12)
    # ... from (95, 0) it reaches x = 100 at y = 5: the step.
    assert one_ray(tb, 95.0, 0.0, 0.0, -45.0) == pytest.approx(5.0 * math.sqrt(2.0), rel=1e-12)
    # From the narrow piece back into the wide one, 30 degrees left of backwards: y = 6 at
    # 3 / sin(30 deg) = 6 m (from (100.5, 3), crossing x = 100 at y = 3.29).
    assert one_ray(tb, 100.5, 3.0, math.pi, 30.0, piece=1) == pytest.approx(6.0, rel=1e-12)


# --- property sweep over procedural closed tracks ---------------------------------------------


def _is_simple(track: Track, width: float) -> bool:
    step = width / 4.0
    n = int(track.length / step)
    s = np.linspace(0.0, track.length, n, endpoint=False)
    x, y, _ = track.pose(s)
    d_s = np.abs(s[:, None] - s[None, :])
    d_s = np.minimum(d_s, track.length - d_s)
    d_xy = np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :])
    return bool(np.all(d_xy[d_s > 4.0 * width] > 1.6 * width))


def random_track(rng: np.random.Generator) -> Track:
    """A closed circuit: a random half (straights, left and right arcs, spirals, turning pi in
    all) laid out twice; the second half is the first turned by pi, so the circuit closes."""
    while True:
        width = rng.uniform(6.0, 16.0)
        segs: list[Segment] = []
        turn = 0.0
        for _ in range(rng.integers(1, 4)):
            segs.append(Segment("str", rng.uniform(3.0, 120.0)))
            kind = "lft" if rng.random() < 0.7 else "rgt"
            arc = rng.uniform(0.2, 2.0)
            r0 = rng.uniform(2.0 * width, 120.0)
            r1 = r0 if rng.random() < 0.5 else rng.uniform(2.0 * width, 120.0)
            segs.append(Segment(kind, radius=r0, arc=arc, end_radius=r1))
            turn += arc if kind == "lft" else -arc
        rest = math.pi - turn
        if not 0.05 < rest < 4.5:  # allows a final arc of more than pi
            continue
        segs.append(Segment("str", rng.uniform(3.0, 60.0)))
        segs.append(Segment("lft", radius=rng.uniform(2.0 * width, 80.0), arc=rest))
        track = Track("random", segs * 2, width=width)
        if track.closure_gap < 1e-6 and _is_simple(track, width):
            return track


@pytest.mark.parametrize("seed", range(6))
def test_readings_end_on_a_road_edge(seed: int) -> None:
    rng = np.random.default_rng(seed)
    track = random_track(rng)
    hw = track.width / 2.0
    n = 150
    s = rng.uniform(0.0, track.length, n)
    t = rng.uniform(-0.97, 0.97, n) * hw
    x, y, h = track.pose(s, t)
    yaw = h + np.where(rng.random(n) < 0.8, rng.uniform(-0.6, 0.6, n), rng.uniform(-3, 3, n))
    piece = track.piece_at(s).astype(np.int64)
    angles = rng.uniform(-math.pi, math.pi, 19)
    out = np.empty((n, 19))
    sens.track_sensors_serial(track.table, piece, x, y, yaw, t / hw, angles, MAX, out)
    heading = yaw[:, None] + angles[None, :]
    hit = out < MAX
    assert hit.mean() > 0.5
    ex = x[:, None] + out * np.cos(heading)
    ey = y[:, None] + out * np.sin(heading)
    _, t_end = track.to_track(ex[hit], ey[hit])
    np.testing.assert_allclose(np.abs(t_end), hw, atol=1e-6)
    for frac in (0.02, 0.3, 0.6, 0.9, 0.999):
        _, t_mid = track.to_track(x[:, None] + frac * out * np.cos(heading),
                                  y[:, None] + frac * out * np.sin(heading))  # fmt: skip
        assert np.all(np.abs(t_mid) <= hw + 1e-6)
    # The extended table gives the same readings bit for bit.
    out_ext = np.empty_like(out)
    table_ext = sens.sensor_table(track.table)
    sens.track_sensors_serial(table_ext, piece, x, y, yaw, t / hw, angles, MAX, out_ext)
    np.testing.assert_array_equal(out, out_ext)


def test_ray_to_edge_matches_the_batched_kernel() -> None:
    o = oval()
    x, y, h = (float(v) for v in o.pose(180.0, 1.0))
    for a in (-60.0, -5.0, 0.0, 7.0, 120.0):
        heading = h - math.radians(a)
        assert sens.ray_to_edge(o.table, 0, x, y, heading, MAX) == pytest.approx(
            one_ray(o.table, x, y, h, a), rel=1e-12
        )


def test_sensor_table_keeps_track_columns() -> None:
    o = oval()
    ext = sens.sensor_table(o.table)
    assert ext.shape == (o.table.shape[0], sens.N_SENSOR_COLS)
    np.testing.assert_array_equal(ext[:, : o.table.shape[1]], o.table)
    np.testing.assert_allclose(ext[:-1, sens.X1], o.table[1:, 2], atol=1e-9)
    np.testing.assert_allclose(ext[:-1, sens.Y1], o.table[1:, 3], atol=1e-9)
    assert not ext.flags.writeable


# --- focus -----------------------------------------------------------------------------------


def focus(table: np.ndarray, focus_deg: float, next_allowed: np.ndarray, now: float,
          track_pos: float = 0.4) -> np.ndarray:  # fmt: skip
    out = np.empty((1, 5))
    sens.focus_sensors(
        table, np.array([0]), np.array([500.0]), np.array([2.0]), np.array([0.0]),
        np.array([track_pos]), np.array([focus_deg]), next_allowed, now, MAX, out,
    )  # fmt: skip
    return out[0]


def test_focus_rays_and_cooldown() -> None:
    tb = straight().table
    nxt = np.zeros(1)
    got = focus(tb, 45.0, nxt, 0.0)
    expected = [7.0 / math.sin(math.radians(a)) for a in (43.0, 44.0, 45.0, 46.0, 47.0)]
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    assert nxt[0] == 1.0
    np.testing.assert_array_equal(focus(tb, 45.0, nxt, 0.5), -1.0)
    assert nxt[0] == 1.0
    now = 0.0
    for _ in range(50):
        now += 0.02
    got = focus(tb, -30.0, nxt, now)  # 1 s after the last reading (up to rounding): a reading
    expected = [3.0 / math.sin(math.radians(a)) for a in (32.0, 31.0, 30.0, 29.0, 28.0)]
    np.testing.assert_allclose(got, expected, rtol=1e-12)


def test_focus_missing_when_not_asked_or_off_track() -> None:
    tb = straight().table
    nxt = np.zeros(1)
    for f in (360.0, 90.5, -91.0, float("nan")):
        np.testing.assert_array_equal(focus(tb, f, nxt, 5.0), -1.0)
    np.testing.assert_array_equal(focus(tb, 0.0, nxt, 5.0, track_pos=1.5), -1.0)
    assert nxt[0] == 0.0  # no reading, no cool-down
    got = focus(tb, 0.0, nxt, 5.0)
    assert got[2] == MAX and got[0] == pytest.approx(3.0 / math.sin(math.radians(2.0)))


# --- opponents -------------------------------------------------------------------------------


def opponents(x: list[float], y: list[float], yaw: list[float],
              group_start: list[int]) -> np.ndarray:  # fmt: skip
    out = np.empty((len(x), 36))
    sens.opponent_sensors_serial(
        np.array(x, float), np.array(y, float), np.array(yaw, float),
        np.array(group_start, dtype=np.int64), MAX, out,
    )  # fmt: skip
    return out


def only(row: np.ndarray, sector: int, value: float) -> None:
    assert row[sector] == pytest.approx(value, rel=1e-12)
    others = np.delete(row, sector)
    np.testing.assert_array_equal(others, MAX)


def test_opponent_ahead_and_behind() -> None:
    out = opponents([0.0, 10.0], [0.0, 0.0], [0.0, 0.0], [0, 2])
    only(out[0], 18, 10.0)  # bearing 0 is in sector 18: (-10, 0] degrees
    only(out[1], 0, 10.0)  # straight behind: bearing 180, sector 0: (170, 180]
    out = opponents([0.0, 10.0], [0.0, 0.1], [0.0, 0.0], [0, 2])
    only(out[0], 17, math.hypot(10.0, 0.1))  # just left of ahead: (0, 10]
    out = opponents([0.0, 10.0], [0.0, -0.1], [0.0, 0.0], [0, 2])
    only(out[0], 18, math.hypot(10.0, 0.1))  # just right of ahead


def test_opponent_sectors_follow_the_car_axis() -> None:
    # Car 0 heading +y: a car at (0, 10) is straight ahead; (-10, 0) is 90 deg to its left.
    out = opponents([0.0, 0.0, -10.0, 3.0], [0.0, 10.0, 0.0, -200.0], [math.pi / 2, 0, 0, 0],
                    [0, 4])  # fmt: skip
    assert out[0, 18] == pytest.approx(10.0)
    assert out[0, 9] == pytest.approx(10.0)  # bearing +90: (80, 90]
    assert np.sum(out[0] < MAX) == 2  # the car 200 m away is out of range
    assert out[1, 27] == pytest.approx(10.0)  # car 1 (heading +x) sees car 0 at bearing -90
    assert out[1, 31] == pytest.approx(math.hypot(10, 10))  # (-10, 0): bearing -135, (-140, -130]


def test_opponent_nearest_in_sector_and_groups() -> None:
    x = [0.0, 20.0, 30.0, 0.0, 5.0]
    y = [0.0, 1.0, 1.0, 0.0, 0.0]
    out = opponents(x, y, [0.0] * 5, [0, 3, 5])
    only(out[0], 17, math.hypot(20.0, 1.0))
    # Group 1 (cars 3, 4) sits on top of group 0 but only sees itself.
    only(out[3], 18, 5.0)
    only(out[4], 0, 5.0)
    single = opponents([1.0], [2.0], [0.3], [0, 1])
    np.testing.assert_array_equal(single, MAX)


def test_sector_of_boundaries() -> None:
    assert sens.sector_of(0.0) == 18
    assert sens.sector_of(math.pi) == 0
    assert sens.sector_of(-math.pi) == 0
    assert sens.sector_of(math.pi / 2) == 9
    assert sens.sector_of(-math.pi / 2) == 27
    assert sens.sector_of(math.radians(-179.0)) == 35
    assert sens.sector_of(math.radians(5.0) + 2 * math.pi) == 17


# --- noise -----------------------------------------------------------------------------------


def test_noise_seeded_missing_untouched_and_sigma() -> None:
    values = np.full((2000, 50), 100.0)
    values[::7, 3] = -1.0
    a = sens.add_noise(values, sens.TRACK_NOISE, np.random.default_rng(11))
    b = sens.add_noise(values, sens.TRACK_NOISE, np.random.default_rng(11))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, sens.add_noise(values, 0.1, np.random.default_rng(12)))
    missing = values == -1.0
    np.testing.assert_array_equal(a[missing], -1.0)
    rel = a[~missing] / 100.0
    assert rel.mean() == pytest.approx(1.0, abs=0.003)
    assert rel.std() == pytest.approx(0.1, rel=0.03)
    assert np.all(values[~missing] == 100.0)  # the input is left alone


def test_noise_clips_to_range() -> None:
    values = np.array([0.5, 199.0, 200.0, -1.0, 0.0])
    got = sens.add_noise(np.tile(values, (500, 1)), 0.5, np.random.default_rng(0))
    assert np.all((got[:, :3] >= 0.0) & (got[:, :3] <= 200.0))
    assert np.all(got[:, 3] == -1.0)
    assert got[:, 1].max() == 200.0
    assert sens.OPPONENT_NOISE == 0.02 and sens.FOCUS_NOISE == 0.01


# --- serial and parallel agree ---------------------------------------------------------------


def test_serial_and_parallel_identical() -> None:
    rng = np.random.default_rng(5)
    track = random_track(rng)
    n = 512
    hw = track.width / 2
    s = rng.uniform(0.0, track.length, n)
    t = rng.uniform(-1.1, 1.1, n) * hw
    x, y, h = track.pose(s, t)
    yaw = h + rng.uniform(-0.5, 0.5, n)
    piece = track.piece_at(s).astype(np.int64)
    angles = sens.client_angles_to_rad(DEFAULT_DEG)
    a, b = np.empty((n, 19)), np.empty((n, 19))
    sens.track_sensors_serial(track.table, piece, x, y, yaw, t / hw, angles, MAX, a)
    sens.track_sensors_parallel(track.table, piece, x, y, yaw, t / hw, angles, MAX, b)
    np.testing.assert_array_equal(a, b)
    assert np.any(a == -1.0) and np.any(a > 0.0)

    focus_deg = rng.uniform(-120.0, 120.0, n)
    nxt_a = rng.uniform(0.0, 2.0, n)
    nxt_b = nxt_a.copy()
    fa, fb = np.empty((n, 5)), np.empty((n, 5))
    args = (track.table, piece, x, y, yaw, t / hw, focus_deg)
    sens.focus_sensors_serial(*args, nxt_a, 1.0, MAX, fa)
    sens.focus_sensors_parallel(*args, nxt_b, 1.0, MAX, fb)
    np.testing.assert_array_equal(fa, fb)
    np.testing.assert_array_equal(nxt_a, nxt_b)

    group_start = np.arange(0, n + 1, 8, dtype=np.int64)
    ox, oy = rng.uniform(0, 60, n), rng.uniform(0, 60, n)
    oa, ob = np.empty((n, 36)), np.empty((n, 36))
    sens.opponent_sensors_serial(ox, oy, yaw, group_start, MAX, oa)
    sens.opponent_sensors_parallel(ox, oy, yaw, group_start, MAX, ob)
    np.testing.assert_array_equal(oa, ob)
    assert np.all(np.sum(oa < MAX, axis=1) >= 1)
