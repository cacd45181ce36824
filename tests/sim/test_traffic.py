"""Scripted traffic: spawning, the opponent driver, collision detection and response.

The driver is tested on a kinematic bicycle integrated here (the car dynamics module is separate):
x += v cos(yaw) dt, y += v sin(yaw) dt, yaw += v / L tan(steer * 0.366) dt,
v += (accel * A_MAX - brake * B_MAX - C_DRAG v |v|) dt, at 50 Hz.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from kerb.sim import car
from kerb.sim import traffic as tr
from kerb.sim.track import Segment, Track, locate
from kerb.sim.track import oval as make_oval

DT = 0.02
WHEELBASE = 2.6
MAX_STEER = car.STEER_LOCK_RAD  # the driver's default max_steer_rad, 0.366 rad
A_MAX = tr.TrafficConfig().full_throttle_accel  # the pedal mapping the driver assumes
B_MAX = tr.TrafficConfig().full_brake_decel
C_DRAG = 4e-4
HALF_L = 2.4
HALF_W = 0.95
S_SLOW, S_FAST = 80.0, 40.0
"""Start of the slow (60 km/h) and fast (140 km/h) car: 35 m bumper to bumper, 22 m/s closing."""


@pytest.fixture(scope="module")
def oval() -> Track:
    """A 1103 m oval, 12 m wide: two 300 m straights and two 80 m radius left half circles."""
    return make_oval(300.0, 80.0, 12.0)


class Sim:
    """Groups of cars on a track, opponents on the kinematic bicycle; ego cars stay parked."""

    def __init__(self, track, group_start, s, t, target, lane, config: tr.TrafficConfig) -> None:
        self.track = track
        self.config = config
        self.group_start = np.asarray(group_start, dtype=np.int64)
        self.s = np.array(s, dtype=np.float64)
        self.t = np.array(t, dtype=np.float64)
        self.lane = np.array(lane, dtype=np.int64)
        self.home = self.lane.copy()
        self.target = np.array(target, dtype=np.float64)
        self.v = tr.start_speeds(track.table, track.length, self.s, self.t, self.target, config)
        n = self.s.size
        self.opp = np.ones(n, dtype=bool)
        self.opp[self.group_start[:-1]] = False
        self.v[~self.opp] = 0.0
        self.x, self.y, self.yaw = (a.copy() for a in track.pose(self.s, self.t))
        self.piece = track.piece_at(self.s).astype(np.int64)
        self.actions = np.zeros((n, 5))
        self.dist = np.zeros(n)
        self.hit = np.zeros(n, dtype=bool)
        self.other = np.zeros(n, dtype=np.int64)

    @classmethod
    def one_group(cls, track, s0, lane, target_kmh, config: tr.TrafficConfig) -> Sim:
        """Opponents at ``s0`` in ``lane``; the ego car is parked 60 m left of the road."""
        lane = np.asarray(lane)
        t = config.lane_offset_array[lane] * track.width / 2.0
        return cls(
            track, [0, len(s0) + 1], [0.0, *s0], [60.0, *t], [0.0, *np.divide(target_kmh, 3.6)],
            [-1, *lane], config,
        )  # fmt: skip

    def step(self) -> int:
        """One control period; returns the number of overlapping pairs afterwards."""
        tr.opponent_actions(
            self.track.table, self.track.length, self.group_start, self.x, self.y, self.yaw,
            self.v, self.s, self.t, self.piece, self.target, self.lane, self.config,
            self.actions, home_lane=self.home,
        )  # fmt: skip
        o = self.opp
        a = self.actions[o]
        v = self.v[o]
        self.x[o] += v * np.cos(self.yaw[o]) * DT
        self.y[o] += v * np.sin(self.yaw[o]) * DT
        self.yaw[o] += v / WHEELBASE * np.tan(a[:, 0] * MAX_STEER) * DT
        acc = a[:, 1] * A_MAX - a[:, 2] * B_MAX - C_DRAG * v * np.abs(v)
        self.v[o] = np.maximum(v + acc * DT, 0.0)
        length = self.track.length
        for i in np.flatnonzero(o):
            p, s, t = locate(self.track.table, self.x[i], self.y[i], self.piece[i])
            self.dist[i] += (s - self.s[i] + 0.5 * length) % length - 0.5 * length
            self.piece[i], self.s[i], self.t[i] = p, s, t
        return tr.detect_collisions(
            self.x, self.y, self.yaw, self.group_start, 4.8, 1.9, self.hit, self.other
        )


# --- the driver --------------------------------------------------------------------------


@pytest.mark.parametrize(("lane", "target_kmh"), [(0, 120.0), (1, 90.0)])
def test_alone_keeps_lane_and_speed(oval: Track, lane: int, target_kmh: float) -> None:
    cfg = tr.TrafficConfig()
    sim = Sim.one_group(oval, [10.0], [lane], [target_kmh], cfg)
    lane_t = cfg.lane_offsets[lane] * 6.0
    v_target = target_kmh / 3.6
    # Cornering speed of the lane's curve path (radius 80 - lane_t).
    v_curve = math.sqrt(tr.CORNER_GRIP_SHARE * cfg.mu_safe * tr.G * (80.0 - lane_t))
    ego_before = sim.actions[0].copy()
    for _ in range(250):  # settle: 5 s
        sim.step()
    t_err = []
    v_straight = []
    v_curve_seen = []
    start = sim.dist[1]
    while sim.dist[1] - start < 2.0 * oval.length:
        assert sim.step() == 0
        t_err.append(abs(sim.t[1] - lane_t))
        s = sim.s[1]
        if 60.0 < s < 240.0 or 611.3 < s < 791.3:  # straights without their last/first 60 m
            v_straight.append(sim.v[1])
        if 300.0 < s < 551.3 or 851.3 < s < oval.length:
            v_curve_seen.append(sim.v[1])
    assert max(t_err) < 0.5
    assert len(v_straight) > 500
    assert np.all(np.abs(np.array(v_straight) / v_target - 1.0) < 0.05)
    assert max(v_curve_seen) < min(v_target, v_curve) * 1.03
    assert np.median(v_curve_seen) > min(v_target, v_curve) * 0.97
    assert sim.lane[1] == lane
    assert np.array_equal(sim.actions[0], ego_before)


def test_follower_keeps_gap_without_overtaking(oval: Track) -> None:
    cfg = tr.TrafficConfig(overtake=False)
    sim = Sim.one_group(oval, [S_SLOW, S_FAST], [0, 0], [60.0, 140.0], cfg)
    gaps = []
    for _ in range(3000):  # 60 s
        assert sim.step() == 0
        gaps.append((sim.s[1] - sim.s[2]) % oval.length - cfg.car_length)
    gaps = np.array(gaps)
    assert gaps.min() >= cfg.min_gap
    assert np.all(sim.lane[1:] == 0)
    v_slow = sim.v[1]
    assert abs(v_slow - 60.0 / 3.6) < 0.05 * 60.0 / 3.6
    assert abs(sim.v[2] - v_slow) < 0.05 * v_slow
    # IDM equilibrium gap: min_gap + v * time_gap.
    assert abs(gaps[-1] - (cfg.min_gap + v_slow * cfg.time_gap)) < 3.0


def test_overtakes_and_returns_to_its_lane(oval: Track) -> None:
    cfg = tr.TrafficConfig()
    sim = Sim.one_group(oval, [S_SLOW, S_FAST], [0, 0], [60.0, 140.0], cfg)
    lanes = []
    ahead = []
    for _ in range(3000):
        assert sim.step() == 0
        lanes.append(sim.lane[2])
        ahead.append(sim.dist[2] + S_FAST - (sim.dist[1] + S_SLOW))
    lanes = np.array(lanes)
    ahead = np.array(ahead)
    assert np.any(lanes == 1)  # moved out
    first_out = np.argmax(lanes == 1)
    assert ahead[first_out] < 0.0  # while still behind
    assert ahead[-1] > 100.0  # passed
    assert lanes[-1] == 0  # back home
    assert np.all(sim.lane[1] == 0)  # the slow car was never blocked


def test_parallel_driver_matches_serial(oval: Track) -> None:
    cfg = tr.TrafficConfig()
    gs = cfg.group_start(64)
    rng = np.random.default_rng(3)
    s, t, v, lane = tr.spawn_opponents(
        oval.table, oval.length, gs, rng.uniform(0, 1100, 64), rng, cfg
    )
    x, y, yaw = oval.pose(s, t)
    piece = oval.piece_at(s).astype(np.int64)
    outs = []
    for parallel in (False, True):
        act = np.full((s.size, 5), np.nan)
        ln = lane.copy()
        tr.opponent_actions(
            oval.table, oval.length, gs, x, y, yaw, v, s, t, piece, v, ln, cfg, act,
            home_lane=lane, parallel=parallel,
        )  # fmt: skip
        outs.append((act, ln))
    assert np.array_equal(outs[0][0], outs[1][0], equal_nan=True)
    assert np.array_equal(outs[0][1], outs[1][1])
    act = outs[0][0]
    assert np.all(np.isnan(act[gs[:-1]]))  # ego rows untouched
    opp = np.ones(s.size, dtype=bool)
    opp[gs[:-1]] = False
    assert np.all(np.isfinite(act[opp]))
    assert np.all(np.abs(act[opp, 0]) <= 1.0)
    assert np.all((act[opp, 1] >= 0) & (act[opp, 1] <= 1) & (act[opp, 2] >= 0))
    assert np.all(act[opp, 1] * act[opp, 2] == 0.0)  # never throttle and brake together


# --- spawning ----------------------------------------------------------------------------


def test_spawn_is_deterministic_spaced_and_safe(oval: Track) -> None:
    cfg = tr.TrafficConfig(num_opponents=5)
    n_groups = 300
    gs = cfg.group_start(n_groups)
    ego_s = np.linspace(0.0, oval.length, n_groups, endpoint=False)
    a = tr.spawn_opponents(oval.table, oval.length, gs, ego_s, np.random.default_rng(7), cfg)
    b = tr.spawn_opponents(oval.table, oval.length, gs, ego_s, np.random.default_rng(7), cfg)
    c = tr.spawn_opponents(oval.table, oval.length, gs, ego_s, np.random.default_rng(8), cfg)
    for u, w in zip(a, b, strict=True):
        assert np.array_equal(u, w)
    assert not np.array_equal(a[0], c[0])
    s, t, v, lane = a
    assert s.shape == t.shape == v.shape == lane.shape == (gs[-1],)
    assert np.array_equal(s[gs[:-1]], ego_s % oval.length)
    assert np.all(lane[gs[:-1]] == -1) and np.all(v[gs[:-1]] == 0.0)
    opp = np.ones(s.size, dtype=bool)
    opp[gs[:-1]] = False
    assert np.all((v[opp] >= 60.0 / 3.6) & (v[opp] <= 140.0 / 3.6))
    assert np.all(np.isin(lane[opp], [0, 1]))
    assert np.allclose(t[opp], np.where(lane[opp] == 0, 3.0, -3.0))
    # Spacing, around the lap too.
    sg = s.reshape(n_groups, 6)
    ds = (sg[:, :, None] - sg[:, None, :]) % oval.length
    ds = np.minimum(ds, oval.length - ds)
    ds[:, np.arange(6), np.arange(6)] = np.inf
    assert ds.min() >= cfg.spawn_spacing - 1e-9
    # Safety: every car can settle min_gap behind each slower car ahead in its lane braking at
    # spawn_decel, and stop min_gap short of the (standing) ego car.
    rel = (sg - sg[:, :1] + 0.5 * oval.length) % oval.length - 0.5 * oval.length
    vg = v.reshape(n_groups, 6)
    lg = lane.reshape(n_groups, 6)
    for f, ld in [(f, ld) for f in range(1, 6) for ld in range(6) if ld != f]:
        ahead = rel[:, ld] > rel[:, f]
        same = (lg[:, ld] == lg[:, f]) | (ld == 0)
        dv = np.maximum(vg[:, f] - vg[:, ld], 0.0)
        need = cfg.car_length + cfg.min_gap + dv**2 / (2.0 * cfg.spawn_decel)
        check = ahead & same & (rel[:, f] < 0.0 if ld == 0 else True)
        assert np.all((rel[:, ld] - rel[:, f])[check] >= need[check] - 1e-9)
    assert (rel[:, 1:] < 0).mean() == pytest.approx(cfg.spawn_behind_prob, abs=0.05)


def test_start_speeds_respect_the_curves(oval: Track) -> None:
    cfg = tr.TrafficConfig()
    s = np.array([0.0, 150.0, 280.0, 400.0, 400.0])
    t = np.array([0.0, 3.0, 3.0, 3.0, -3.0])
    target = np.array([0.0, 30.0, 38.0, 38.0, 38.0])
    v = tr.start_speeds(oval.table, oval.length, s, t, target, cfg)
    corner = [math.sqrt(tr.CORNER_GRIP_SHARE * cfg.mu_safe * tr.G * r) for r in (77.0, 83.0)]
    assert v[0] == 0.0 and v[1] == 30.0  # ego row; mid straight, slower than the curve
    assert corner[0] < v[2] < 38.0  # 20 m before the curve: can brake to it
    assert v[3] == pytest.approx(corner[0]) and v[4] == pytest.approx(corner[1])


def test_spawn_rejects_a_too_short_track(oval: Track) -> None:
    cfg = tr.TrafficConfig(num_opponents=60)
    with pytest.raises(ValueError, match="m of track to spawn"):
        tr.spawn_opponents(
            oval.table, oval.length, cfg.group_start(2), np.zeros(2), np.random.default_rng(), cfg
        )


@pytest.fixture(scope="module")
def block() -> Track:
    """An 820 m rounded rectangle, 10 m wide, with 35 m radius corners."""
    segs = []
    for straight in (200.0, 100.0, 200.0, 100.0):
        segs += [Segment("str", length=straight), Segment("lft", radius=35.0, arc=math.pi / 2)]
    return Track("block", segs, width=10.0)


def test_dense_traffic_around_parked_cars(block: Track) -> None:
    """40 s of 32 groups of 5 on a tight track, each around a parked ego car anywhere across
    the lanes: no contact, and every opponent keeps going unless the parked car blocks both
    lanes."""
    cfg = tr.TrafficConfig(num_opponents=5)
    n_groups = 32
    gs = cfg.group_start(n_groups)
    rng = np.random.default_rng(1)
    ego_s = rng.uniform(0.0, block.length, n_groups)
    s, t, v, lane = tr.spawn_opponents(block.table, block.length, gs, ego_s, rng, cfg)
    t_ego = rng.uniform(-2.5, 2.5, n_groups)
    t[gs[:-1]] = t_ego
    sim = Sim(block, gs, s, t, v, lane, cfg)
    for _ in range(2000):
        assert sim.step() == 0
    reach = cfg.car_width + cfg.lateral_margin
    blocked = (np.abs(t_ego - 2.5) < reach) & (np.abs(t_ego + 2.5) < reach)
    assert 0 < blocked.sum() < n_groups // 2
    dist = sim.dist.reshape(n_groups, 6)[:, 1:]
    assert np.all(dist[~blocked] > 250.0)
    assert np.all(sim.lane[sim.opp] >= 0)


def test_spawned_traffic_drives_without_collisions(oval: Track) -> None:
    """30 s of 24 groups of 5 opponents around a parked ego car that blocks the left lane."""
    cfg = tr.TrafficConfig(num_opponents=5)
    gs = cfg.group_start(24)
    rng = np.random.default_rng(5)
    ego_s = rng.uniform(0.0, oval.length, 24)
    s, t, v, lane = tr.spawn_opponents(oval.table, oval.length, gs, ego_s, rng, cfg)
    t[gs[:-1]] = 1.5
    sim = Sim(oval, gs, s, t, v, lane, cfg)
    hits = 0
    for _ in range(1500):
        hits += sim.step()
    assert hits == 0
    assert np.all(sim.dist[sim.opp] > 0.0)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="speed_min_kmh"):
        tr.TrafficConfig(speed_min_kmh=150.0, speed_max_kmh=100.0)
    with pytest.raises(ValueError, match="lane_offsets"):
        tr.TrafficConfig(lane_offsets=(1.5,))
    assert tr.TrafficConfig().driver_params.shape == (tr.N_PARAMS,)


# --- collisions --------------------------------------------------------------------------


def _detect(x, y, yaw, gs, parallel: bool = False):
    n = len(x)
    hit = np.zeros(n, dtype=bool)
    other = np.zeros(n, dtype=np.int64)
    fn = tr.detect_collisions_parallel if parallel else tr.detect_collisions
    args = [np.asarray(a, dtype=np.float64) for a in (x, y, yaw)]
    pairs = fn(*args, np.asarray(gs, dtype=np.int64), 4.8, 1.9, hit, other)
    return pairs, hit, other


def test_detect_known_poses() -> None:
    # B rotated 30 deg: its extent along x is 2.4 cos 30 + 0.95 sin 30 = 2.55346 m, and its
    # corner nearest to A lies at y = -0.377 m, within A's front face, so along x the gap is
    # exactly centre distance - 2.4 - 2.55346.
    reach_x = 2.4 + 2.4 * math.cos(math.radians(30)) + 0.95 * math.sin(math.radians(30))
    yaw = [0.0, math.radians(30)]
    pairs, hit, other = _detect([0.0, reach_x + 0.01], [0.0, 0.0], yaw, [0, 2])
    assert pairs == 0 and not hit.any() and np.all(other == -1)
    pairs, hit, other = _detect([0.0, reach_x - 0.01], [0.0, 0.0], yaw, [0, 2])
    assert pairs == 1 and hit.all() and list(other) == [1, 0]
    # Side by side 1 cm apart / 1 cm overlapping.
    assert _detect([0.0, 0.0], [0.0, 1.91], [0.0, 0.0], [0, 2])[0] == 0
    assert _detect([0.0, 0.0], [0.0, 1.89], [0.0, 0.0], [0, 2])[0] == 1
    # Bounding circles overlap but the boxes do not (diagonal, corners apart).
    assert _detect([0.0, 4.0], [0.0, 2.5], [0.0, 0.0], [0, 2])[0] == 0


def test_detect_ignores_other_groups() -> None:
    x = np.array([10.0, 10.5, 10.0, 10.2])
    y = np.array([5.0, 5.1, 5.0, 20.0])
    yaw = np.array([0.1, 0.2, 0.3, 0.0])
    pairs, hit, other = _detect(x, y, yaw, [0, 1, 2, 3, 4])  # one car per group
    assert pairs == 0 and not hit.any()
    pairs, hit, other = _detect(x, y, yaw, [0, 2, 4])  # cars 0, 1 together; 2, 3 apart
    assert pairs == 1 and list(hit) == [True, True, False, False] and list(other) == [1, 0, -1, -1]


def _reference_sat(x, y, yaw):
    """All pairs of each group (G, n) by brute force: (hit (G, n), other (G, n), pairs)."""
    c, s = np.cos(yaw), np.sin(yaw)
    axes = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)  # (G, n, 2, 2)
    d = np.stack([x[:, None, :] - x[:, :, None], y[:, None, :] - y[:, :, None]], -1)
    ax_i = np.broadcast_to(axes[:, :, None], (*d.shape[:3], 2, 2))
    ax_j = np.broadcast_to(axes[:, None, :], (*d.shape[:3], 2, 2))
    ax = np.concatenate([ax_i, ax_j], -2)  # (G, i, j, 4, 2)

    def radius(own):
        return HALF_L * np.abs(np.einsum("...ak,...k->...a", ax, own[..., 0, :])) + HALF_W * np.abs(
            np.einsum("...ak,...k->...a", ax, own[..., 1, :])
        )

    overlap = radius(ax_i) + radius(ax_j) - np.abs(np.einsum("...ak,...k->...a", ax, d))
    depth = overlap.min(-1)
    n = x.shape[1]
    depth[:, np.arange(n), np.arange(n)] = -np.inf
    hit_pair = depth > 0
    other = np.where(hit_pair.any(-1), np.argmax(np.where(hit_pair, depth, -np.inf), -1), -1)
    return hit_pair.any(-1), other, int(np.triu(hit_pair, 1).sum())


def test_detect_batch_matches_brute_force() -> None:
    rng = np.random.default_rng(11)
    g, n = 1000, 8
    x = rng.uniform(0.0, 25.0, (g, n))
    y = rng.uniform(0.0, 10.0, (g, n))
    yaw = rng.uniform(-math.pi, math.pi, (g, n))
    ref_hit, ref_other, ref_pairs = _reference_sat(x, y, yaw)
    assert 0.1 < ref_hit.mean() < 0.9  # a meaningful mix
    ref_other = np.where(ref_other >= 0, ref_other + np.arange(g)[:, None] * n, -1)
    gs = np.arange(0, g * n + 1, n)
    vx0 = rng.normal(0.0, 5.0, g * n)
    resolved = []
    for parallel in (False, True):
        pairs, hit, other = _detect(x.ravel(), y.ravel(), yaw.ravel(), gs, parallel)
        assert pairs == ref_pairs
        assert np.array_equal(hit, ref_hit.ravel())
        assert np.array_equal(other, ref_other.ravel())
        state = [a.ravel().copy() for a in (x, y, vx0, np.zeros(g * n))]
        damage = np.zeros(g * n)
        count = tr.resolve_collisions(
            state[0], state[1], yaw.ravel(), state[2], state[3], 1200.0, gs, hit, other, 0.3,
            damage, parallel=parallel,
        )  # fmt: skip
        resolved.append((count, *state, damage))
    assert resolved[0][0] > 0.5 * ref_pairs
    for a, b in zip(resolved[0], resolved[1], strict=True):
        assert np.array_equal(a, b)


def test_resolve_conserves_momentum_and_separates() -> None:
    x = np.array([0.0, 4.3])
    y = np.array([0.0, 0.4])
    yaw = np.array([0.0, 0.25])
    vx = np.array([25.0, 15.0])
    vy = np.array([0.0, 1.0])
    mass = np.array([1150.0, 1400.0])
    gs = np.array([0, 2])
    pairs, hit, other = _detect(x, y, yaw, gs)
    assert pairs == 1
    p_before = (mass * vx).sum(), (mass * vy).sum()
    damage = np.zeros(2)
    assert tr.resolve_collisions(x, y, yaw, vx, vy, mass, gs, hit, other, 0.3, damage) == 1
    assert (mass * vx).sum() == pytest.approx(p_before[0], rel=1e-12)
    assert (mass * vy).sum() == pytest.approx(p_before[1], rel=1e-12)
    assert _detect(x, y, yaw, gs)[0] == 0  # separated
    assert vx[1] > vx[0]  # no longer approaching along the (x-dominated) normal
    assert damage[0] > damage[1] > 0.0  # car 0 hit with its nose: x 1.5


def test_resolve_damage_scales_with_impact_speed() -> None:
    gs = np.array([0, 2])
    results = []
    for closing in (5.0, 10.0):
        x = np.array([0.0, 4.7])
        y = np.zeros(2)
        yaw = np.zeros(2)
        vx = np.array([closing, 0.0])
        vy = np.zeros(2)
        _, hit, other = _detect(x, y, yaw, gs)
        damage = np.zeros(2)
        tr.resolve_collisions(x, y, yaw, vx, vy, 1150.0, gs, hit, other, 1.0, damage)
        results.append((damage.copy(), vx.copy()))
    (d5, v5), (d10, _) = results
    # Rear-end at 5 m/s, equal masses: 0.1 * 2 * 575 kg * 5 m/s, x 1.5 for the hitting nose.
    assert d5 == pytest.approx([1.5 * 575.0, 575.0])
    assert d10 == pytest.approx(2.0 * d5)
    assert v5 == pytest.approx([0.0, 5.0])  # elastic, equal masses: velocities swap


def test_resolve_separating_pair_is_pushed_without_impulse() -> None:
    gs = np.array([0, 2])
    x = np.array([0.0, 4.7])
    y = np.zeros(2)
    yaw = np.zeros(2)
    vx = np.array([0.0, 3.0])
    vy = np.zeros(2)
    _, hit, other = _detect(x, y, yaw, gs)
    damage = np.zeros(2)
    tr.resolve_collisions_serial(
        x, y, yaw, vx, vy, np.full(2, 1000.0), gs, hit, other, 0.5, damage, 4.8, 1.9
    )
    assert list(vx) == [0.0, 3.0] and list(damage) == [0.0, 0.0]
    assert x[1] - x[0] == pytest.approx(4.8 + tr.SEPARATION_SLOP)


def test_lane_state_persists_in_place(oval: Track) -> None:
    """A blocked car's lane change is written into the caller's lane array."""
    cfg = tr.TrafficConfig()
    sim = Sim.one_group(oval, [90.0, 40.0], [0, 0], [60.0, 100.0], cfg)
    sim.step()
    assert sim.lane[2] == 1 and sim.home[2] == 0
    # Too close to swerve at 22 m/s closing speed: it brakes in its lane instead.
    sim = Sim.one_group(oval, [70.0, 40.0], [0, 0], [60.0, 140.0], cfg)
    sim.step()
    assert sim.lane[2] == 0
    assert sim.actions[2, car.A_BRAKE] * cfg.full_brake_decel == pytest.approx(cfg.max_decel)


def test_kernels_take_state_columns(oval: Track) -> None:
    """Strided column views of a state matrix, a scalar mass and no home lanes, as the world and
    the task pass them."""
    cfg = tr.TrafficConfig(num_opponents=3)
    gs = cfg.group_start(8)
    rng = np.random.default_rng(2)
    s, t, v, lane = tr.spawn_opponents(
        oval.table, oval.length, gs, rng.uniform(0, 1100, 8), rng, cfg
    )
    state = np.zeros((s.size, 6))
    state[:, 0], state[:, 1], state[:, 2] = oval.pose(s, t)
    state[:, 3] = v
    act = np.zeros((s.size, 5))
    piece = oval.piece_at(s).astype(np.int64)
    tr.opponent_actions(
        oval.table, oval.length, gs, state[:, 0], state[:, 1], state[:, 2], state[:, 3], s, t,
        piece, v, lane, cfg, act,
    )  # fmt: skip
    assert np.all(act[gs[:-1]] == 0.0) and np.all(act[~np.isin(np.arange(s.size), gs), 3] >= 1)
    state[1, :3] = state[0, :3] + [1.0, 0.5, 0.1]  # put car 1 onto the ego car
    hit = np.zeros(s.size, dtype=bool)
    other = np.zeros(s.size, dtype=np.int64)
    pairs = tr.detect_collisions(
        state[:, 0], state[:, 1], state[:, 2], gs, cfg.car_length, cfg.car_width, hit, other
    )
    assert pairs == 1 and other[0] == 1 and other[1] == 0
    x, y, yaw = (np.ascontiguousarray(state[:, k]) for k in range(3))
    vx, vy = np.zeros(s.size), np.zeros(s.size)
    vx[1], vy[1] = -3.0 * np.array([1.0, 0.5]) / math.hypot(1.0, 0.5)  # into the ego car
    damage = np.zeros(s.size)
    assert tr.resolve_collisions(x, y, yaw, vx, vy, 1150.0, gs, hit, other, 0.3, damage) == 1
    assert damage[0] > 0.0 and damage[1] > 0.0 and damage[2:].sum() == 0.0
