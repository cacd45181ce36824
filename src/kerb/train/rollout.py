"""Driving a controller for whole laps on the embedded simulator, with the metrics of
``kerb drive`` (docs/design.md)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np

from kerb.envs.driving_env import DrivingEnv
from kerb.sim import car as car_model
from kerb.train.traffic_tally import TrafficTally

Controller = Callable[[np.ndarray, DrivingEnv], np.ndarray]
"""Maps (observation, the unwrapped env) to an action."""


@dataclass
class DriveRecord:
    """What happened in one drive: metrics plus the trajectory and frames if asked for.

    ``distance_m`` is the env's own ``dist_raced_m`` at the end of the episode: the net progress
    of the ego car along the track centreline [m] (the change of its distance from the start
    line summed over the steps, so driving backwards subtracts, a lap adds the track length, and
    an offset from the centreline in a bend does not lengthen it). An env whose info has no
    ``dist_raced_m`` gets the integral of ``speed_kmh`` / 3.6 * dt instead.

    ``collisions`` is the env's ``collisions`` at the end of the episode: the number of control
    steps (50 Hz by default) in whose physics update the ego car's rectangle overlapped another
    car's (detected before the pair is pushed apart), as the step kernel counts them: +1 per
    step with ``info["collision"]``. One sustained contact (pushing a car along) therefore
    counts once per step in contact, not once. ``collision_events`` counts the contacts
    instead: the steps in contact that follow a step without contact (the rising edges of
    ``info["collision"]``; touching a second car while still touching the first is no new
    event). Both are 0 on envs without opponents, as are ``overtakes`` (opponents passed),
    ``overtaken`` (times passed by one) and ``headway_below_1s_share`` (share of the moving
    steps following a car in the lane closer than 1 s), counted by
    :class:`kerb.train.traffic_tally.TrafficTally`.
    """

    track: str
    track_length_m: float
    laps: int
    lap_times_s: list[float]
    off_track_steps: int
    steps: int
    sim_time_s: float
    wall_time_s: float
    mean_speed_kmh: float
    max_speed_kmh: float
    mean_abs_track_pos: float
    max_abs_track_pos: float
    steer_jerk: float
    lateral_accel_mean: float
    terminated: bool
    truncated: bool
    speed_limit_kmh: float | None
    total_reward: float
    distance_m: float = 0.0
    collisions: int = 0
    collision_events: int = 0
    overtakes: int = 0
    overtaken: int = 0
    headway_below_1s_share: float = 0.0
    end: str = "running"
    """Why the episode ended (:meth:`kerb.envs.core.DrivingTask.end_reason`)."""
    end_at_m: float = 0.0
    """Distance from the start line where it ended [m]."""
    trajectory: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 2)))
    speeds_kmh: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    frames: list[np.ndarray] = field(repr=False, default_factory=list)

    def summary(self) -> dict[str, object]:
        """The JSON of ``kerb drive``."""
        return {
            "track": self.track,
            "track_length_m": round(self.track_length_m, 2),
            "laps": self.laps,
            "lap_time_s": round(self.lap_times_s[-1], 3) if self.lap_times_s else None,
            "lap_times_s": [round(t, 3) for t in self.lap_times_s],
            "off_track": self.off_track_steps > 0,
            "off_track_steps": self.off_track_steps,
            "mean_speed_kmh": round(self.mean_speed_kmh, 2),
            "max_speed_kmh": round(self.max_speed_kmh, 2),
            "speed_limit_kmh": self.speed_limit_kmh,
            "mean_abs_track_pos": round(self.mean_abs_track_pos, 4),
            "max_abs_track_pos": round(self.max_abs_track_pos, 4),
            "steer_jerk": round(self.steer_jerk, 5),
            "steps": self.steps,
            "sim_time_s": round(self.sim_time_s, 2),
            "wall_time_s": round(self.wall_time_s, 3),
            "terminated": self.terminated,
            "truncated": self.truncated,
            "end": self.end,
            "end_at_m": round(self.end_at_m, 1),
            "total_reward": round(self.total_reward, 3),
            "distance_m": round(self.distance_m, 2),
            "collisions": self.collisions,
            "collision_events": self.collision_events,
            "collision_events_per_km": (
                round(self.collision_events / (self.distance_m / 1000.0), 4)
                if self.distance_m > 0
                else None
            ),
            "overtakes": self.overtakes,
            "positions_gained": self.overtakes - self.overtaken,
            "headway_below_1s_share": round(self.headway_below_1s_share, 4),
        }


def drive(
    env: gym.Env,
    controller: Controller,
    *,
    seed: int = 0,
    record_every: int = 0,
    speed_limit_kmh: float | None = None,
    steer_of: Callable[[np.ndarray], float] | None = None,
) -> DriveRecord:
    """Run one episode of ``env`` (a kerb env, possibly wrapped, e.g. in TiledActions) with
    ``controller``; keep every ``record_every``-th frame. ``steer_of`` maps an action to its
    steering command (default: the action's first component)."""
    base: DrivingEnv = env.unwrapped
    state = base.world.state
    obs, info = env.reset(seed=seed)
    task = getattr(base, "task", None)
    tally = TrafficTally(task) if task is not None and task.config.num_opponents else None
    xs, speeds, track_pos, steers, lateral = [], [], [], [], []
    frames: list[np.ndarray] = []
    lap_times: list[float] = []
    off = 0
    total = 0.0
    laps_seen = 0
    terminated = truncated = False
    dt = base.world.config.dt_s
    integrated_m = 0.0
    events = 0
    in_contact = False
    start = time.perf_counter()
    steps = 0
    while not (terminated or truncated):
        action = controller(obs, base)
        obs, reward, terminated, truncated, info = env.step(action)
        steps += 1
        total += reward
        if tally is not None:
            tally.update()
        st = state[0]
        xs.append((st[car_model.X], st[car_model.Y]))
        speeds.append(info["speed_kmh"])
        track_pos.append(info["track_pos"])
        lateral.append(st[car_model.ACCEL_Y])
        steers.append(steer_of(action) if steer_of else float(np.asarray(action).ravel()[0]))
        off += int(info["off_track"])
        integrated_m += info["speed_kmh"] / 3.6 * dt
        hit = bool(info.get("collision", False))
        events += int(hit and not in_contact)
        in_contact = hit
        if info["laps"] > laps_seen:
            laps_seen = info["laps"]
            lap_times.append(info["lap_time_s"])
        if record_every and steps % record_every == 0:
            frames.append(base.render())
    wall = time.perf_counter() - start
    end = base.task.end_reason(0, terminated, truncated) if steps else "running"
    speeds_a = np.asarray(speeds)
    pos_a = np.abs(np.asarray(track_pos))
    steer_a = np.asarray(steers)
    return DriveRecord(
        track=base.track.name,
        track_length_m=base.track.length,
        laps=laps_seen,
        lap_times_s=lap_times,
        off_track_steps=off,
        steps=steps,
        sim_time_s=steps * dt,
        wall_time_s=wall,
        mean_speed_kmh=float(speeds_a.mean()) if steps else 0.0,
        max_speed_kmh=float(speeds_a.max()) if steps else 0.0,
        mean_abs_track_pos=float(pos_a.mean()) if steps else 0.0,
        max_abs_track_pos=float(pos_a.max()) if steps else 0.0,
        steer_jerk=float(np.abs(np.diff(steer_a)).mean()) if steps > 1 else 0.0,
        lateral_accel_mean=float(np.abs(lateral).mean()) if steps else 0.0,
        terminated=bool(terminated),
        truncated=bool(truncated),
        speed_limit_kmh=speed_limit_kmh,
        total_reward=total,
        distance_m=float(info["dist_raced_m"]) if "dist_raced_m" in info else integrated_m,
        collisions=int(info.get("collisions", 0)),
        collision_events=events,
        overtakes=tally.overtakes if tally else 0,
        overtaken=tally.overtaken if tally else 0,
        headway_below_1s_share=tally.close_share if tally else 0.0,
        end=end,
        end_at_m=float(info["dist_from_start_m"]) if steps else 0.0,
        trajectory=np.asarray(xs).reshape(-1, 2),
        speeds_kmh=speeds_a,
        frames=frames,
    )


EXPERTS = ("pcontroller", "speedprofile", "racingline", "traffic", "follower", "convoy")
"""The demonstrators ``kerb drive --expert`` drives: the paper's P-controller (SCR sensors
only), the speed-profile driver (:class:`kerb.agents.speed_profile.SpeedProfileDriver`: the
track's map and the SCR sensors, near the grip limit), its sibling on a racing line
(:class:`kerb.agents.racing_line.RacingLineDriver`, faster), the traffic driver
(:class:`kerb.agents.traffic_expert.TrafficExpert`, privileged) and the traffic driver kept
in its lane (``follower``: it follows, never passes) and on the centre
line (``convoy``, for cars in single file); see :meth:`TrafficExpertConfig.named`."""

OPPONENT_SPEED_SHARE = (0.6, 0.8)
"""Opponents' target speeds in a drive, as shares of the speed limit (the traffic target)."""


def demonstrator(expert: str, speed_limit_kmh: float | None) -> Controller:
    """The controller of demonstrator ``expert`` (:data:`EXPERTS`) at ``speed_limit_kmh``
    (None: :data:`kerb.agents.demos.DEFAULT_SPEED_LIMIT_KMH`, and for the speed-profile
    driver its top speed):
    (observation, env) -> the env's action, in its layout (the P-controller and the
    speed-profile driver read the env's SCR sensors, the latter also its track; the traffic
    drivers its task)."""
    from kerb.agents.demos import DEFAULT_SPEED_LIMIT_KMH, expert_to_env_actions
    from kerb.agents.experts import PController, PControllerConfig
    from kerb.agents.speed_profile import MAP_DRIVERS, map_driver
    from kerb.agents.traffic_expert import TrafficExpert, TrafficExpertConfig

    if expert not in EXPERTS:
        raise ValueError(f"unknown expert {expert!r}; the experts: {', '.join(EXPERTS)}")
    if expert in MAP_DRIVERS:
        current: list = []

        def follow_profile(_obs: np.ndarray, e: DrivingEnv) -> np.ndarray:
            track = e.world.track
            if not current or current[0].track is not track:  # a new track: its profile
                current[:] = [map_driver(expert, track, e.task.car_params, speed_limit_kmh)]
            rows = current[0].act(e.scr_sensors()[None])
            return expert_to_env_actions(rows, pedal=bool(e.task.config.pedal))[0]

        return follow_profile
    if speed_limit_kmh is None:
        speed_limit_kmh = DEFAULT_SPEED_LIMIT_KMH
    if expert != "pcontroller":
        driver = TrafficExpert(TrafficExpertConfig.named(expert, speed_limit_kmh))
        return lambda _obs, e: driver.act(e.task)[0]
    p_controller = PController(PControllerConfig(speed_limit_kmh=speed_limit_kmh))

    def p_control(_obs: np.ndarray, e: DrivingEnv) -> np.ndarray:
        rows = p_controller.act(e.scr_sensors()[None])
        return expert_to_env_actions(rows, pedal=bool(e.task.config.pedal))[0]

    return p_control


def expert_drive(
    track: str,
    laps: int,
    speed_limit_kmh: float | None,
    render: Path | None,
    seed: int = 0,
    *,
    expert: str = "pcontroller",
    env_id: str = "kerb/LaneKeeping-v0",
    opponent_speed_kmh: tuple[float, float] | None = None,
    car: str | None = None,
) -> tuple[dict, DriveRecord]:
    """Drive a demonstrator (:data:`EXPERTS`) for ``laps`` laps from the start line of
    ``track`` in env ``env_id``; (summary, record). ``speed_limit_kmh`` None: no limit for the
    speed-profile driver, :data:`kerb.agents.demos.DEFAULT_SPEED_LIMIT_KMH` for the others.
    Among opponents (an env with ``num_opponents``) their target speeds are drawn in
    ``opponent_speed_kmh`` [km/h], by default :data:`OPPONENT_SPEED_SHARE` of the limit.
    ``car`` picks the car model (the env's ``car`` keyword; None: the env id's)."""
    from kerb.train.config import env_spec_kwargs

    if expert not in EXPERTS:
        raise ValueError(f"unknown expert {expert!r}; the experts: {', '.join(EXPERTS)}")
    kwargs = {k: v for k, v in env_spec_kwargs(env_id).items() if k != "pixels"}
    if speed_limit_kmh is None and expert not in ("speedprofile", "racingline"):
        from kerb.agents.demos import DEFAULT_SPEED_LIMIT_KMH

        speed_limit_kmh = DEFAULT_SPEED_LIMIT_KMH
    if car is not None:
        kwargs["car"] = car
    if kwargs.get("num_opponents") and speed_limit_kmh is not None:
        lo, hi = OPPONENT_SPEED_SHARE
        kwargs["opponent_speed_kmh"] = opponent_speed_kmh or (
            lo * speed_limit_kmh,
            hi * speed_limit_kmh,
        )
    env = DrivingEnv(
        render_mode="rgb_array" if render else None,
        **{
            **kwargs,
            "track": track,
            "start": "start_line",
            "max_laps": laps,
            "max_steps": max(15000, int(laps * 400 * 50)),
            "speed_limit_kmh": speed_limit_kmh,
        },
    )
    controller = demonstrator(expert, speed_limit_kmh)
    record = drive(
        env,
        controller,
        seed=seed,
        record_every=4 if render else 0,
        speed_limit_kmh=speed_limit_kmh,
    )
    if render:
        from kerb.sim.render import write_gif

        write_gif(record.frames, render, fps=12)
    summary = {"expert": expert, "env": env_id, "car": env.task.config.car, **record.summary()}
    return summary, record
