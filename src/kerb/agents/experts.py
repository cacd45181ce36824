"""The paper's demonstrator: a proportional controller that keeps the lane and limits the speed.

It reads only SCR sensors (angle, trackPos, speedX, the forward rangefinders), so the same
controller drives the embedded simulator, real TORCS and any SCR server.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kerb.sim.car import STEER_LOCK_RAD
from kerb.sim.scr_fields import COL, SLICES


@dataclass(frozen=True)
class PControllerConfig:
    """Gains and limits of the P-controller demonstrator."""

    speed_limit_kmh: float = 90.0
    """Speed the controller never exceeds on purpose [km/h]."""
    k_angle: float = 1.0
    """Steering gain on the heading error [rad of wheel angle per rad]."""
    k_track_pos: float = 0.35
    """Steering gain on trackPos [rad of wheel angle per unit trackPos]."""
    k_speed: float = 0.1
    """Throttle/brake gain on the speed error [1 per km/h]."""
    brake_decel_mps2: float = 7.0
    """Deceleration the controller plans with when the road ahead closes in [m/s^2]."""
    margin_m: float = 12.0
    """Distance kept to the road edge straight ahead when planning the speed [m]."""
    min_speed_kmh: float = 40.0
    """Target speed floor on the tightest bends [km/h]."""
    track_pos_target: float = 0.0
    """The trackPos the controller steers to: 0 the centre line, +-0.5 lanes a quarter of the
    road's width either side of it (+ to the left)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed_limit_kmh) and self.speed_limit_kmh > 0):
            raise ValueError(f"speed_limit_kmh must be > 0, got {self.speed_limit_kmh}")
        if not (math.isfinite(self.track_pos_target) and abs(self.track_pos_target) < 1.0):
            raise ValueError(
                f"track_pos_target must be in (-1, 1) (on the road), got {self.track_pos_target}"
            )


class PController:
    """Steer from angle and trackPos, throttle to a speed target that respects the limit and
    the free distance ahead (the front rangefinders)."""

    def __init__(
        self,
        config: PControllerConfig | None = None,
        track_angles_deg: tuple[float, ...] | None = None,
    ) -> None:
        self.config = config or PControllerConfig()
        angles = np.asarray(
            track_angles_deg if track_angles_deg is not None else range(-90, 91, 10), float
        )
        # Rays within 10 degrees of straight ahead estimate the free distance ahead.
        self._front = np.flatnonzero(np.abs(angles) <= 10.0)
        if self._front.size == 0:
            self._front = np.array([int(np.argmin(np.abs(angles)))])

    def target_speed_kmh(self, sensors: np.ndarray) -> np.ndarray:
        """Speed target [km/h] per car from sensor rows (G, 79)."""
        cfg = self.config
        track = sensors[:, SLICES["track"]][:, self._front]
        ahead = np.where(track.max(axis=1) < 0, 0.0, track.max(axis=1))
        free = np.maximum(ahead - cfg.margin_m, 0.0)
        v_plan = np.sqrt(2.0 * cfg.brake_decel_mps2 * free) * 3.6
        return np.clip(v_plan, cfg.min_speed_kmh, cfg.speed_limit_kmh)

    def act(self, sensors: np.ndarray) -> np.ndarray:
        """Actions (G, 3) [steer, accel, brake] from SCR sensor rows (G, 79) or one row (79,)."""
        rows = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
        cfg = self.config
        out = steer_and_pedals(rows, self.target_speed_kmh(rows), cfg.k_angle, cfg.k_track_pos,
                               cfg.k_speed, cfg.track_pos_target)  # fmt: skip
        return out if np.ndim(sensors) == 2 else out[0]


def steer_and_pedals(
    rows: np.ndarray,
    target_kmh: np.ndarray,
    k_angle: float,
    k_track_pos: float,
    k_speed: float,
    track_pos_target: float = 0.0,
) -> np.ndarray:
    """The P-controller's actions (G, 3) [steer, accel, brake] for sensor rows (G, 79): steer
    from the heading error and the offset from ``track_pos_target``, throttle or brake in
    proportion to the error to ``target_kmh`` (G,) [km/h]."""
    angle = rows[:, COL["angle"]]
    pos = rows[:, COL["trackPos"]] - track_pos_target
    steer = np.clip((k_angle * angle - k_track_pos * pos) / STEER_LOCK_RAD, -1, 1)
    err = target_kmh - rows[:, COL["speedX"]]
    accel = np.clip(k_speed * err, 0.0, 1.0)
    brake = np.clip(-k_speed * err, 0.0, 1.0)
    return np.stack([steer, accel, brake], axis=1)
