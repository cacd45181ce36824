"""Deterministic evaluation of a trained agent: whole episodes from the start line.

Each episode is one single env (not a vector env) reset with ``seed + i``, driven with
``agent.act(obs, explore=False)`` until it ends (off the road, no progress, ``max_laps`` laps or
the env's step limit). The metrics are those of ``kerb eval`` (docs/design.md).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from kerb.agents.base import Agent
from kerb.envs.core import TRAIN_ONLY_OPTIONS
from kerb.envs.vector_env import env_spaces
from kerb.errors import ConfigError
from kerb.sim.layouts import HELD_OUT_TRACK
from kerb.train.checkpoint import load_checkpoint, restore_agent
from kerb.train.config import (
    TrainConfig,
    action_tiling,
    build_agent,
    env_spec_kwargs,
    read_run_config,
)
from kerb.train.evaluate_cars import evaluate_cars, is_many_car

METRIC_KEYS = (
    "mean_return",
    "laps_mean",
    "off_track_rate",
    "mean_abs_track_pos",
    "mean_speed_kmh",
    "steer_jerk",
    "lateral_accel_mean",
)
"""Scalar metrics of :func:`evaluate` (logged as ``eval/<key>`` during training, through
``float``). ``collisions_per_km`` is not one of them: it is None for an evaluation without net
progress."""


def _load(
    run_dir: str | Path, checkpoint: str | int, device: str = "cpu"
) -> tuple[Agent, TrainConfig, int]:
    run = read_run_config(run_dir)
    cfg = run.train
    obs_space, action_space = env_spaces(cfg.env_id, **cfg.env_options)
    agent_config = run.agent
    if isinstance(getattr(agent_config, "device", None), str):
        agent_config = dataclasses.replace(agent_config, device=device)
    agent = build_agent(cfg, agent_config, obs_space, action_space, cfg.num_envs)
    ckpt = load_checkpoint(run_dir, checkpoint, with_buffer=False)
    restore_agent(agent, ckpt, with_buffer=False)
    return agent, cfg, ckpt.step


def load_agent(
    run_dir: str | Path,
    checkpoint: str | int = "latest",
    *,
    device: str = "cpu",
) -> tuple[Agent, TrainConfig]:
    """The agent of a run's checkpoint (built as in training, for ``num_envs`` sub-environments,
    without its replay memory) and the run's :class:`TrainConfig`. Evaluation calls
    ``act(obs, explore=False)`` on batches of one. The agent is built on ``device`` (default
    the CPU, whatever the run trained on: checkpoints hold CPU tensors, and ``kerb eval``,
    ``render``, ``profile`` and ``export`` then give the same numbers on every machine)."""
    agent, cfg, _ = _load(run_dir, checkpoint, device)
    return agent, cfg


EVAL_STEPS_PER_LAP = 9000
"""Least step budget per lap in evaluation (180 s of simulated time)."""
EVAL_MIN_SPEED_MPS = 12.0
"""A long track's budget per lap: its length at this mean speed [m/s] (43 km/h; alpine-1's 6.4
km get 530 s, where a 180 s budget cut a P-controller's 290 s lap short)."""


def eval_steps_per_lap(track: str | None, dt_s: float = 0.02) -> int:
    """Step budget per lap on ``track``: :data:`EVAL_STEPS_PER_LAP`, or the track's length at
    :data:`EVAL_MIN_SPEED_MPS` where that is more (``dt_s`` [s] per step). A track that cannot
    be loaded here (a TORCS track without torcs-data) gets the least budget."""
    from kerb.sim.track import Track, TrackError

    if not track or track in ("random", "training"):
        return EVAL_STEPS_PER_LAP
    try:
        length = Track.load(track).length
    except (TrackError, ValueError, OSError):
        return EVAL_STEPS_PER_LAP
    return max(EVAL_STEPS_PER_LAP, int(np.ceil(length / EVAL_MIN_SPEED_MPS / dt_s)))


def make_eval_env(
    env_id: str,
    *,
    env_kwargs: Mapping[str, Any] | None = None,
    track: str,
    max_laps: int,
    agent: Agent,
    render: bool = False,
    max_steps: int | None = None,
) -> gym.Env:
    """A single env of ``env_id`` starting at rest on the start line of ``track`` (tiled for a
    discrete agent), with the training env options otherwise; episodes end after ``max_steps`` steps
    (default: 3 minutes of simulated time per lap, at least 15,000 steps)."""
    from kerb.envs.actions import TiledActions

    # Laps, not a clock, end an evaluation: allow 3 minutes of simulated time per lap.
    # Training-only options: a held-out track is fixed and never rotated, and every judged
    # episode starts at rest on the start line, whatever speeds the training started at.
    kwargs = {
        **{k: v for k, v in (env_kwargs or {}).items() if k not in TRAIN_ONLY_OPTIONS},
        "track": track,
        "start": "start_line",
        "max_laps": max_laps,
        "max_steps": max_steps or max(15000, max_laps * eval_steps_per_lap(track)),
    }
    env_spec_kwargs(env_id)
    env = gym.make(
        env_id, render_mode="rgb_array" if render else None, disable_env_checker=True, **kwargs
    ).unwrapped
    if agent.discrete:
        env = TiledActions(env, action_tiling(agent))
    return env


def check_observations(agent: Agent, env: gym.Env, env_id: str | None) -> None:
    """ValueError when ``env``'s observations do not have the shape the agent was built for."""
    expected = getattr(agent, "obs_shape", None)
    got = tuple(env.observation_space.shape or ())
    if expected is not None and tuple(expected) != got:
        raise ConfigError(
            f"the policy reads observations of shape {tuple(expected)}, but {env_id or 'the env'} "
            f"gives {got}: evaluate on the env it was trained on (or one with its observations)"
        )


def run_episode(
    agent: Agent,
    env: gym.Env,
    seed: int,
    *,
    frame_every: int = 0,
    after_act: Callable[[np.ndarray, Any], None] | None = None,
) -> tuple[dict[str, Any], list[np.ndarray]]:
    """Drive one deterministic episode; (per-episode record, frames every ``frame_every``).
    ``after_act(obs, base_env)`` runs after every decision, before the step."""
    from kerb.train.rollout import drive

    table = env.tiling.table if agent.discrete else None
    start_episodes = getattr(agent, "start_episodes", None)
    if start_episodes is not None:
        start_episodes(np.ones(1, dtype=np.bool_))

    def controller(obs: np.ndarray, base: Any) -> np.ndarray:
        action = agent.act(obs[None], explore=False)[0]
        if after_act is not None:
            after_act(obs, base)
        return action

    rec = drive(
        env,
        controller,
        seed=seed,
        record_every=frame_every,
        steer_of=(lambda a: float(table[int(a), 0])) if table is not None else None,
    )
    record = {
        "seed": seed,
        "return": float(rec.total_reward),
        "steps": rec.steps,
        "laps": rec.laps,
        "lap_times_s": [round(t, 3) for t in rec.lap_times_s],
        "off_track": rec.off_track_steps > 0,
        "terminated": rec.terminated,
        "truncated": rec.truncated,
        "end": rec.end,
        "end_at_m": round(rec.end_at_m, 1),
        "mean_abs_track_pos": rec.mean_abs_track_pos,
        "mean_speed_kmh": rec.mean_speed_kmh,
        "max_speed_kmh": rec.max_speed_kmh,
        "steer_jerk": rec.steer_jerk,
        "lateral_accel_mean": rec.lateral_accel_mean,
        "distance_m": rec.distance_m,
        "collisions": rec.collisions,
        "collision_events": rec.collision_events,
        "overtakes": rec.overtakes,
        "overtaken": rec.overtaken,
        "headway_below_1s_share": rec.headway_below_1s_share,
    }
    return record, rec.frames


def summarize(records: list[dict[str, Any]]) -> dict[str, Any]:
    """The metrics of ``kerb eval`` over per-episode records (means over episodes).

    Interaction with other cars is totalled over the episodes: ``distance_km`` (the sum of the
    episodes' ``distance_m``, net progress along the track centreline, 0 for an episode that
    ends behind its start), ``collisions`` (the sum
    of the episodes' control steps in contact with another car, see
    :class:`kerb.train.rollout.DriveRecord`) and ``collisions_per_km`` = collisions /
    distance_km, None
    when the episodes made no net progress (distance_km <= 0); likewise ``collision_events``
    (contacts, each counted once however many steps it lasts) and ``collision_events_per_km``.
    ``overtakes_per_lap`` is the opponents passed over the laps completed (None without a lap),
    ``positions_gained`` the mean over episodes of opponents passed minus times passed, and
    ``headway_below_1s_share`` the mean share of moving steps closer than 1 s to a car ahead.
    ``best_lap_s`` is the fastest lap of any episode, ``best_flying_lap_s`` the fastest after
    an episode's first (which starts standing); None without such a lap. ``episode_ends``
    says, per episode, why it ended (``laps``, ``off_track``, ``stalled``, ``backward``, ...;
    :meth:`kerb.envs.core.DrivingTask.end_reason`), where (``at_m`` from the start line) and
    after how many laps.
    """
    n = len(records)
    # An episode that ends behind its start drove no distance (it must not cancel another's).
    distance_km = sum(max(r["distance_m"], 0.0) for r in records) / 1000.0
    collisions = sum(r["collisions"] for r in records)
    events = sum(r["collision_events"] for r in records)
    laps = sum(r["laps"] for r in records)
    all_laps = [t for r in records for t in r.get("lap_times_s", [])]
    flying = [t for r in records for t in r.get("lap_times_s", [])[1:]]
    return {
        "mean_return": float(np.mean([r["return"] for r in records])),
        "laps_mean": float(np.mean([r["laps"] for r in records])),
        "laps_completed": [r["laps"] for r in records],
        "off_track_rate": sum(r["off_track"] for r in records) / n,
        "mean_abs_track_pos": float(np.mean([r["mean_abs_track_pos"] for r in records])),
        "mean_speed_kmh": float(np.mean([r["mean_speed_kmh"] for r in records])),
        "max_speed_kmh": float(np.max([r["max_speed_kmh"] for r in records])),
        "steer_jerk": float(np.mean([r["steer_jerk"] for r in records])),
        "lateral_accel_mean": float(np.mean([r["lateral_accel_mean"] for r in records])),
        "distance_km": float(distance_km),
        "collisions": int(collisions),
        "collisions_per_km": float(collisions / distance_km) if distance_km > 0 else None,
        "collision_events": int(events),
        "collision_events_per_km": float(events / distance_km) if distance_km > 0 else None,
        "overtakes_per_lap": (
            sum(r.get("overtakes", 0) for r in records) / laps if laps > 0 else None
        ),
        "positions_gained": float(
            np.mean([r.get("overtakes", 0) - r.get("overtaken", 0) for r in records])
        ),
        "headway_below_1s_share": float(
            np.mean([r.get("headway_below_1s_share", 0.0) for r in records])
        ),
        "best_lap_s": min(all_laps) if all_laps else None,
        "best_flying_lap_s": min(flying) if flying else None,
        "episode_ends": [
            {"reason": r["end"], "at_m": r["end_at_m"], "laps": r["laps"]}
            for r in records
            if "end" in r
        ],
    }


def evaluate(
    source: str | Path | Agent,
    env_id: str | None = None,
    track: str | None = None,
    episodes: int | None = None,
    seed: int = 0,
    max_laps: int = 3,
    *,
    checkpoint: str | int = "latest",
    env_kwargs: Mapping[str, Any] | None = None,
    env: gym.Env | None = None,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """Evaluate a run directory's checkpoint (or an agent) over ``episodes`` deterministic
    episodes from the start line of ``track``.

    For a run directory the defaults come from its config: its env id and env options, its
    ``eval_track`` and ``eval_episodes``. An agent needs ``env_id``. ``env`` reuses an env from
    :func:`make_eval_env` (then ``env_id``, ``track`` and ``max_laps`` are the caller's).
    Returns ``mean_return``, ``laps_mean``, ``laps_completed``, ``off_track_rate``,
    ``mean_abs_track_pos``, ``mean_speed_kmh``, ``steer_jerk``, ``lateral_accel_mean``,
    ``distance_km``, ``collisions``, ``collisions_per_km`` (None without net progress),
    ``collision_events``, ``collision_events_per_km`` (see :func:`summarize`) and the
    per-episode records under ``per_episode``. ``max_steps`` caps an episode's length (see
    :func:`make_eval_env`). An env with several learnt cars per track is driven once with the
    policy at the wheel of every car (:func:`kerb.train.evaluate_cars.evaluate_cars`): the
    metrics are over the cars, the records under ``per_car``.
    """
    info: dict[str, Any] = {}
    if isinstance(source, str | Path):
        agent, cfg, step = _load(source, checkpoint)
        env_id = env_id or cfg.env_id
        env_kwargs = cfg.env_options if env_kwargs is None else env_kwargs
        track = track or cfg.eval_track
        episodes = cfg.eval_episodes if episodes is None else episodes
        info = {"run_dir": str(source), "checkpoint_step": step}
    else:
        agent = source
        if env_id is None and env is None:
            raise ValueError("evaluate(agent, ...) needs env_id")
    track = track or HELD_OUT_TRACK
    episodes = 1 if episodes is None else episodes
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if env is None and is_many_car(env_id, env_kwargs):
        summary, records = evaluate_cars(
            agent, env_id, env_kwargs, track, seed, max_laps,
            max_steps or max(15000, max_laps * eval_steps_per_lap(track)),
        )  # fmt: skip
        return {**summary, "env_id": env_id, "track": track, "episodes": 1, "seed": seed,
                "max_laps": max_laps, **info, "per_car": records}  # fmt: skip
    own_env = env is None
    if env is None:
        env = make_eval_env(
            env_id,
            env_kwargs=env_kwargs,
            track=track,
            max_laps=max_laps,
            agent=agent,
            max_steps=max_steps,
        )
    try:
        check_observations(agent, env, env_id)
        records = [run_episode(agent, env, seed + i)[0] for i in range(episodes)]
    finally:
        if own_env:
            env.close()
    out = {
        **summarize(records),
        "env_id": env_id,
        "track": track,
        "episodes": episodes,
        "seed": seed,
        "max_laps": max_laps,
        **info,
        "per_episode": records,
    }
    return out


class DemonstratorPolicy:
    """A demonstrator (:data:`kerb.train.rollout.EXPERTS`) behind the policy interface
    :func:`evaluate` drives; :meth:`bind` gives it the one env it reads (sensors or task)."""

    discrete = False
    obs_shape = None

    def __init__(self, expert: str, speed_limit_kmh: float) -> None:
        from kerb.train.rollout import demonstrator

        self.expert = expert
        self._act = demonstrator(expert, speed_limit_kmh)
        self._env: Any = None

    def bind(self, env: gym.Env) -> DemonstratorPolicy:
        self._env = env.unwrapped
        return self

    def act(self, obs: np.ndarray, explore: bool = False) -> np.ndarray:  # noqa: ARG002
        if self._env is None:
            raise RuntimeError("bind(env) the demonstrator before it acts")
        return np.asarray(self._act(obs[0], self._env), dtype=np.float32)[None]


def evaluate_demonstrator(
    expert: str,
    env_id: str,
    track: str,
    episodes: int = 1,
    seed: int = 0,
    max_laps: int = 3,
    *,
    env_kwargs: Mapping[str, Any] | None = None,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """:func:`evaluate` of demonstrator ``expert`` at the env's speed limit (90 km/h without
    one) in the evaluation env of ``env_id`` with ``env_kwargs``: the same episodes and metrics
    as a trained policy's."""
    from kerb.agents.demos import DEFAULT_SPEED_LIMIT_KMH

    if is_many_car(env_id, env_kwargs):
        raise ConfigError(f"a demonstrator is evaluated on a one-car env, not {env_id}")
    kwargs = dict(env_kwargs or {})
    limit = float(kwargs.get("speed_limit_kmh") or DEFAULT_SPEED_LIMIT_KMH)
    policy = DemonstratorPolicy(expert, limit)
    env = make_eval_env(env_id, env_kwargs=kwargs, track=track, max_laps=max_laps, agent=policy,
                        max_steps=max_steps)  # fmt: skip
    try:
        out = evaluate(policy.bind(env), env_id, track, episodes, seed, max_laps, env=env)
    finally:
        env.close()
    return {**out, "expert": expert}


def render_episode(
    run_dir: str | Path,
    out: str | Path,
    *,
    track: str | None = None,
    checkpoint: str | int = "latest",
    seed: int = 0,
    max_laps: int = 1,
    frame_every: int = 4,
    fps: float = 12.0,
    attention: bool = False,
    window_s: tuple[float, float] | None = None,
) -> dict[str, Any]:
    """Drive one deterministic episode of a run's checkpoint and write it as a GIF (the env's
    ``rgb_array`` frames, every ``frame_every``-th step); the episode record plus ``out``.
    ``attention``: each frame also shows the egocentric image with what the agent attended to
    (:mod:`kerb.viz.attention`; ConfigError for a run without attention). ``window_s`` (start,
    end) [s of simulated time]: the GIF keeps only the frames of that part of the drive (the
    whole episode is still driven and summarised)."""
    from kerb.sim.render import write_gif
    from kerb.viz.attention import attention_frame, attention_layout

    if window_s is not None and not 0.0 <= float(window_s[0]) < float(window_s[1]):
        raise ConfigError(f"window_s must be (start, end) with 0 <= start < end, got {window_s}")
    agent, cfg, step = _load(run_dir, checkpoint)
    layout = attention_layout(agent) if attention else None
    overlays: list[np.ndarray] = []
    decisions = [0]

    def draw_attention(obs: np.ndarray, base: Any) -> None:
        if decisions[0] % frame_every == 0:
            ego = obs if obs.ndim == 3 else base.task.render_ego()[0]
            seen = {k: v[0] for k, v in agent.last_attention.items()}
            overlays.append(attention_frame(base.render(), ego, seen, layout))
        decisions[0] += 1

    track = track or cfg.eval_track
    env = make_eval_env(
        cfg.env_id,
        env_kwargs=cfg.env_options,
        track=track,
        max_laps=max_laps,
        agent=agent,
        render=True,
    )
    try:
        if layout is None:
            record, frames = run_episode(agent, env, seed, frame_every=frame_every)
        else:
            record, _ = run_episode(agent, env, seed, after_act=draw_attention)
            frames = overlays
        if window_s is not None:
            period = frame_every * env.unwrapped.task.world.config.dt_s
            start, end = (float(v) for v in window_s)
            frames = [f for k, f in enumerate(frames) if start <= k * period <= end]
            if not frames:
                raise ConfigError(
                    f"the episode ended at {record['steps'] * period / frame_every:.1f} s, "
                    f"before the window {start:g}-{end:g} s"
                )
        if not frames:
            frames = [env.unwrapped.render()]
    finally:
        env.close()
    write_gif(frames, out, fps=fps)
    return {
        **record,
        "track": track,
        "checkpoint_step": step,
        "frames": len(frames),
        "out": str(out),
    }
