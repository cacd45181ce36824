"""Evaluating one policy at the wheel of every learnt car of a many-car env at once.

All ``learnt_cars`` cars start together on the grid behind the start line of the track
(:class:`kerb.envs.parallel_env.MultiCarParallelEnv`, cars that leave the road removed) and
drive deterministically until each has its laps, leaves the road, or the step budget ends.
Per car: laps, off-track, mean speed, net distance, contacts (the rising edges of its
``collision`` flag) and return; over all cars the metrics of :func:`kerb.train.evaluate.summarize`
(means over cars, contacts per km over the cars' summed distance) and whether every car lapped.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from kerb.agents.base import Agent
from kerb.envs.core import TRAIN_ONLY_OPTIONS
from kerb.errors import ConfigError
from kerb.sim.car import ACCEL_Y


def is_many_car(env_id: str, env_kwargs: Mapping[str, Any] | None) -> bool:
    """Whether ``env_id`` with ``env_kwargs`` drives several learnt cars per track."""
    from kerb.train.config import env_spec_kwargs

    merged = {**env_spec_kwargs(env_id), **(env_kwargs or {})}
    return int(merged.get("learnt_cars", 1)) > 1


def evaluate_cars(
    agent: Agent,
    env_id: str,
    env_kwargs: Mapping[str, Any] | None,
    track: str,
    seed: int,
    max_laps: int,
    max_steps: int,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(summary over the cars, one record per car) of one drive of every learnt car."""
    from kerb.envs.parallel_env import MultiCarParallelEnv
    from kerb.train.config import env_spec_kwargs
    from kerb.train.evaluate import summarize

    if agent.discrete:
        raise ConfigError("a many-car evaluation drives agents with continuous actions")
    kwargs = {
        k: v
        for k, v in {**env_spec_kwargs(env_id), **(env_kwargs or {})}.items()
        if k not in TRAIN_ONLY_OPTIONS
    }
    cars = int(kwargs.pop("learnt_cars", 1))
    scripted = int(kwargs.pop("num_opponents", 0))
    kwargs.update(track=track, start="start_line", max_laps=max_laps, max_steps=max_steps)
    env = MultiCarParallelEnv(cars, num_scripted=scripted, off_track="remove", **kwargs)
    try:
        obs, infos = env.reset(seed=seed)
        names = list(env.possible_agents)
        steps = dict.fromkeys(names, 0)
        speed_sum = dict.fromkeys(names, 0.0)
        speed_max = dict.fromkeys(names, 0.0)
        pos_sum = dict.fromkeys(names, 0.0)
        lateral_sum = dict.fromkeys(names, 0.0)
        jerk_sum = dict.fromkeys(names, 0.0)
        steer_prev: dict[str, float | None] = dict.fromkeys(names, None)
        state = env.task.world.state
        total = dict.fromkeys(names, 0.0)
        events = dict.fromkeys(names, 0)
        touching = dict.fromkeys(names, False)
        last: dict[str, dict[str, Any]] = dict(infos)
        off: dict[str, bool] = dict.fromkeys(names, False)
        ended: dict[str, bool] = dict.fromkeys(names, False)
        start_episodes = getattr(agent, "start_episodes", None)
        if start_episodes is not None:
            start_episodes(np.ones(cars, dtype=np.bool_))
        while env.agents:
            live = list(env.agents)
            actions = agent.act(np.stack([obs[a] for a in live]), explore=False)
            obs, rewards, terms, truncs, infos = env.step(dict(zip(live, actions, strict=True)))
            for a, action in zip(live, actions, strict=True):
                info = infos[a]
                steer = float(action[0])
                if steer_prev[a] is not None:
                    jerk_sum[a] += abs(steer - steer_prev[a])
                steer_prev[a] = steer
                lateral_sum[a] += abs(float(state[env.task.ego[env.agent_index[a]], ACCEL_Y]))
                steps[a] += 1
                total[a] += rewards[a]
                speed_sum[a] += float(info["speed_kmh"])
                speed_max[a] = max(speed_max[a], float(info["speed_kmh"]))
                pos_sum[a] += abs(float(info["track_pos"]))
                hit = bool(info.get("collision", False))
                events[a] += int(hit and not touching[a])
                touching[a] = hit
                off[a] = off[a] or bool(info["off_track"])
                ended[a] = bool(terms[a])
                last[a] = info
    finally:
        env.close()
    records = []
    for a in names:
        info = last[a]
        records.append({
            "car": a,
            "seed": seed,
            "return": total[a],
            "steps": steps[a],
            "laps": int(info["laps"]),
            "lap_times_s": [],
            "off_track": off[a],
            "terminated": ended[a],
            "truncated": not ended[a],
            "mean_abs_track_pos": pos_sum[a] / max(steps[a], 1),
            "mean_speed_kmh": speed_sum[a] / max(steps[a], 1),
            "max_speed_kmh": speed_max[a],
            "steer_jerk": jerk_sum[a] / max(steps[a] - 1, 1),
            "lateral_accel_mean": lateral_sum[a] / max(steps[a], 1),
            "distance_m": float(info.get("dist_raced_m", 0.0)),
            "collisions": int(info.get("collisions", 0)),
            "collision_events": events[a],
        })  # fmt: skip
    summary = summarize(records)
    # Passing is counted against scripted opponents (TrafficTally), not among learnt cars.
    summary["overtakes_per_lap"] = None
    summary["positions_gained"] = None
    summary["cars"] = cars
    summary["cars_lapping"] = sum(r["laps"] >= max_laps and not r["off_track"] for r in records)
    return summary, records
