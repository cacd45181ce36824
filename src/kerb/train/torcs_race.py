"""A learnt driver among slower SCR cars in real TORCS (``kerb torcs race``).

One headless TORCS race (:class:`kerb.torcs.bridge.HeadlessRace`) with ``1 + opponents`` SCR
cars. The learnt car starts last on the grid and is driven by a trained run's policy through
``kerb/TorcsSCR-v0`` with the run's observations and action layout; each opponent is the
P-controller demonstrator in its own thread, holding a lane a quarter of the road's width left
or right of the centre line (the side its grid slot is on) at a speed limit drawn uniformly in
``opponent_speed_share`` of the run's limit. The P-controllers do not follow one another, so the
draws are sorted: a car further up the grid is never slower than one behind it, and no
opponent catches another.

TORCS steps in lockstep (it waits for every car's answer), so the race is the same whatever the
machine's load. Per car the report gives laps, lap times, off-track steps, TORCS's ``damage``
at the end and the number of its increases (contacts), mean speed and race positions; for the
learnt car also the closest opponent seen (the SCR opponents sensor) and overtakes (drops of
``racePos``).
"""

from __future__ import annotations

import threading
import time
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
from kerb.train.config import env_spec_kwargs
from kerb.train.evaluate import EVAL_STEPS_PER_LAP, check_observations, load_agent

SCR_ENV_ID = "kerb/TorcsSCR-v0"
LANE_TRACK_POS = 0.5
"""Opponents' lanes: trackPos +-0.5, a quarter of the road's width either side of the centre."""
DEFAULT_SPEED_LIMIT_KMH = 90.0
"""The limit the opponents' shares apply to when the run has none [km/h]."""
IDLE_EXIT_S = 30.0
"""TORCS quits by itself this long after the last client datagram (no orphan race)."""


@dataclass(frozen=True)
class TorcsRaceConfig:
    """What ``kerb torcs race`` runs."""

    track: str = "g-track-1"
    laps: int = 3
    """Laps the learnt car drives; the TORCS race is one lap longer so it never ends first."""
    opponents: int = 4
    opponent_speed_share: tuple[float, float] = (0.6, 0.8)
    """Range of the opponents' speed limits, as shares of the learnt car's limit."""
    seed: int = 0
    """Seeds the opponents' speed draws."""
    port: int = bridge.DEFAULT_PORT
    """UDP port of car 0 (the leading opponent); car i listens on port + i."""
    wall_limit_s: float = 900.0
    """The race is stopped after this much wall time [s]."""

    def __post_init__(self) -> None:
        if self.laps < 1:
            raise ValueError(f"laps must be >= 1, got {self.laps}")
        if not 0 <= self.opponents <= bridge.MAX_CARS - 1:
            raise ValueError(f"opponents must be in 0..{bridge.MAX_CARS - 1}, got {self.opponents}")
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

    name: str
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
            "name": self.name,
            "laps": len(self.lap_times_s),
            "lap_times_s": self.lap_times_s,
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


def _scr_env(port: int, **options: Any) -> gym.Env:
    return gym.make(
        SCR_ENV_ID,
        port=port,
        connect_timeout_s=30.0,
        reply_timeout_s=10.0,
        disable_env_checker=True,
        **options,
    )


def held_at_start(action: np.ndarray, base: Any) -> np.ndarray:
    """``action``, or no throttle and full brake while ``curLapTime`` < 0 (TORCS holds the cars
    on the grid for 0.98 s in neutral; throttle there only revs the engine)."""
    if base.scr_sensors()[COL["curLapTime"]] >= 0.0:
        return action
    held = np.zeros(base.action_space.shape, dtype=np.float32)
    if base.config.pedal:
        held[1] = -1.0
    else:
        held[2] = 1.0
    return held


def opponent_limits_kmh(cfg: TorcsRaceConfig, limit_kmh: float) -> list[float]:
    """The opponents' speed limits [km/h], car 0 (the front of the grid) first: uniform draws
    in ``opponent_speed_share`` of ``limit_kmh``, sorted from fast to slow."""
    low, high = cfg.opponent_speed_share
    draws = np.random.default_rng(cfg.seed).uniform(low, high, size=cfg.opponents) * limit_kmh
    return [round(float(v), 2) for v in sorted(draws, reverse=True)]


def _drive_opponent(port: int, limit_kmh: float, log: CarLog, stop: threading.Event) -> None:
    """Thread body: one P-controller car in its lane until the race restarts or ends."""
    env = _scr_env(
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
        while not stop.is_set():
            row = base.scr_sensors()
            log.see(row)
            steer, accel, brake = pc.act(row)
            action = held_at_start(np.array([steer, accel, brake], dtype=np.float32), base)
            _, _, _, _, info = env.step(action)
            if "scr_event" in info:
                break
    except Exception as err:  # noqa: BLE001  (reported in the car's summary)
        log.error = f"{type(err).__name__}: {err}"
    finally:
        env.close()


def race_in_torcs(
    run_dir: str | Path, cfg: TorcsRaceConfig, checkpoint: str | int = "latest"
) -> dict[str, Any]:
    """Race a trained run's policy among ``cfg.opponents`` P-controllers in real TORCS (see the
    module docstring); the report as a JSON-ready dict."""
    agent, train_cfg = load_agent(run_dir, checkpoint)
    if agent.discrete:
        raise ConfigError(
            f"kerb torcs race drives continuous-action policies; {train_cfg.algo} acts on tiles"
        )
    trained = {**env_spec_kwargs(train_cfg.env_id), **train_cfg.env_options}
    options = {k: v for k, v in trained.items() if k in CLIENT_OPTIONS}
    options.update(max_laps=cfg.laps, max_steps=cfg.laps * EVAL_STEPS_PER_LAP)
    env = _scr_env(cfg.port + cfg.opponents, **options)  # no socket until reset()
    try:
        check_observations(agent, env, SCR_ENV_ID)
    except ConfigError:
        env.close()
        raise
    limit = float(options.get("speed_limit_kmh") or DEFAULT_SPEED_LIMIT_KMH)
    limits = opponent_limits_kmh(cfg, limit)
    cars = cfg.opponents + 1
    learnt = CarLog("learnt")
    logs = [CarLog(f"opponent {i}") for i in range(cfg.opponents)]
    race = bridge.HeadlessRace(
        cfg.track,
        laps=cfg.laps + 1,
        port=cfg.port,
        cars=cars,
        races=1,
        idle_exit_s=IDLE_EXIT_S,
    )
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
            for i in range(cfg.opponents)
        ]
        for t in threads:
            t.start()
        try:
            start = getattr(agent, "start_episodes", None)
            if start is not None:
                start(np.ones(1, dtype=np.bool_))
            obs, _ = env.reset()
            base = env.unwrapped
            terminated = truncated = False
            while not (terminated or truncated):
                learnt.see(base.scr_sensors())
                action = agent.act(np.asarray(obs, dtype=np.float32)[None], explore=False)[0]
                obs, _, terminated, truncated, info = env.step(held_at_start(action, base))
                if time.perf_counter() - t0 > cfg.wall_limit_s:
                    end = f"stopped after the wall limit of {cfg.wall_limit_s:g} s"
                    break
            learnt.see(base.scr_sensors())
            if terminated:
                end = "off the road" if info.get("off_track") else "terminated"
            elif info.get("scr_event"):
                end = f"TORCS sent ***{info['scr_event']}***"
            elif info.get("laps", 0) >= cfg.laps:
                end = f"{cfg.laps} laps"
        except Exception as err:  # noqa: BLE001  (reported; the race is stopped below)
            learnt.error = f"{type(err).__name__}: {err}"
        finally:
            stop.set()
            env.close()  # meta 1: TORCS restarts, and the opponents' clients see it
            for t in threads:
                t.join(timeout=15.0)
    wall = time.perf_counter() - t0
    if learnt.error:
        end = "error"
    cars_out = [learnt.summary(), *(log.summary() for log in logs)]
    for out, lim in zip(cars_out[1:], limits, strict=True):
        out["speed_limit_kmh"] = lim
    me = cars_out[0]
    me["nearest_opponent_m"] = (
        round(learnt.nearest_opponent_m, 2) if np.isfinite(learnt.nearest_opponent_m) else None
    )
    return {
        "run_dir": str(run_dir),
        "checkpoint": checkpoint,
        "algo": train_cfg.algo,
        "env_id": train_cfg.env_id,
        "track": cfg.track,
        "laps_asked": cfg.laps,
        "opponents": cfg.opponents,
        "opponent_speed_share": list(cfg.opponent_speed_share),
        "speed_limit_kmh": limit,
        "seed": cfg.seed,
        "ports": ports,
        "end": end,
        "every_car_undamaged": all(c["damage"] == 0.0 for c in cars_out),
        "learnt_laps_done": me["laps"] >= cfg.laps and me["off_track_steps"] == 0,
        "cars": cars_out,
        "wall_s": round(wall, 2),
    }
