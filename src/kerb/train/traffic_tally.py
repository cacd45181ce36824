"""Interaction metrics of one drive among other cars: overtakes, positions and time headway."""

from __future__ import annotations

import numpy as np

from kerb.envs.core import DrivingTask
from kerb.sim import car as car_model

HEADWAY_S = 1.0
"""Time headway [s] under which a step counts as following too closely."""
MOVING_MPS = 1.0
"""Below this speed [m/s] the ego car's time headway is not defined (standing still)."""


class TrafficTally:
    """Counts, step by step, the ego car (group 0 of ``task``) passing opponents and being
    passed, and the steps it follows a car ahead in its lane closer than HEADWAY_S.

    An opponent is passed when its distance along the lap from the ego car (wrapped to
    [-L/2, L/2)) changes sign from + to - while within a quarter lap; the reverse is being
    passed. Lapping a car counts as passing it again. In its lane: the lateral offsets of the
    two cars' centres differ by less than a car width. Time headway: the bumper-to-bumper gap
    [m] to the nearest car ahead in the lane, over the ego car's speed [m/s].
    """

    def __init__(self, task: DrivingTask) -> None:
        self.task = task
        self.n = task.cars_per_group
        self.length = float(task.track.length)
        self.car_length = task.traffic_config.car_length
        self.car_width = task.traffic_config.car_width
        self.overtakes = 0
        self.overtaken = 0
        self.close_steps = 0
        self.moving_steps = 0
        self._prev: np.ndarray | None = None

    def _ahead(self) -> np.ndarray:
        w = self.task.world
        ds = (w.s[1 : self.n] - w.s[0]) % self.length
        return np.where(ds >= 0.5 * self.length, ds - self.length, ds)

    def update(self) -> None:
        """Account for the step just taken."""
        if self.n < 2:
            return
        w = self.task.world
        ds = self._ahead()
        if self._prev is not None:
            near = np.abs(ds) < 0.25 * self.length
            self.overtakes += int(np.sum((self._prev > 0.0) & (ds <= 0.0) & near))
            self.overtaken += int(np.sum((self._prev <= 0.0) & (ds > 0.0) & near))
        self._prev = ds
        v = float(w.state[0, car_model.VX])
        if v < MOVING_MPS:
            return
        self.moving_steps += 1
        in_lane = (ds > 0.0) & (np.abs(w.t[1 : self.n] - w.t[0]) < self.car_width)
        if np.any(in_lane):
            gap = float(ds[in_lane].min()) - self.car_length
            self.close_steps += int(gap / v < HEADWAY_S)

    @property
    def positions_gained(self) -> int:
        """Opponents passed minus times passed by one."""
        return self.overtakes - self.overtaken

    @property
    def close_share(self) -> float:
        """Share of the moving steps with a time headway under HEADWAY_S (0 when never moving)."""
        return self.close_steps / self.moving_steps if self.moving_steps else 0.0
