"""Car-to-car collisions within each group: detection and impulse resolution with damage.

Cars are oriented rectangles (``car_length`` x ``car_width``, centred on (x, y)); the
separating-axis test decides overlap, after a bounding-circle prefilter and a sort-and-sweep
along the world axis of larger spread of each group, so a car is only tested against cars
closer than a car diagonal along that axis. Cars of different groups never touch.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from kerb.sim._jit import PARALLEL_MIN_CARS, serial_and_parallel

DAMAGE_PER_IMPULSE = 0.1
"""Damage points per N s of contact impulse (TORCS ``CAR_DAMMAGE``)."""
FRONT_DAMAGE_FACTOR = 1.5
"""Damage multiplier for a contact within 60 degrees of a car's nose (TORCS)."""
SEPARATION_SLOP = 1e-3
"""Extra distance [m] by which :func:`resolve_collisions` pushes overlapping cars apart."""


@njit(cache=True)
def _box_contact(
    xi: float, yi: float, yawi: float, xj: float, yj: float, yawj: float, half_l: float,
    half_w: float,
) -> tuple[float, float, float]:  # fmt: skip
    """Separating-axis test of two equal oriented rectangles: (depth [m], nx, ny), the smallest
    overlap over the four face normals and that normal, oriented from car i to car j; depth
    <= 0 means apart."""
    ci = math.cos(yawi)
    si = math.sin(yawi)
    cj = math.cos(yawj)
    sj = math.sin(yawj)
    dx = xj - xi
    dy = yj - yi
    best = np.inf
    bnx = 0.0
    bny = 0.0
    for axis in range(4):
        if axis == 0:
            ux, uy = ci, si
        elif axis == 1:
            ux, uy = -si, ci
        elif axis == 2:
            ux, uy = cj, sj
        else:
            ux, uy = -sj, cj
        ri = half_l * abs(ci * ux + si * uy) + half_w * abs(-si * ux + ci * uy)
        rj = half_l * abs(cj * ux + sj * uy) + half_w * abs(-sj * ux + cj * uy)
        d = dx * ux + dy * uy
        overlap = ri + rj - abs(d)
        if overlap <= 0.0:
            return overlap, 0.0, 0.0
        if overlap < best:
            best = overlap
            if d >= 0.0:
                bnx, bny = ux, uy
            else:
                bnx, bny = -ux, -uy
    return best, bnx, bny


@njit(cache=True)
def _sort_group(order: np.ndarray, key: np.ndarray, g0: int, g1: int) -> None:
    """Sort ``order[g0:g1]`` (car indices) by ``key`` ascending."""
    n = g1 - g0
    if n > 32:
        idx = np.argsort(key[g0:g1], kind="mergesort")
        for a in range(n):
            order[g0 + a] = g0 + idx[a]
        return
    for a in range(g0, g1):
        order[a] = a
    for a in range(g0 + 1, g1):
        car = order[a]
        k = key[car]
        b = a - 1
        while b >= g0 and key[order[b]] > k:
            order[b + 1] = order[b]
            b -= 1
        order[b + 1] = car


def _detect_collisions_impl(
    x: np.ndarray, y: np.ndarray, yaw: np.ndarray, group_start: np.ndarray, car_length: float,
    car_width: float, out_hit: np.ndarray, out_other: np.ndarray,
) -> int:  # fmt: skip
    """Overlapping cars within each group; returns the number of overlapping pairs.

    x, y [m], yaw [rad] (N,) are car centres and headings, cars are ``car_length`` x
    ``car_width`` [m] rectangles. Writes ``out_hit`` (N,) bool (touching another car) and
    ``out_other`` (N,) int64 (the car it overlaps most deeply, -1 for none). Each group is
    sorted along its world axis of larger spread and swept, so only cars closer than a car
    diagonal along that axis are tested: bounding circles first, then the separating-axis test.
    """
    n = x.shape[0]
    half_l = 0.5 * car_length
    half_w = 0.5 * car_width
    reach = 2.0 * math.sqrt(half_l * half_l + half_w * half_w)
    reach2 = reach * reach
    order = np.empty(n, dtype=np.int64)
    key = np.empty(n)
    depth = np.empty(n)
    n_groups = group_start.shape[0] - 1
    counts = np.zeros(max(n_groups, 0), dtype=np.int64)
    for g in prange(n_groups):
        g0 = group_start[g]
        g1 = group_start[g + 1]
        xmin = np.inf
        xmax = -np.inf
        ymin = np.inf
        ymax = -np.inf
        for i in range(g0, g1):
            out_hit[i] = False
            out_other[i] = -1
            depth[i] = 0.0
            xmin = min(xmin, x[i])
            xmax = max(xmax, x[i])
            ymin = min(ymin, y[i])
            ymax = max(ymax, y[i])
        along_x = xmax - xmin >= ymax - ymin
        for i in range(g0, g1):
            key[i] = x[i] if along_x else y[i]
        _sort_group(order, key, g0, g1)
        count = 0
        for a in range(g0, g1):
            i = order[a]
            for b in range(a + 1, g1):
                j = order[b]
                if key[j] - key[i] >= reach:
                    break
                dx = x[j] - x[i]
                dy = y[j] - y[i]
                if dx * dx + dy * dy >= reach2:
                    continue
                d, _, _ = _box_contact(x[i], y[i], yaw[i], x[j], y[j], yaw[j], half_l, half_w)
                if d <= 0.0:
                    continue
                count += 1
                out_hit[i] = True
                out_hit[j] = True
                if d > depth[i]:
                    depth[i] = d
                    out_other[i] = j
                if d > depth[j]:
                    depth[j] = d
                    out_other[j] = i
        counts[g] = count
    return counts.sum()


detect_collisions, detect_collisions_parallel = serial_and_parallel(_detect_collisions_impl)


def _resolve_collisions_impl(
    x: np.ndarray, y: np.ndarray, yaw: np.ndarray, vx: np.ndarray, vy: np.ndarray,
    mass: np.ndarray, group_start: np.ndarray, hit: np.ndarray, other: np.ndarray,
    restitution: float, out_damage: np.ndarray, car_length: float, car_width: float,
) -> int:  # fmt: skip
    """Separate the contacts found by :func:`detect_collisions` and exchange momentum.

    For each pair (i, other[i]) (once per pair) still overlapping: push both cars apart along the
    contact normal by the penetration depth (+1 mm), shared by inverse mass; if they approach,
    apply the impulse J = (1 + e) m_red v_n along the normal (e = ``restitution``, m_red the
    reduced mass, v_n the approach speed), which conserves momentum. Damage points (TORCS scale)
    are added to both cars: 0.1 per N s of the elastic impulse 2 m_red v_n, x 1.5 for a car
    hit within 60 degrees of its nose (two 1150 kg cars: 115 points per m/s of approach speed).

    x, y [m] and vx, vy [m/s] are WORLD-frame positions and velocities, updated in place (the
    caller converts from and to car-frame velocities); yaw [rad]; mass [kg] (N,);
    ``out_damage`` (N,) accumulates. Returns the number of pairs resolved.
    """
    half_l = 0.5 * car_length
    half_w = 0.5 * car_width
    n_groups = group_start.shape[0] - 1
    counts = np.zeros(max(n_groups, 0), dtype=np.int64)
    for g in prange(n_groups):
        g0 = group_start[g]
        g1 = group_start[g + 1]
        count = 0
        for i in range(g0, g1):
            j = other[i]
            if not hit[i] or j < g0 or j >= g1 or j == i:
                continue
            if other[j] == i and j < i:
                continue  # the same pair, handled from j
            d, nx, ny = _box_contact(x[i], y[i], yaw[i], x[j], y[j], yaw[j], half_l, half_w)
            if d <= 0.0:
                continue
            count += 1
            wi = 1.0 / mass[i]
            wj = 1.0 / mass[j]
            push = (d + SEPARATION_SLOP) / (wi + wj)
            x[i] -= nx * push * wi
            y[i] -= ny * push * wi
            x[j] += nx * push * wj
            y[j] += ny * push * wj
            v_n = (vx[j] - vx[i]) * nx + (vy[j] - vy[i]) * ny
            if v_n >= 0.0:
                continue  # already separating
            m_red = 1.0 / (wi + wj)
            impulse = -(1.0 + restitution) * m_red * v_n
            vx[i] -= impulse * wi * nx
            vy[i] -= impulse * wi * ny
            vx[j] += impulse * wj * nx
            vy[j] += impulse * wj * ny
            base = DAMAGE_PER_IMPULSE * 2.0 * m_red * (-v_n)
            # Contact direction in each car's frame: +n for i, -n for j.
            front_i = nx * math.cos(yaw[i]) + ny * math.sin(yaw[i]) > 0.5
            front_j = -(nx * math.cos(yaw[j]) + ny * math.sin(yaw[j])) > 0.5
            out_damage[i] += base * (FRONT_DAMAGE_FACTOR if front_i else 1.0)
            out_damage[j] += base * (FRONT_DAMAGE_FACTOR if front_j else 1.0)
        counts[g] = count
    return counts.sum()


resolve_collisions_serial, resolve_collisions_parallel = serial_and_parallel(
    _resolve_collisions_impl
)


def resolve_collisions(
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    mass: np.ndarray | float,
    group_start: np.ndarray,
    hit: np.ndarray,
    other: np.ndarray,
    restitution: float,
    out_damage: np.ndarray,
    car_length: float = 4.8,
    car_width: float = 1.9,
    parallel: bool | None = None,
) -> int:
    """Push the overlapping pairs of :func:`detect_collisions` apart and exchange momentum.

    See :func:`resolve_collisions_serial` (the kernel). ``vx, vy`` are WORLD-frame velocities
    [m/s], updated in place with x, y [m]; ``mass`` [kg] is one value for every car or (N,);
    ``restitution`` in [0, 1]; damage points accumulate in ``out_damage`` (N,). Returns the
    number of pairs resolved.
    """
    m = np.asarray(mass, dtype=np.float64)
    if m.ndim == 0:
        m = np.full(x.shape[0], float(m))
    if parallel is None:
        parallel = x.shape[0] >= PARALLEL_MIN_CARS
    kernel = resolve_collisions_parallel if parallel else resolve_collisions_serial
    pairs = kernel(
        x, y, yaw, vx, vy, m, group_start, hit, other, float(restitution), out_damage,
        float(car_length), float(car_width),
    )  # fmt: skip
    return int(pairs)
