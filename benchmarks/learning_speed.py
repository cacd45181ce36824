"""Learning speed: does an agent learn to lap held-out tracks within a wall-clock budget?

For each seed, ``kerb.train`` runs the algorithm on ``kerb/LaneKeeping-v0`` over procedural
circuits for at most ``--minutes`` of wall time; the final policy then drives 3 laps of each
held-out track (the built-in ``test`` layout and, when installed, TORCS's g-track-1). With
``--sb3``, Stable-Baselines3's counterpart (TD3 for ddac, DQN over the same tiles for dqn) trains
on the same env for the same number of env steps on the same machine, and is evaluated the same
way: the wall-time ratio is reported.

Run: ``.venv/bin/python benchmarks/learning_speed.py --algo ddac --seeds 5 --minutes 10 --sb3``
(about seeds x 2 x minutes). Writes ``benchmarks/results/learning_<algo>_seeds<A>-<B>.json``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import yaml

import kerb  # noqa: F401  (registers the env ids)
from kerb.apps.protocol import TRAINING_ENV, VALIDATION_TRACK, held_out_tracks
from kerb.envs.actions import ActionTiling, TiledActions
from kerb.fileio import atomic_write_text
from kerb.train.config import make_train_config
from kerb.train.evaluate import evaluate
from kerb.train.loop import train

ENV_ID = "kerb/LaneKeeping-v0"


ENV_OVERRIDES: dict[str, Any] = {}
"""``--env key=value`` changes to the training env (and to the evaluation env)."""
AGENT_OVERRIDES: dict[str, str] = {}
"""``--agent key=value`` changes to kerb's agent config."""


def train_env(algo: str) -> dict[str, Any]:
    """The demo's training env; DQN's tiles already keep throttle and brake apart (no pedal)."""
    env = dict(TRAINING_ENV)
    if algo == "dqn":
        env.pop("pedal")
    env.update(ENV_OVERRIDES)
    return env


def _key_values(items: list[str], convert: bool) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"expected key=value, got {item!r}")
        out[key] = yaml.safe_load(value) if convert else value
    return out


class SB3Policy:
    """The deterministic policy of a Stable-Baselines3 model, as kerb's evaluation expects."""

    algo: ClassVar[str] = "sb3"

    def __init__(self, model: Any, discrete: bool, tiling: ActionTiling | None) -> None:
        self.model = model
        self.discrete = discrete

        class _Config:
            pass

        self.config = _Config()
        self.config.tiling = tiling

    def act(self, obs: np.ndarray, *, explore: bool) -> np.ndarray:
        action, _ = self.model.predict(obs, deterministic=not explore)
        return np.asarray(action)


def kerb_run(
    algo: str, seed: int, minutes: float, out: Path, steps: int | None = None
) -> dict[str, Any]:
    """Train kerb's agent for the time budget (or exactly ``steps``); its final policy on every
    held-out track."""
    fields = {
        "steps": steps or 50_000_000,
        "seed": seed,
        "num_envs": 8,
        "eval_every": 50_000,
        "eval_track": VALIDATION_TRACK,
        "keep_best": True,
        "time_limit_s": 0.0 if steps else minutes * 60.0,
    }
    cfg = make_train_config(algo, ENV_ID, fields, train_env(algo))
    summary = train(cfg, dict(AGENT_OVERRIDES), out, progress=False)
    if summary["interrupted"]:
        raise SystemExit(f"training of seed {seed} was interrupted by {summary['interrupted']}")
    evals = {
        t: evaluate(out, ENV_ID, t, episodes=1, seed=0, max_laps=3, checkpoint="best")
        for t in held_out_tracks()
    }
    final = {t: evaluate(out, ENV_ID, t, episodes=1, seed=0, max_laps=3) for t in held_out_tracks()}
    return {
        "train": summary,
        "eval": {t: _short(e) for t, e in evals.items()},
        "eval_final_policy": {t: _short(e) for t, e in final.items()},
    }


def sb3_run(algo: str, seed: int, steps: int) -> dict[str, Any]:
    """Stable-Baselines3's TD3 (ddac) or DQN (dqn, same tiles) for ``steps`` env steps."""
    from stable_baselines3 import DQN, TD3

    # One env: "random" draws a new procedural track at every reset.
    env = gym.make(ENV_ID, **{k: v for k, v in train_env(algo).items() if k != "new_track_every"})
    tiling = None
    if algo == "dqn":
        tiling = ActionTiling()
        env = TiledActions(env, tiling)
        model = DQN("MlpPolicy", env, seed=seed, verbose=0)
    else:
        model = TD3("MlpPolicy", env, seed=seed, verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - t0
    policy = SB3Policy(model, discrete=algo == "dqn", tiling=tiling)
    evals = {
        t: evaluate(policy, ENV_ID, t, episodes=1, seed=0, max_laps=3, env_kwargs=train_env(algo))
        for t in held_out_tracks()
    }
    return {
        "steps": steps,
        "wall_time_s": wall,
        "steps_per_s": steps / wall,
        "eval": {t: _short(e) for t, e in evals.items()},
    }


def _short(ev: dict[str, Any]) -> dict[str, Any]:
    keys = ("laps_mean", "off_track_rate", "mean_speed_kmh", "mean_abs_track_pos", "steer_jerk")
    return {k: ev[k] for k in keys}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--algo", choices=("ddac", "dqn"), default="ddac")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--steps", type=int, default=None, help="a fixed budget instead of time")
    parser.add_argument("--sb3", action="store_true", help="also train the SB3 counterpart")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument(
        "--keep-runs", type=Path, default=None, help="keep the run dirs here (default: deleted)"
    )
    parser.add_argument("--tag", default="", help="a name for this variant in the result file")
    parser.add_argument("--env", nargs="*", default=[], help="training env key=value")
    parser.add_argument("--agent", nargs="*", default=[], help="kerb agent key=value")
    args = parser.parse_args()
    ENV_OVERRIDES.update(_key_values(args.env, convert=True))
    AGENT_OVERRIDES.update(_key_values(args.agent, convert=False))
    rows = []
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    with tempfile.TemporaryDirectory() as tmp:
        runs_root = args.keep_runs or Path(tmp)
        for seed in seeds:
            row: dict[str, Any] = {"seed": seed}
            run_dir = runs_root / f"{args.algo}_seed{seed}"
            row["kerb"] = kerb_run(args.algo, seed, args.minutes, run_dir, args.steps)
            if args.sb3:
                row["sb3"] = sb3_run(args.algo, seed, row["kerb"]["train"]["steps"])
            rows.append(row)
            print(json.dumps(_line(row)))
    tracks = held_out_tracks()
    success = [all(r["kerb"]["eval"][t]["laps_mean"] >= 3 for t in tracks) for r in rows]
    result = {
        "algo": args.algo,
        "minutes": None if args.steps else args.minutes,
        "steps": args.steps,
        "train_env": train_env(args.algo),
        "agent_overrides": dict(AGENT_OVERRIDES),
        "tracks": tracks,
        "seeds_lapping_all_held_out_tracks": int(sum(success)),
        "seeds": list(seeds),
        "runs": rows,
    }
    if args.sb3:
        ratios = [r["sb3"]["wall_time_s"] / r["kerb"]["train"]["wall_time_s"] for r in rows]
        result["sb3_wall_time_over_kerb_same_steps"] = float(np.mean(ratios))
    args.out.mkdir(parents=True, exist_ok=True)
    budget = f"{args.steps}steps" if args.steps else f"{args.minutes:g}min"
    tag = f"_{args.tag}" if args.tag else ""
    name = f"learning_{args.algo}{tag}_{budget}_seeds{seeds[0]}-{seeds[-1]}.json"
    atomic_write_text(args.out / name, json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result.items() if k != "runs"}, indent=2))


def _line(row: dict[str, Any]) -> dict[str, Any]:
    k = row["kerb"]
    out = {
        "seed": row["seed"],
        "kerb_steps": k["train"]["steps"],
        "kerb_wall_s": k["train"]["wall_time_s"],
        "kerb_laps": {t: e["laps_mean"] for t, e in k["eval"].items()},
    }
    if "sb3" in row:
        out["sb3_wall_s"] = round(row["sb3"]["wall_time_s"], 1)
        out["sb3_laps"] = {t: e["laps_mean"] for t, e in row["sb3"]["eval"].items()}
    return out


if __name__ == "__main__":
    main()
