"""kerb's car among slower SCR cars in real TORCS (``kerb torcs race``).

One headless TORCS race (:class:`kerb.torcs.bridge.HeadlessRace`) with kerb's car last on the
grid, ahead of it one SCR car per ``pcontroller`` opponent and, at the front, TORCS's own robots
named among the opponents (``berniw``, ``bt``, ``inferno``, ...: each module's drivers in the
SCR car car1-stock1 first; ``berniw:2`` is two of them). The robots drive themselves inside
TORCS; the bridge's car log (TORCS's own race state) gives their laps, lap times, damage,
off-road time and final positions. A trained run's policy (``--policy
DIR``) drives kerb's car through ``kerb/TorcsSCR-v0`` with the run's observations and action
layout; without one, the P-controller demonstrator does, at the full limit. Each opponent
(``pcontroller``) is the P-controller in its own thread, holding a lane a quarter of the road's
width left or right of the centre line (the side its grid slot is on) at a speed limit drawn
uniformly in ``opponent_speed_share`` of kerb's car's limit. The P-controllers do not follow
one another, so the draws are sorted: a car further up the grid is never slower than one
behind it, and no opponent catches another.

TORCS steps in lockstep (it waits for every car's answer), so the race is the same whatever the
machine's load. Per car the report gives laps, lap times, off-track steps, TORCS's ``damage``
at the end and the number of its increases (contacts), mean speed and race positions; for
kerb's car also the closest opponent seen (the SCR opponents sensor) and overtakes (drops of
``racePos``).
"""

from __future__ import annotations

import dataclasses
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from kerb.agents.experts import PController, PControllerConfig
from kerb.envs.scr_env import CLIENT_OPTIONS
from kerb.errors import ConfigError
from kerb.sim.scr_fields import COL, SLICES
from kerb.torcs import bridge
from kerb.torcs.robots import STOCK_CAR, Robot, installed_robots, run_robot_race
from kerb.train.config import env_spec_kwargs
from kerb.train.evaluate import check_observations, eval_steps_per_lap, load_agent

SCR_ENV_ID = "kerb/TorcsSCR-v0"
LANE_TRACK_POS = 0.5
"""Opponents' lanes: trackPos +-0.5, a quarter of the road's width either side of the centre."""
DEFAULT_SPEED_LIMIT_KMH = 90.0
"""The limit the opponents' shares apply to when the run has none [km/h]."""
IDLE_EXIT_S = 30.0
"""TORCS quits by itself this long after the last client datagram (no orphan race)."""


OPPONENT_DRIVERS = ("pcontroller",)
"""SCR opponents ``kerb torcs race`` can field: the P-controller as an SCR client in a lane.
Any other name is a TORCS robot module (:mod:`kerb.torcs.robots`), checked when the race
starts against the installed robots."""
ROBOTS_ALONE = ("berniw", "bt")
"""The field of ``kerb torcs race`` without a policy and without ``--opponents``."""
_ROBOT_NAME = re.compile(r"[a-z][a-z0-9_]*")
DT_S = 0.02
"""Simulated time per SCR step [s]."""


def parse_opponents(text: str) -> tuple[str, ...]:
    """``--opponents``: comma-separated drivers, each ``NAME`` or ``NAME:COUNT``
    (``pcontroller:4`` is four P-controllers); ValueError naming a bad item."""
    out: list[str] = []
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, _, count = item.partition(":")
        if not _ROBOT_NAME.fullmatch(name):
            raise ValueError(
                f"bad opponent {name!r}: pcontroller or a TORCS robot module (berniw, bt, ...)"
            )
        try:
            k = int(count) if count else 1
        except ValueError:
            raise ValueError(f"bad opponent count in {item!r}: write NAME:COUNT") from None
        if k < 0:
            raise ValueError(f"bad opponent count in {item!r}: it must be >= 0")
        out += [name] * k
    return tuple(out)


@dataclass(frozen=True)
class TorcsRaceConfig:
    """What ``kerb torcs race`` runs."""

    track: str = "g-track-1"
    laps: int = 3
    """Laps kerb's car drives; the TORCS race is longer so it never ends first (see
    :func:`race_in_torcs`)."""
    opponents: tuple[str, ...] = ("pcontroller",) * 4
    """The opponents' drivers, car 0 (the front of the grid) first."""
    opponent_speed_share: tuple[float, float] = (0.6, 0.8)
    """Range of the opponents' speed limits, as shares of kerb's car's limit."""
    seed: int = 0
    """Seeds the opponents' speed draws."""
    port: int = bridge.DEFAULT_PORT
    """UDP port of car 0 (the leading opponent); car i listens on port + i."""
    wall_limit_s: float = 900.0
    """The race is stopped after this much wall time [s]."""

    def __post_init__(self) -> None:
        if self.laps < 1:
            raise ValueError(f"laps must be >= 1, got {self.laps}")
        if len(self.opponents) > bridge.MAX_CARS - 1:
            raise ValueError(
                f"at most {bridge.MAX_CARS - 1} opponents (the bridge has {bridge.MAX_CARS} "
                f"cars), got {len(self.opponents)}"
            )
        bad = [o for o in self.opponents if not _ROBOT_NAME.fullmatch(o)]
        if bad:
            raise ValueError(
                f"bad opponent(s) {bad}: pcontroller or a TORCS robot module (berniw, bt, ...)"
            )
        low, high = self.opponent_speed_share
        if not 0.0 < low <= high <= 1.5:
            raise ValueError(
                f"opponent_speed_share must be LOW HIGH with 0 < LOW <= HIGH <= 1.5, "
                f"got {self.opponent_speed_share}"
            )
        if not self.wall_limit_s > 0:
            raise ValueError(f"wall_limit_s must be > 0, got {self.wall_limit_s}")


@dataclass
class CarLog:
    """What one car's sensors said, step by step."""

    driver: str
    lap_times_s: list[float] = field(default_factory=list)
    speeds: list[float] = field(default_factory=list)
    off_track_steps: int = 0
    damage: float = 0.0
    contacts: int = 0
    race_pos: list[int] = field(default_factory=list)
    nearest_opponent_m: float = float("inf")
    steps: int = 0
    error: str | None = None
    _prev_cur_lap: float = 0.0
    _started: bool = False

    def see(self, row: np.ndarray) -> None:
        cur = float(row[COL["curLapTime"]])
        # A lap ends where curLapTime restarts; it reads a few ms below 0 at the crossing.
        if cur < self._prev_cur_lap and row[COL["lastLapTime"]] > 0.0:
            self.lap_times_s.append(round(float(row[COL["lastLapTime"]]), 3))
        self._prev_cur_lap = cur
        self._started = self._started or cur >= 0.0
        if not self._started:  # on the grid, before the start
            return
        self.steps += 1
        self.speeds.append(float(row[COL["speedX"]]))
        self.off_track_steps += bool(abs(row[COL["trackPos"]]) > 1.0)
        damage = float(row[COL["damage"]])
        self.contacts += damage > self.damage
        self.damage = max(self.damage, damage)
        pos = int(round(row[COL["racePos"]]))
        if not self.race_pos or self.race_pos[-1] != pos:
            self.race_pos.append(pos)
        self.nearest_opponent_m = min(
            self.nearest_opponent_m, float(row[SLICES["opponents"]].min())
        )

    def summary(self) -> dict[str, Any]:
        drops = np.diff(self.race_pos) if len(self.race_pos) > 1 else np.zeros(0)
        return {
            "driver": self.driver,
            "position": self.race_pos[-1] if self.race_pos else None,
            "laps": len(self.lap_times_s),
            "lap_times_s": self.lap_times_s,
            "best_lap_s": min(self.lap_times_s) if self.lap_times_s else None,
            "off_track_s": round(self.off_track_steps * DT_S, 2),
            "off_track_steps": self.off_track_steps,
            "damage": self.damage,
            "contacts": self.contacts,
            "mean_speed_kmh": round(float(np.mean(self.speeds)), 2) if self.speeds else None,
            "race_pos_start": self.race_pos[0] if self.race_pos else None,
            "race_pos_end": self.race_pos[-1] if self.race_pos else None,
            "overtakes": int(-drops[drops < 0].sum()),
            "overtaken": int(drops[drops > 0].sum()),
            "steps": self.steps,
            "error": self.error,
        }


Act = Callable[[np.ndarray, Any], np.ndarray]
"""A driver: (observation, the TorcsSCR env) -> action."""


def scr_env(port: int, **options: Any) -> gym.Env:
    """``kerb/TorcsSCR-v0`` on ``port`` with ``options``: 30 s to connect, 10 s per reply."""
    return gym.make(
        SCR_ENV_ID,
        port=port,
        connect_timeout_s=30.0,
        reply_timeout_s=10.0,
        disable_env_checker=True,
        **options,
    )


def held_at_start(act: Act) -> Act:
    """``act``, except while ``curLapTime`` < 0: then no throttle and full brake, without
    asking ``act`` (TORCS holds the cars on the grid for 0.98 s in neutral; throttle there only
    revs the engine, and a recurrent policy would remember the wait)."""

    def held(obs: np.ndarray, base: Any) -> np.ndarray:
        if base.scr_sensors()[COL["curLapTime"]] >= 0.0:
            return act(obs, base)
        hold = np.zeros(base.action_space.shape, dtype=np.float32)
        if base.config.pedal:
            hold[1] = -1.0
        else:
            hold[2] = 1.0
        return hold

    return held


def opponent_limits_kmh(cfg: TorcsRaceConfig, limit_kmh: float) -> list[float]:
    """The opponents' speed limits [km/h], car 0 (the front of the grid) first: uniform draws
    in ``opponent_speed_share`` of ``limit_kmh``, sorted from fast to slow."""
    low, high = cfg.opponent_speed_share
    n = len(cfg.opponents)
    draws = np.random.default_rng(cfg.seed).uniform(low, high, size=n) * limit_kmh
    return [round(float(v), 2) for v in sorted(draws, reverse=True)]


def _drive_opponent(port: int, limit_kmh: float, log: CarLog, stop: threading.Event) -> None:
    """Thread body: one P-controller car in its lane until the race restarts or ends."""
    env = scr_env(
        port,
        max_steps=10**9,
        no_progress_steps=10**9,
        terminate_off_track=False,
        obs_keys="default",
    )
    try:
        env.reset()
        base = env.unwrapped
        side = 1.0 if base.scr_sensors()[COL["trackPos"]] >= 0.0 else -1.0
        pc = PController(
            PControllerConfig(speed_limit_kmh=limit_kmh, track_pos_target=side * LANE_TRACK_POS)
        )
        act = held_at_start(lambda _obs, e: pc.act(e.scr_sensors()).astype(np.float32))
        obs = None
        while not stop.is_set():
            log.see(base.scr_sensors())
            obs, _, _, _, info = env.step(act(obs, base))
            if "scr_event" in info:
                break
    except Exception as err:  # noqa: BLE001  (reported in the car's summary)
        log.error = f"{type(err).__name__}: {err}"
    finally:
        env.close()


def _policy_driver(
    run_dir: str | Path, checkpoint: str | int, laps: int, max_steps: int
) -> tuple[Act, dict[str, Any], str, dict[str, Any]]:
    """A run's policy: its act, the TorcsSCR options of its observations and actions, the
    driver's name and what the report says of the run."""
    agent, train_cfg = load_agent(run_dir, checkpoint)
    if agent.discrete:
        raise ConfigError(
            f"kerb torcs race drives continuous-action policies; {train_cfg.algo} acts on tiles"
        )
    trained = {**env_spec_kwargs(train_cfg.env_id), **train_cfg.env_options}
    options = {k: v for k, v in trained.items() if k in CLIENT_OPTIONS}
    options.update(max_laps=laps, max_steps=max_steps)
    env = scr_env(bridge.DEFAULT_PORT, **options)  # no socket: only its spaces are read
    try:
        check_observations(agent, env, SCR_ENV_ID)
    finally:
        env.close()
    start = getattr(agent, "start_episodes", None)
    if start is not None:
        start(np.ones(1, dtype=np.bool_))

    def act(obs: np.ndarray, _env: Any) -> np.ndarray:
        return agent.act(np.asarray(obs, dtype=np.float32)[None], explore=False)[0]

    about = {"policy": str(run_dir), "checkpoint": checkpoint, "algo": train_cfg.algo,
             "env_id": train_cfg.env_id}  # fmt: skip
    return act, options, f"policy {run_dir} ({train_cfg.algo})", about


def _pcontroller_driver(
    laps: int, max_steps: int
) -> tuple[Act, dict[str, Any], str, dict[str, Any]]:
    """The P-controller demonstrator at the full limit on the centre line."""
    pc = PController(PControllerConfig(speed_limit_kmh=DEFAULT_SPEED_LIMIT_KMH))
    options = {"max_laps": laps, "max_steps": max_steps,
               "speed_limit_kmh": DEFAULT_SPEED_LIMIT_KMH}  # fmt: skip

    def act(_obs: np.ndarray, env: Any) -> np.ndarray:
        return pc.act(env.scr_sensors()).astype(np.float32)

    return act, options, "pcontroller", {"policy": None}


def field_robots(names: list[str], robots: list[Robot]) -> list[Robot]:
    """The robot drivers of ``names`` (a module named k times gets its first k drivers, those
    in the SCR car first); ValueError naming what is installed."""
    out: list[Robot] = []
    for module in dict.fromkeys(names):
        want = names.count(module)
        mine = sorted((r for r in robots if r.module == module),
                      key=lambda r: (r.car != STOCK_CAR, r.idx))  # fmt: skip
        if not mine:
            have = ", ".join(sorted({r.module for r in robots})) or "none"
            raise ValueError(f"unknown opponent {module!r}: pcontroller or a TORCS robot ({have})")
        if want > len(mine):
            raise ValueError(f"robot {module} has {len(mine)} driver(s), {want} asked")
        out += mine[:want]
    return out


def robot_summary(robot: Robot, car: int, log: list[dict[str, Any]]) -> dict[str, Any]:
    """A robot's entry of the report from the bridge's car log, ``car`` its index in the race
    (its slot in the drivers list): its lap records in order, and its position, damage and
    off-road time from its end record (``end_logged``), else from its last lap record; None
    where the log holds nothing of it."""
    mine = [r for r in log if r["car"] == car and r["module"] == robot.module]
    laps = [round(float(r["last_lap_s"]), 3) for r in mine if r["event"] == "lap"]
    ends = [r for r in mine if r["event"] == "end"]
    last = (ends or mine or [None])[-1]
    return {
        "driver": robot.name,
        "robot": robot.spec,
        "car": robot.car,
        "position": None if last is None else int(last["position"]),
        "laps": len(laps),
        "lap_times_s": laps,
        "best_lap_s": min(laps) if laps else None,
        "off_track_s": None if last is None else float(last["off_track_s"]),
        "damage": None if last is None else float(last["damage"]),
        "end_logged": bool(ends),
        "contacts": None,
        "mean_speed_kmh": None,
        "race_pos_start": car + 1,
        "error": None if mine else "the car log holds nothing of this robot",
    }


def wait_for_end_records(
    race: bridge.HeadlessRace, wanted: bool, timeout_s: float = 5.0
) -> list[dict[str, Any]]:
    """The race's car log once the bridge wrote its end records (``wanted``: robots raced; at
    most ``timeout_s`` of waiting, then what the log holds)."""
    deadline = time.monotonic() + (timeout_s if wanted else 0.0)
    while True:
        log = race.car_log()
        if any(r["event"] == "end" for r in log) or time.monotonic() >= deadline:
            return log
        time.sleep(0.05)


def race_in_torcs(
    cfg: TorcsRaceConfig, run_dir: str | Path | None = None, checkpoint: str | int = "auto"
) -> dict[str, Any]:
    """Race kerb's car (a run's policy, or the P-controller without ``run_dir``) among
    ``cfg.opponents`` in real TORCS (see the module docstring); the report as a JSON-ready
    dict, kerb's car first in ``cars``."""
    max_steps = cfg.laps * eval_steps_per_lap(cfg.track)
    if run_dir is None:
        drive, options, name, about = _pcontroller_driver(cfg.laps, max_steps)
    else:
        drive, options, name, about = _policy_driver(run_dir, checkpoint, cfg.laps, max_steps)
    act = held_at_start(drive)
    limit = float(options.get("speed_limit_kmh") or DEFAULT_SPEED_LIMIT_KMH)
    scripted = [o for o in cfg.opponents if o in OPPONENT_DRIVERS]
    robot_names = [o for o in cfg.opponents if o not in OPPONENT_DRIVERS]
    robots = field_robots(robot_names, installed_robots()) if robot_names else []
    limits = opponent_limits_kmh(dataclasses.replace(cfg, opponents=tuple(scripted)), limit)
    n = len(scripted)
    ego = CarLog(name)
    logs = [CarLog(driver) for driver in scripted]
    # TORCS ends the race for everyone once its leader has done the race's laps: one more than
    # kerb's car drives, or, with TORCS's robots (racing at twice the P-controller's speed),
    # three times as many and one (a robot's fuel load follows the race's length).
    race_laps = cfg.laps * 3 + 1 if robots else cfg.laps + 1
    race = bridge.HeadlessRace(
        cfg.track,
        laps=race_laps,
        port=cfg.port,
        cars=n + 1,
        races=1,
        idle_exit_s=IDLE_EXIT_S,
        robots=[(r.module, r.idx) for r in robots],
    )
    car_log: list[dict[str, Any]] = []
    stop = threading.Event()
    t0 = time.perf_counter()
    end = "race over"
    info: dict[str, Any] = {}
    with race:
        ports = race.ports
        threads = [
            threading.Thread(
                target=_drive_opponent,
                args=(ports[i], limits[i], logs[i], stop),
                name=f"kerb-opponent-{i}",
                daemon=True,
            )
            for i in range(n)
        ]
        for t in threads:
            t.start()
        env = scr_env(ports[-1], **options)
        try:
            obs, _ = env.reset()
            base = env.unwrapped
            terminated = truncated = False
            while not (terminated or truncated):
                ego.see(base.scr_sensors())
                obs, _, terminated, truncated, info = env.step(act(obs, base))
                if time.perf_counter() - t0 > cfg.wall_limit_s:
                    end = f"stopped after the wall limit of {cfg.wall_limit_s:g} s"
                    break
            ego.see(base.scr_sensors())
            if terminated:
                end = "off the road" if info.get("off_track") else "terminated"
            elif info.get("scr_event"):
                end = f"TORCS sent ***{info['scr_event']}***"
            elif info.get("laps", 0) >= cfg.laps:
                end = f"drove {cfg.laps} lap(s)"
        except Exception as err:  # noqa: BLE001  (reported; the race is stopped below)
            ego.error = f"{type(err).__name__}: {err}"
        finally:
            stop.set()
            env.close()  # meta 1: TORCS restarts, and the opponents' clients see it
            for t in threads:
                t.join(timeout=15.0)
            car_log = wait_for_end_records(race, bool(robots))
    wall = time.perf_counter() - t0
    if ego.error:
        end = "error"
    cars_out = [ego.summary(), *(log.summary() for log in logs)]
    for out, lim in zip(cars_out[1:], limits, strict=True):
        out["speed_limit_kmh"] = lim
    cars_out += [robot_summary(r, k, car_log) for k, r in enumerate(robots)]
    for k, out in enumerate(cars_out):
        out["kerb_car"] = k == 0
    me = cars_out[0]
    me["nearest_opponent_m"] = (
        round(ego.nearest_opponent_m, 2) if np.isfinite(ego.nearest_opponent_m) else None
    )
    return {
        **about,
        "track": cfg.track,
        "laps_asked": cfg.laps,
        "opponents": list(cfg.opponents),
        "opponent_speed_share": list(cfg.opponent_speed_share),
        "speed_limit_kmh": options.get("speed_limit_kmh"),
        "opponent_speed_base_kmh": limit,
        "seed": cfg.seed,
        "ports": ports,
        "end": end,
        "robots": [r.spec for r in robots],
        "every_car_undamaged": all(c["damage"] == 0.0 for c in cars_out),
        "torcs_race_laps": race.laps,
        "laps_done_on_the_road": me["laps"] >= cfg.laps and me["off_track_steps"] == 0,
        "cars": cars_out,
        "wall_s": round(wall, 2),
    }


def race_robots_alone(cfg: TorcsRaceConfig) -> dict[str, Any]:
    """TORCS's robots of ``cfg.opponents`` racing ``cfg.laps`` laps alone, no kerb car
    (:func:`kerb.torcs.robots.run_robot_race`); the report in :func:`race_in_torcs`'s layout,
    the cars in finishing order from TORCS's result table. ``lap_times_s`` is a robot's laps
    when it races alone (TORCS prints only its leader's), else None; ``off_track_s`` is None
    (only the bridge logs it, and the bridge drives kerb's car)."""
    scripted = [o for o in cfg.opponents if o in OPPONENT_DRIVERS]
    if scripted:
        raise ValueError(
            "without --policy the race is TORCS's robots alone, and pcontroller opponents are "
            "SCR cars racing a kerb car: give --policy DIR (or --policy pcontroller), or only "
            "robots in --opponents"
        )
    if not cfg.opponents:
        raise ValueError("no robots to race: name them in --opponents, or give --policy DIR")
    robots = field_robots(list(cfg.opponents), installed_robots())
    t0 = time.perf_counter()
    table = run_robot_race(cfg.track, robots, cfg.laps, timeout_s=cfg.wall_limit_s)
    wall = time.perf_counter() - t0
    cars = [
        {
            "driver": row["driver"],
            "robot": f"{row['module']}:{row['idx']}",
            "car": row["car"],
            "position": row["position"],
            "laps": row["laps"],
            "lap_times_s": row["lap_times_s"],
            "best_lap_s": row["best_lap_s"],
            "time_s": round(row["time_s"], 3),
            "top_speed_kmh": row["top_speed_kmh"],
            "damage": row["damage"],
            "off_track_s": None,
            "error": None,
            "kerb_car": False,
        }
        for row in table
    ]
    return {
        "policy": None,
        "track": cfg.track,
        "laps_asked": cfg.laps,
        "opponents": list(cfg.opponents),
        "end": "race over",
        "robots": [r.spec for r in robots],
        "every_car_undamaged": all(c["damage"] == 0 for c in cars),
        "torcs_race_laps": cfg.laps,
        "cars": cars,
        "wall_s": round(wall, 2),
    }
