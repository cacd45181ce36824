"""``kerb train --algo irl``: apprenticeship learning via inverse RL (Abbeel and Ng 2004,
projection method) with DDAC as the RL solver, on the simulator's named reward terms.

The reward is linear in state features: the env's own reward terms ``speed_along`` (progress
along the track), ``off_centre`` (speed times distance from the lane centre), ``lateral_speed``
(speed across the track axis: the heading error), ``speed_limit`` (speed over the limit) and
``off_track``, so the env computes ``w . phi`` natively (``reward_weights``). Feature
expectations are discounted sums of these terms over deterministic rollouts from the start line
of the feature tracks (the demonstrator's for mu_E). Each iteration trains a fresh DDAC in
``DIR/iter_<i>`` (a normal run directory: ``kerb eval DIR/iter_<i>``) on the current weights,
measures its feature expectations, and projects (:class:`kerb.agents.irl.ProjectionIRL`) until
the margin ``t = ||mu_E - mu_bar||`` drops below ``tolerance``. ``DIR/irl.json`` holds the
weights, margins and feature expectations of every iteration, rewritten atomically after each;
a killed run started again reuses the finished iterations and resumes the unfinished one.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from kerb.agents.irl import WARM_STARTS, IRLConfig, ProjectionIRL
from kerb.envs.core import TRAIN_ONLY_OPTIONS
from kerb.envs.rewards import TERMS
from kerb.fileio import atomic_write_text
from kerb.train.checkpoint import CHECKPOINTS_DIR
from kerb.train.config import RunConfig, TrainConfig, write_run_config

__all__ = ["CLONE_DIR", "IRL_FEATURES", "WARM_STARTS", "IRLConfig", "irl_train"]

IRL_FEATURES = ("speed_along", "off_centre", "lateral_speed", "speed_limit", "off_track")
"""Reward terms the learnt reward weighs (the features phi)."""
IRL_FILE = "irl.json"
CLONE_DIR = "clone"
"""Run directory (under the IRL run's) of the demonstrator's clone for ``warm_start=clone``."""


def reward_weights(w: np.ndarray) -> dict[str, float]:
    """The env's reward weights for feature weights ``w`` (IRL_FEATURES order): every other
    term weighs 0."""
    out = {name: 0.0 for name in TERMS}
    out.update({name: float(v) for name, v in zip(IRL_FEATURES, w, strict=True)})
    return out


def rollout_features(
    env_id: str,
    env_kwargs: dict[str, Any],
    track: str,
    act: Any,
    steps: int,
    gamma: float,
) -> np.ndarray:
    """Discounted sums (k,) of the IRL features over one deterministic rollout of ``act(obs,
    base_env)`` from the start line of ``track``."""
    kwargs = {
        k: v for k, v in env_kwargs.items() if k not in TRAIN_ONLY_OPTIONS and k != "reward_weights"
    }
    kwargs.update(track=track, start="start_line", max_steps=steps)
    env = gym.make(env_id, disable_env_checker=True, **kwargs)
    try:
        obs, _ = env.reset(seed=0)
        base = env.unwrapped
        total = np.zeros(len(IRL_FEATURES))
        discount = 1.0
        for _ in range(steps):
            obs, _, terminated, truncated, info = env.step(act(obs, base))
            terms = info["reward_terms"]
            total += discount * np.array([terms[name] for name in IRL_FEATURES])
            discount *= gamma
            if terminated or truncated:
                break
        return total
    finally:
        env.close()


def _expert_act(env_kwargs: dict[str, Any]) -> Any:
    from kerb.agents.demos import DEFAULT_SPEED_LIMIT_KMH, expert_to_env_actions
    from kerb.agents.experts import PController, PControllerConfig

    limit = env_kwargs.get("speed_limit_kmh")
    limit = float(limit) if limit and math.isfinite(float(limit)) else DEFAULT_SPEED_LIMIT_KMH
    expert = PController(PControllerConfig(speed_limit_kmh=limit))
    pedal = bool(env_kwargs.get("pedal", False))
    return lambda _obs, base: expert_to_env_actions(
        expert.act(base.scr_sensors()[None]), pedal=pedal
    )[0]


def _policy_act(run_dir: Path) -> Any:
    from kerb.train.evaluate import load_agent

    agent, _ = load_agent(run_dir)
    return lambda obs, _base: agent.act(obs[None], explore=False)[0]


def _nearest_run(log: dict[str, Any]) -> Path | None:
    """The run directory of the evaluated policy nearest the demonstrator (None before any)."""
    done = [it for it in log["iterations"] if "distance_to_expert" in it]
    if not done:
        return None
    return Path(min(done, key=lambda it: it["distance_to_expert"])["run_dir"])


def warm_actor_init(source: Path, prefix: str = "actor") -> Any:
    """An agent initialiser: sets a fresh DDAC's actor and target actor to the network
    ``prefix`` of ``source``'s latest checkpoint (``actor`` of a DDAC run, ``model`` of a
    DAgger clone of the same widths); a resumed run then loads its own checkpoint over them."""
    from kerb.agents.common import check_module_state
    from kerb.train.checkpoint import load_checkpoint

    def init(agent: Any) -> None:
        state = load_checkpoint(source, "latest", with_buffer=False).agent_state
        for name in ("actor", "target_actor"):
            module = getattr(agent, name)
            module.load_state_dict(check_module_state(module, state, prefix))

    return init


def _train_clone(cfg: TrainConfig, irl: IRLConfig, root: Path, progress: bool) -> Path:
    """Train (or reuse) the demonstrator's DAgger clone with DDAC's actor widths into
    ``root/clone``; its run directory."""
    from kerb.agents.ddac import DDACConfig

    run_dir = root / CLONE_DIR
    steps = irl.clone_rounds * irl.clone_round_steps
    options = {
        "expert": irl.expert,
        "rounds": irl.clone_rounds,
        "round_steps": irl.clone_round_steps,
        "regression": {"hidden": list(DDACConfig().actor_hidden)},
        "device": irl.device,
    }
    train_to_end(dataclasses.replace(cfg, algo="dagger", steps=steps), options, run_dir, progress)
    return run_dir


def _finished(run_dir: Path, steps: int) -> bool:
    latest = run_dir / CHECKPOINTS_DIR / "latest"
    return latest.is_file() and latest.read_text().strip() == f"step_{steps:09d}"


def train_to_end(
    cfg: TrainConfig,
    overrides: dict[str, Any],
    run_dir: Path,
    progress: bool,
    init_agent: Any = None,
) -> None:
    """Train ``cfg`` into ``run_dir`` unless it already holds its last checkpoint: a fresh
    run, or the resume of a started one; KeyboardInterrupt when the training was
    interrupted."""
    from kerb.train.loop import train

    if _finished(run_dir, cfg.steps):
        return
    resume = (run_dir / CHECKPOINTS_DIR / "latest").is_file()
    summary = train(None if resume else cfg, None if resume else overrides, run_dir,
                    resume=resume, progress=progress, init_agent=init_agent)  # fmt: skip
    if summary["interrupted"]:
        raise KeyboardInterrupt(summary["interrupted"])


def irl_train(
    cfg: TrainConfig, irl: IRLConfig, out: str | Path, *, progress: bool = True
) -> dict[str, Any]:
    """Run (or continue) IRL into ``out``; the summary also written to ``out/irl.json``."""

    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    write_run_config(root, RunConfig(cfg, irl))
    env = cfg.env_options
    mean = lambda act: np.mean(  # noqa: E731
        [rollout_features(cfg.env_id, env, t, act, irl.rollout_steps, irl.gamma)
         for t in irl.tracks], axis=0,
    )  # fmt: skip
    mu_expert = mean(_expert_act(env))
    log: dict[str, Any] = {"features": list(IRL_FEATURES), "mu_expert": mu_expert.tolist(),
                           "iterations": []}  # fmt: skip

    clone = _train_clone(cfg, irl, root, progress) if irl.warm_start == "clone" else None
    if clone is not None:
        log["clone_run_dir"] = str(clone)

    def solve(w: np.ndarray) -> Path:
        i = len(log["iterations"])
        run_dir = root / f"iter_{i}"
        source = {"nearest": _nearest_run(log), "clone": clone}.get(irl.warm_start)
        env_i = {**env, "reward_weights": reward_weights(w)}
        sub = dataclasses.replace(
            cfg, algo="ddac", steps=irl.iteration_steps, env_kwargs=tuple(sorted(env_i.items()))
        )
        init, overrides = None, {"device": irl.device}
        if source is not None:
            init = warm_actor_init(source, "model" if source == clone else "actor")
            overrides["actor_warmup"] = irl.actor_warmup
        train_to_end(sub, overrides, run_dir, progress, init)
        warm = None if source is None else str(source)
        entry = {"weights": w.tolist(), "run_dir": str(run_dir), "warm_start_from": warm}
        log["iterations"].append(entry)
        return run_dir

    def evaluate(run_dir: Path) -> np.ndarray:
        mu = mean(_policy_act(run_dir))
        entry = log["iterations"][-1]
        entry["mu"] = mu.tolist()
        entry["distance_to_expert"] = float(np.linalg.norm(mu - mu_expert))
        # The projection method's guarantee needs value >= expert_value (an optimal solver).
        w = np.asarray(entry["weights"])
        entry["value"] = float(w @ mu)
        entry["expert_value"] = float(w @ mu_expert)
        atomic_write_text(root / IRL_FILE, json.dumps(log, indent=2))
        return mu

    result = ProjectionIRL(
        solve, evaluate, mu_expert, tolerance=irl.tolerance, max_iters=irl.iterations,
        seed=irl.seed,
    ).run()  # fmt: skip
    best = int(np.argmin(result.distances))
    log.update(
        margins=result.margins.tolist(),
        converged=bool(result.converged),
        stalled=bool(result.stalled),
        mixture=result.mixture.tolist(),
        closest_iteration=best,
        closest_run_dir=log["iterations"][best]["run_dir"],
        learnt_weights=log["iterations"][-1]["weights"],
    )
    atomic_write_text(root / IRL_FILE, json.dumps(log, indent=2))
    return log
