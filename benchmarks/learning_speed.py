"""Learning speed: does an agent learn to lap held-out tracks within a wall-clock budget?

For each seed, ``kerb.train`` runs the algorithm on ``kerb/LaneKeeping-v0`` over procedural
circuits for at most ``--minutes`` of wall time; the final policy then drives 3 laps of each
held-out track (the built-in ``test`` layout and, when installed, TORCS's g-track-1). With
``--sb3``, Stable-Baselines3's counterpart (TD3 for ddac, DQN over the same tiles for dqn) trains
for the same number of env steps on the same machine right after, set up like with like
(:func:`sb3_model`): the same natively batched env (``kerb.make_vec`` behind SB3's VecEnv API:
the same number of envs, env keywords, seed and track schedule), the network sizes and
activation, batch, replay size, learning starts, gradient steps per transition, discount,
target updates and exploration of kerb's agent config, read from the run. What still differs is
written into the result (``sb3.differs``). Both final policies are evaluated the same way (kerb's
checkpoint picked on the validation track is reported apart, as ``eval``).

Throughput, measured in the same invocation: kerb's env steps/s over the logged windows of its
training loop (collection and updates; its evaluation and checkpoint time excluded) and SB3's
over ``model.learn``; the result has both and ``kerb_over_sb3_steps_per_s``, their ratio per
seed and its mean.

Run: ``.venv/bin/python benchmarks/learning_speed.py --algo ddac --seeds 5 --minutes 10 --sb3``
(about seeds x 2 x minutes). Writes ``benchmarks/results/learning_<algo>_seeds<A>-<B>.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from sb3_adapter import SB3Policy, activation, kerb_throughput, sb3_vec_env, short_eval

import kerb  # noqa: F401  (registers the env ids)
from kerb.apps.protocol import TRAINING_ENV, VALIDATION_TRACK, held_out_tracks
from kerb.apps.provenance import finish, provenance
from kerb.envs.actions import TiledVectorActions
from kerb.fileio import atomic_write_text
from kerb.train.config import make_train_config
from kerb.train.evaluate import evaluate, load_agent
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
        "throughput": kerb_throughput(out),
        "eval": {t: short_eval(e) for t, e in evals.items()},
        "eval_final_policy": {t: short_eval(e) for t, e in final.items()},
    }


def _decaying_gaussian_noise(num_envs: int, dim: int, cfg: Any, seed: int) -> Any:
    """kerb DDAC's exploration noise for SB3: Gaussian, its std a fraction of the action
    half-range (SB3 adds it in the [-1, 1] scaled space, which is the same), decaying linearly
    from ``noise_sigma`` to ``noise_sigma_end`` over ``noise_decay_steps`` transitions."""
    from stable_baselines3.common.noise import NormalActionNoise, VectorizedActionNoise

    class _Noise(VectorizedActionNoise):
        def __init__(self) -> None:  # one generator for all envs (no deep copies per env)
            self.n_envs = num_envs
            self.base_noise = NormalActionNoise(np.zeros(dim), np.ones(dim))
            self.noises = [self.base_noise] * num_envs
            self.rng = np.random.default_rng(seed)
            self.transitions = 0

        def __call__(self) -> np.ndarray:
            decay = cfg.noise_decay_steps
            frac = min(self.transitions / decay, 1.0) if decay else 0.0
            sigma = cfg.noise_sigma + frac * (cfg.noise_sigma_end - cfg.noise_sigma)
            self.transitions += num_envs
            return self.rng.normal(0.0, sigma, (num_envs, dim))

        def reset(self, indices: Any = None) -> None:
            pass

    return _Noise()


def _updates_per_vector_step(cfg: Any, num_envs: int) -> int:
    """kerb's gradient steps per vector step: ``gradient_steps`` every ``train_every``
    transitions over ``num_envs`` sub-environments (SB3 trains once per vector step)."""
    per_step = num_envs * cfg.gradient_steps / cfg.train_every
    if per_step != int(per_step) or per_step < 1:
        raise SystemExit(
            f"kerb's {cfg.gradient_steps} gradient steps every {cfg.train_every} transitions over "
            f"{num_envs} envs is {per_step:g} per vector step: SB3 needs a whole number >= 1"
        )
    return int(per_step)


def sb3_model(algo: str, kerb_cfg: Any, venv: Any, seed: int, steps: int) -> tuple[Any, dict]:
    """The SB3 counterpart of kerb's agent config ``kerb_cfg``, matched field by field, and a
    record of the settings and of what still differs."""
    from stable_baselines3 import DQN, TD3

    n = venv.num_envs
    updates = _updates_per_vector_step(kerb_cfg, n)
    common = {
        "buffer_size": kerb_cfg.buffer_size,
        "learning_starts": kerb_cfg.learning_starts,
        "batch_size": kerb_cfg.batch_size,
        "gamma": kerb_cfg.gamma,
        "train_freq": (1, "step"),
        "gradient_steps": updates,
        "seed": seed,
        "verbose": 0,
    }
    if algo == "dqn":
        # SB3 updates the target once per vector step at most: k polyak updates of weight tau
        # per step (kerb: one every target_update_every gradient steps) are one of 1-(1-tau)^k.
        hard = kerb_cfg.target_update == "hard"
        tau = 1.0 if hard else kerb_cfg.tau
        per_step = updates / kerb_cfg.target_update_every
        if per_step >= 1:
            interval, tau = n, 1.0 - (1.0 - tau) ** per_step
        else:
            interval = int(round(n / per_step))
        settings = {
            **common,
            "policy_kwargs": {
                "net_arch": list(kerb_cfg.hidden),
                "activation_fn": activation(kerb_cfg.activation),
            },
            "learning_rate": kerb_cfg.lr,
            "tau": tau,
            "target_update_interval": interval,
            "exploration_initial_eps": kerb_cfg.epsilon_start,
            "exploration_final_eps": kerb_cfg.epsilon_end,
            # Over 1 when kerb's decay outlasts the budget: SB3's linear schedule then stops
            # short of the final epsilon at the end, as kerb's does.
            "exploration_fraction": kerb_cfg.epsilon_decay_steps / steps,
            "max_grad_norm": kerb_cfg.grad_clip if kerb_cfg.grad_clip else math.inf,
        }
        differs = [
            "SB3's DQN is not Double DQN"
            + (" (kerb's is: double=True)" if kerb_cfg.double else " (nor is kerb's here)"),
            f"SB3 acts uniformly at random for the first {kerb_cfg.learning_starts} transitions "
            "(kerb: epsilon-greedy on its schedule)",
        ]
        if not kerb_cfg.huber:
            differs.append("SB3's DQN loss is Huber (kerb's here is the squared error)")
        if not kerb_cfg.replay:
            raise SystemExit("kerb's DQN without replay has no SB3 counterpart")
        model = DQN("MlpPolicy", venv, **settings)
    else:
        if kerb_cfg.noise != "gaussian":
            raise SystemExit(f"kerb's {kerb_cfg.noise!r} noise has no SB3 counterpart here")
        dim = venv.action_space.shape[0]
        settings = {
            **common,
            "policy_kwargs": {
                "net_arch": {"pi": list(kerb_cfg.actor_hidden), "qf": list(kerb_cfg.critic_hidden)},
                "activation_fn": activation(kerb_cfg.activation),
                "n_critics": 2 if kerb_cfg.twin_critics else 1,
            },
            "learning_rate": kerb_cfg.critic_lr,
            "tau": kerb_cfg.tau,
            "policy_delay": kerb_cfg.policy_delay,
            "target_policy_noise": kerb_cfg.target_noise if kerb_cfg.target_smoothing else 0.0,
            "target_noise_clip": kerb_cfg.target_noise_clip,
        }

        class TD3TwoRates(TD3):
            """SB3's TD3 with kerb's two Adam learning rates (SB3 gives both nets one)."""

            def _update_learning_rate(self, optimizers: Any) -> None:
                for opt, lr in ((self.actor.optimizer, kerb_cfg.actor_lr),
                                (self.critic.optimizer, kerb_cfg.critic_lr)):  # fmt: skip
                    for group in opt.param_groups:
                        group["lr"] = lr

        noise = _decaying_gaussian_noise(n, dim, kerb_cfg, seed)
        model = TD3TwoRates("MlpPolicy", venv, action_noise=noise, **settings)
        noise_text = (
            f"gaussian {kerb_cfg.noise_sigma} -> {kerb_cfg.noise_sigma_end} "
            f"over {kerb_cfg.noise_decay_steps} transitions"
        )
        settings = {
            **settings,
            "actor_lr": kerb_cfg.actor_lr,
            "critic_lr": kerb_cfg.critic_lr,
            "action_noise": noise_text,
        }
        differs = [
            f"SB3 acts uniformly at random for the first {kerb_cfg.learning_starts} transitions "
            "(kerb: its initial actor plus the exploration noise)",
        ]
        if kerb_cfg.grad_clip:
            differs.append(f"SB3's TD3 does not clip gradients (kerb: {kerb_cfg.grad_clip})")
        if kerb_cfg.actor_warmup:
            differs.append(f"SB3's TD3 has no actor warm-up (kerb: {kerb_cfg.actor_warmup})")
    differs += [
        "weight initialisation and the random streams are each library's own",
        "kerb evaluates on the validation track every eval_every steps and keeps the best "
        "checkpoint; SB3 does not (the throughput of both excludes that evaluation time)",
    ]
    plain = {k: (v.__name__ if isinstance(v, type) else v) for k, v in settings.items()}
    plain["policy_kwargs"] = {
        k: (v.__name__ if isinstance(v, type) else v) for k, v in settings["policy_kwargs"].items()
    }
    return model, {"settings": plain, "differs": differs}


def sb3_run(algo: str, seed: int, steps: int, kerb_run_dir: Path) -> dict[str, Any]:
    """Stable-Baselines3's TD3 (ddac) or DQN (dqn, the same tiles) for ``steps`` env steps, set
    up as kerb's run in ``kerb_run_dir`` was (:func:`sb3_model`), on the same native vector env
    (its ``num_envs``, env keywords and seed, hence the same procedural tracks at the same
    steps), then evaluated as kerb's final policy is."""
    agent, cfg = load_agent(kerb_run_dir)
    kerb_cfg = agent.config
    venv = kerb.make_vec(ENV_ID, cfg.num_envs, **cfg.env_options)
    tiling = None
    if algo == "dqn":
        tiling = kerb_cfg.tiling
        venv = TiledVectorActions(venv, tiling)
    env = sb3_vec_env(venv)
    env.seed(cfg.seed)
    model, record = sb3_model(algo, kerb_cfg, env, seed, steps)
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - t0
    env.close()
    policy = SB3Policy(model, discrete=algo == "dqn", tiling=tiling)
    evals = {
        t: evaluate(policy, ENV_ID, t, episodes=1, seed=0, max_laps=3, env_kwargs=train_env(algo))
        for t in held_out_tracks()
    }
    return {
        "steps": int(model.num_timesteps),
        "num_envs": cfg.num_envs,
        "wall_time_s": wall,
        "steps_per_s": model.num_timesteps / wall,
        "updates": int(model._n_updates),
        "updates_per_s": model._n_updates / wall,
        **record,
        "eval": {t: short_eval(e) for t, e in evals.items()},
    }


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
    prov = provenance()
    rows = []
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    with tempfile.TemporaryDirectory() as tmp:
        runs_root = args.keep_runs or Path(tmp)
        for seed in seeds:
            row: dict[str, Any] = {"seed": seed}
            run_dir = runs_root / f"{args.algo}_seed{seed}"
            row["kerb"] = kerb_run(args.algo, seed, args.minutes, run_dir, args.steps)
            if args.sb3:
                row["sb3"] = sb3_run(args.algo, seed, row["kerb"]["train"]["steps"], run_dir)
                row["kerb_over_sb3_steps_per_s"] = (
                    row["kerb"]["throughput"]["steps_per_s"] / row["sb3"]["steps_per_s"]
                )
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
        ratios = [r["kerb_over_sb3_steps_per_s"] for r in rows]
        result["kerb_over_sb3_steps_per_s"] = float(np.mean(ratios))
        result["kerb_over_sb3_steps_per_s_per_seed"] = ratios
        result["sb3_settings"] = rows[0]["sb3"]["settings"]
        result["sb3_differs"] = rows[0]["sb3"]["differs"]
    result["provenance"] = finish(prov)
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
    out["kerb_steps_per_s"] = round(k["throughput"]["steps_per_s"], 1)
    if "sb3" in row:
        out["sb3_wall_s"] = round(row["sb3"]["wall_time_s"], 1)
        out["sb3_steps_per_s"] = round(row["sb3"]["steps_per_s"], 1)
        out["kerb_over_sb3_steps_per_s"] = round(row["kerb_over_sb3_steps_per_s"], 2)
        out["sb3_laps"] = {t: e["laps_mean"] for t, e in row["sb3"]["eval"].items()}
    return out


if __name__ == "__main__":
    main()
