"""The traffic demonstrator: the scripted traffic driver at the wheel of the ego car.

It follows a slower car at the Intelligent Driver Model's headway, passes it in the
neighbouring lane when that lane is free ahead and behind, returns to its own lane after, and
brakes for the curves ahead within the tyres' grip (:mod:`kerb.sim.traffic.driver`). It reads
privileged state (every car's position, lane and speed and the track's curvature), so it is a
teacher for the embedded simulator, not an SCR client.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from kerb.agents.experts import PController, PControllerConfig
from kerb.envs.core import DrivingTask
from kerb.sim import car as car_model
from kerb.sim import traffic

FOLLOWER_TIME_GAP_S = 1.5
"""The follower's time headway [s]: half as much again as the opponents', room for a
student's errors."""
FOLLOWER_MIN_GAP_M = 5.0
"""The follower's standstill gap [m] (the opponents keep 3)."""
NAMED = ("traffic", "follower", "convoy")
"""The demonstrators :meth:`TrafficExpertConfig.named` builds."""
NO_CURVE_PLAN_MU = 100.0
"""The grip the driver trusts with ``curve_plan=False``: so much that no curve limits it."""
FOLLOWER_LANES = (0.5, 0.0, -0.5)
"""The follower's lanes among learnt cars only: the opponents' two and the centre line, so it
keeps the one it starts in (cars in single file start on the centre line)."""


@dataclass(frozen=True)
class TrafficExpertConfig:
    """Speed and lane of the traffic demonstrator."""

    speed_limit_kmh: float = 90.0
    """Speed limit of the task [km/h]."""
    speed_share: float = 0.98
    """Share of the limit the driver aims at on a free road (its speed loop overshoots a
    little on the way up)."""
    home_lane: int = -1
    """Lane it returns to after passing (an index into its lanes); -1: the lane nearest to
    where it starts."""
    lanes: tuple[float, ...] | None = None
    """Lane centres it drives in, fractions of the half width (+ left), where every car is
    an ego car; None, or a task with scripted opponents (whose lanes index the task's): the
    task's lanes. ``(0.0,)`` keeps it on the centre line."""
    overtake: bool | None = None
    """Whether it passes slower cars; None: as the task's opponents do."""
    time_gap_s: float | None = None
    """Time headway it keeps to the car ahead [s]; None: the task's opponents' (1 s)."""
    min_gap_m: float | None = None
    """Bumper-to-bumper gap it keeps at a standstill [m]; None: the opponents' (3 m)."""
    curve_plan: bool = True
    """Plan the speed for the curves ahead from the track's curvature and the tyres' grip;
    False leaves the curves to the P-controller's cap (``ray_speed_cap``), for cars on the
    centre line, where that plan is the one the P-controller laps every track with."""
    ray_speed_cap: bool = False
    """Also keep to the P-controller's speed plan from the front rangefinders: never more
    throttle nor less brake than the P-controller would give (a speed choice a student that
    reads only SCR sensors can see; the grip-based plan reads the track's curvature)."""

    @classmethod
    def named(cls, name: str, speed_limit_kmh: float) -> TrafficExpertConfig:
        """A named demonstrator (:data:`NAMED`) at ``speed_limit_kmh``: ``traffic`` passes as
        the task's opponents do; ``follower`` keeps the lane it starts in, follows at a longer
        headway and never passes, no faster than the P-controller's speed plan; ``convoy``
        is the follower on the centre line, its curves left to the P-controller's plan (for
        cars that start in single file)."""
        if name not in NAMED:
            raise ValueError(f"unknown traffic demonstrator {name!r}; one of {', '.join(NAMED)}")
        if name == "traffic":
            return cls(speed_limit_kmh=speed_limit_kmh)
        follower = cls(
            speed_limit_kmh=speed_limit_kmh, lanes=FOLLOWER_LANES, overtake=False,
            ray_speed_cap=True, time_gap_s=FOLLOWER_TIME_GAP_S, min_gap_m=FOLLOWER_MIN_GAP_M,
        )  # fmt: skip
        if name == "follower":
            return follower
        return dataclasses.replace(follower, lanes=(0.0,), curve_plan=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed_limit_kmh) and self.speed_limit_kmh > 0):
            raise ValueError(f"speed_limit_kmh must be > 0, got {self.speed_limit_kmh}")
        if not 0.0 < self.speed_share <= 1.0:
            raise ValueError(f"speed_share must be in (0, 1], got {self.speed_share}")
        if self.lanes is not None and (
            not self.lanes or any(not -1.0 < f < 1.0 for f in self.lanes)
        ):
            raise ValueError(f"lanes must be fractions in (-1, 1), got {self.lanes}")
        if not (self.curve_plan or self.ray_speed_cap):
            raise ValueError("curve_plan=False needs ray_speed_cap=True: something must slow "
                             "it for the curves")  # fmt: skip
        if self.lanes is not None and self.home_lane >= len(self.lanes):
            raise ValueError(
                f"home_lane {self.home_lane} is not one of the {len(self.lanes)} lanes"
            )


class TrafficExpert:
    """Actions for every ego car of a :class:`~kerb.envs.core.DrivingTask`, from its world."""

    def __init__(self, config: TrafficExpertConfig | None = None) -> None:
        self.config = config or TrafficExpertConfig()
        self._lane: np.ndarray | None = None
        self._home: np.ndarray | None = None
        self._scratch: np.ndarray | None = None
        self._traffic: tuple[object, traffic.TrafficConfig] | None = None
        self._ray_plan: tuple[object, PController] | None = None

    def traffic_config(self, task: DrivingTask) -> traffic.TrafficConfig:
        """The driver settings it drives with: the task's, with its own lanes and passing."""
        cfg = self.config
        if self._traffic is None or self._traffic[0] is not task.traffic_config:
            changes: dict[str, object] = {}
            if cfg.lanes is not None and task.config.num_opponents == 0:
                changes["lane_offsets"] = tuple(cfg.lanes)
            if cfg.overtake is not None:
                changes["overtake"] = cfg.overtake
            if cfg.time_gap_s is not None:
                changes["time_gap"] = cfg.time_gap_s
            if cfg.min_gap_m is not None:
                changes["min_gap"] = cfg.min_gap_m
            if not cfg.curve_plan:
                changes["mu_safe"] = NO_CURVE_PLAN_MU
            own = dataclasses.replace(task.traffic_config, **changes)
            self._traffic = (task.traffic_config, own)
        return self._traffic[1]

    def reset(self, task: DrivingTask, envs: np.ndarray | None = None) -> None:
        """Forget the lanes of ``envs`` (default: all): after an episode starts they drive in
        the lane nearest to them again."""
        self._ensure(task)
        assert self._lane is not None and self._home is not None
        rows = task.ego if envs is None else task.ego[np.asarray(envs)]
        self._lane[rows] = -1
        self._home[rows] = -1

    def act(self, task: DrivingTask) -> np.ndarray:
        """Env actions (G, action_dim) of every ego car, in the task's action layout."""
        self._ensure(task)
        assert self._lane is not None and self._home is not None and self._scratch is not None
        fresh = task.steps == 0
        if np.any(fresh):  # episodes that have just started: lanes from where the cars are
            self.reset(task, np.flatnonzero(fresh))
        w = task.world
        st = w.state
        ego = task.ego
        target = task.opponent_target_speed.copy()
        target[ego] = self.config.speed_share * self.config.speed_limit_kmh / 3.6
        lane = task.opponent_lane.copy()
        lane[ego] = self._lane[ego]
        home = task.opponent_home_lane.copy()
        unset = self._home[ego] < 0
        if self.config.home_lane >= 0:
            self._home[ego[unset]] = self.config.home_lane
        else:
            self._home[ego[unset]] = self._nearest_lane(task, ego[unset])
        home[ego] = self._home[ego]
        rows = self._scratch
        rows[:] = 0.0
        traffic.opponent_actions(
            task.track.table, task.track.length, w.group_start, st[:, car_model.X],
            st[:, car_model.Y], st[:, car_model.YAW], st[:, car_model.VX], w.s, w.t, w.piece,
            target, lane, self.traffic_config(task), rows, home_lane=home, learnt=task.learnt_cars,
            egos=True,
        )  # fmt: skip
        self._lane[ego] = lane[ego]
        if self.config.ray_speed_cap:
            capped = self._ray_planner(task).act(w.sensors[ego])
            rows[ego, car_model.A_ACCEL] = np.minimum(rows[ego, car_model.A_ACCEL], capped[:, 1])
            rows[ego, car_model.A_BRAKE] = np.maximum(rows[ego, car_model.A_BRAKE], capped[:, 2])
        return env_actions(task, rows[ego])

    def _ray_planner(self, task: DrivingTask) -> PController:
        """The P-controller's speed plan over the task's own rangefinder angles."""
        angles = task.config.track_angles_deg
        if self._ray_plan is None or self._ray_plan[0] != angles:
            limit = PControllerConfig(speed_limit_kmh=self.config.speed_limit_kmh)
            self._ray_plan = (angles, PController(limit, track_angles_deg=angles))
        return self._ray_plan[1]

    def _nearest_lane(self, task: DrivingTask, cars: np.ndarray) -> np.ndarray:
        """Index of the lane centre nearest to each car's lateral offset."""
        offsets = self.traffic_config(task).lane_offset_array
        half = 0.5 * task.track.width_at(task.world.s[cars] % task.track.length)
        centres = offsets[None, :] * half[:, None]
        return np.argmin(np.abs(centres - task.world.t[cars][:, None]), axis=1).astype(np.int64)

    def _ensure(self, task: DrivingTask) -> None:
        n = task.world.state.shape[0]
        if self._lane is None or self._lane.shape[0] != n:
            self._lane = np.full(n, -1, dtype=np.int64)
            self._home = np.full(n, -1, dtype=np.int64)
            self._scratch = np.zeros((n, task.world.actions.shape[1]))


def env_actions(task: DrivingTask, rows: np.ndarray) -> np.ndarray:
    """Car action rows (G, 5) [steer, accel, brake, gear, clutch] as the task's env actions:
    [steer, pedal] or [steer, accel, brake], then the gear when the task shifts by hand."""
    steer = rows[:, car_model.A_STEER]
    accel = rows[:, car_model.A_ACCEL]
    brake = rows[:, car_model.A_BRAKE]
    cols = [steer, accel - brake] if task.config.pedal else [steer, accel, brake]
    if task.manual_gear:
        cols.append(rows[:, car_model.A_GEAR])
    out = np.stack(cols, axis=1)
    return np.clip(out, task.action_low64, task.action_high64)
