"""kerb's PPO beside Stable-Baselines3's PPO: the same env, the same settings where both have
them, one invocation, one machine.

kerb: ``kerb train --algo ppo --env kerb/LaneKeeping-v0 --out DIR --seed S --json`` (the tuned
default of :mod:`kerb.apps.defaults`, resolved here through the same API ``kerb train`` uses
and checked against the ``config.yaml`` the run wrote), then ``kerb eval DIR --track T`` on
every held-out track, for the checkpoint ``auto`` picks (the best validation one) and for the
final one. Its validations (every ``eval_every`` env steps on ``eval_track``, ``eval_max_laps``
laps at most) are read back from the run's ``metrics.jsonl``.

Stable-Baselines3: ``PPO("MlpPolicy", ...)`` right after, on the same native vector env
(``kerb.make_vec`` behind SB3's VecEnv API, :mod:`sb3_adapter`: the same ``num_envs``, env
keywords, seed, hence the same procedural tracks at the same steps) wrapped in
``VecNormalize`` with kerb's observation and reward normalisation. :func:`sb3_ppo` matches
kerb's agent config field by field and writes down what still differs (``sb3.differs``). A
callback validates the SB3 policy at the same steps as kerb (the same evaluation: kerb's
``evaluate`` on the same track from the same seed, its observations normalised by the
``VecNormalize`` statistics of the moment) and stops SB3 at kerb's step count, mid-rollout
where kerb stopped mid-rollout (neither learns from a partial rollout).

Times (both libraries alike): ``train_time_s`` excludes the validations (and kerb's
checkpoints: kerb's logged windows exclude both); ``wall_time_s`` includes them, from the start
of the training loop (after the env and the agent are built) to its end. The first 3-lap
validation is the first whose ``laps_mean`` reaches ``eval_max_laps``; its step, and the time
to it both ways (``train_time_s``: training up to that step; ``wall_time_s``: to the end of
that validation). ``sb3_over_kerb`` holds the ratios of SB3's times to kerb's: to the same
number of steps, and to the first 3-lap validation (None when either never lapped).

PufferLib (``pufferlib`` result key): what installing it here gives (``PUFFERLIB``); with
``--puffer``, its PuffeRL too, on the same env and normalisation with the settings it shares
(:mod:`puffer_adapter`, which says how to set it up; times scaled to kerb's steps, as it stops
at a whole rollout).

Run: ``.venv/bin/python benchmarks/ppo_vs_sb3.py [--seed 0] [--steps N] [--eval-every N]
[--wait-quiet 1.0] [--out FILE] [--puffer --puffer-op SO]``. Writes
``benchmarks/results/ppo_vs_sb3_LaneKeeping-v0.json`` (``--out`` elsewhere).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path
from typing import Any

from ppo_time_to_drive import kerb_cli
from sb3_adapter import (
    SB3Policy,
    activation,
    kerb_throughput,
    kerb_windows,
    sb3_vec_env,
    short_eval,
)

import kerb
from kerb.apps import defaults
from kerb.apps.protocol import held_out_tracks
from kerb.apps.provenance import Timer, finish, provenance, wait_for_quiet
from kerb.fileio import atomic_write_text
from kerb.train.config import RunConfig, make_run_config, read_run_config, to_plain
from kerb.train.evaluate import evaluate, make_eval_env

ENV_ID = "kerb/LaneKeeping-v0"
ALGO = "ppo"
RESULTS = Path(__file__).resolve().parent / "results"
DEFAULT_OUT = RESULTS / f"ppo_vs_sb3_{ENV_ID.split('/')[-1]}.json"

PUFFERLIB: dict[str, Any] = {
    "in_table": False,
    "tried_on": "2-core x86_64, Debian 12 (glibc 2.36), Python 3.11.7, torch 2.13.0 CPU, no "
    "CUDA runtime; PyPI through the configured index only (no other network)",
    "pufferlib 3.0.0": "does not install (pip install pufferlib, in a throwaway venv): PyPI has "
    "only its 60.7 MB sdist; building it pulls a CUDA torch (2.14.1 and the nvidia-* wheels, "
    "several GB) into the isolated build env, then its setup.py downloads raylib 5.5 from "
    "GitHub at build time and fails (URLError: name or service not known): no wheel",
    "pufferlib-core 3.0.23": "the Metta fork of PufferLib 3's core, a manylinux_2_34 wheel "
    "(5.5 MB) that pins torch==2.9.0 (the CUDA build on PyPI); installed with --no-deps beside "
    "torch 2.13.0 CPU it imports, but its compiled pufferlib._C links libtorch_cuda, "
    "libc10_cuda and libcudart.so.12 and does not load, and PuffeRL.train() then raises "
    "RuntimeError ('Training requires the pufferlib._C extension ...') at its first advantage "
    "computation: it cannot train on this machine as installed",
    "short run": "with a CPU build of its advantage kernel (the C++ source the wheel ships, "
    "pufferlib/extensions/pufferlib.cpp, compiled with g++ against torch 2.13 in about 40 s and "
    "loaded with torch.ops.load_library) PuffeRL drives kerb's native vector env through a "
    "PufferEnv adapter (benchmarks/puffer_adapter.py); --puffer adds it to the table",
    "caveat": "PuffeRL's PPO differs from kerb's and SB3's in kind, not only in settings "
    "(pufferlib.run.differs with --puffer): V-trace-clipped advantages per segment recomputed "
    "every minibatch, segments sampled per minibatch, rewards clamped to [-1, 1], truncations "
    "unbootstrapped, steps in whole rollouts; and it runs on a torch it was not built for",
}
"""The PufferLib finding (issue 14), written into the result as ``pufferlib``."""


# --- kerb ---------------------------------------------------------------------------------


def resolve_run(seed: int, steps: int | None, eval_every: int | None) -> RunConfig:
    """The run ``kerb train --algo ppo --env ENV --seed S [--steps N] [eval_every=N]``
    configures: the tuned default with those on top (``kerb train``'s own resolution)."""
    tuned = defaults.tuned(ALGO, ENV_ID)
    if tuned is None:
        raise SystemExit(f"no tuned default of {ALGO} on {ENV_ID}")
    return make_run_config(ALGO, ENV_ID, _overrides(seed, steps, eval_every), base=tuned.base)


def _overrides(seed: int, steps: int | None, eval_every: int | None) -> dict[str, str]:
    out = {"seed": str(seed)}
    if steps is not None:
        out["steps"] = str(steps)
    if eval_every is not None:
        out["eval_every"] = str(eval_every)
    return out


def _same_run(a: RunConfig, b: RunConfig) -> bool:
    """The train and agent configs agree (the device aside: ``auto`` is resolved per machine)."""
    agent_a, agent_b = to_plain(a.agent), to_plain(b.agent)
    agent_a.pop("device", None)
    agent_b.pop("device", None)
    return to_plain(a.train) == to_plain(b.train) and agent_a == agent_b


def kerb_side(run: RunConfig, out: Path) -> dict[str, Any]:
    """Train with ``kerb train`` (the CLI, as a user would), read back its validations and
    throughput, evaluate the best and the final checkpoints on every held-out track."""
    cfg = run.train
    args = ["train", "--algo", ALGO, "--env", ENV_ID, "--out", str(out)]
    args += ["--seed", str(cfg.seed), "--steps", str(cfg.steps), f"eval_every={cfg.eval_every}"]
    args += ["--no-progress", "--json"]
    with Timer() as process:
        summary = kerb_cli(*args)
    if summary.get("interrupted"):
        raise SystemExit(f"kerb train was interrupted by {summary['interrupted']}")
    if not _same_run(read_run_config(out), run):
        raise SystemExit(f"{out}/config.yaml is not the run resolved here: the comparison is off")
    throughput = kerb_throughput(out)
    validations = []
    for row, _, seconds in kerb_windows(out):
        if "eval/laps_mean" in row:
            ev = {k.removeprefix("eval/"): v for k, v in row.items() if k.startswith("eval/")}
            validations.append(
                {
                    "step": row["step"],
                    "train_time_s": round(seconds, 3),
                    "wall_time_s": row["wall_time_s"],
                    **short_eval(ev),
                }
            )
    held_out: dict[str, Any] = {}
    for track in held_out_tracks():
        best = kerb_cli("eval", str(out), "--track", track, "--json")
        final = kerb_cli("eval", str(out), "--track", track, "--checkpoint", "latest", "--json")
        held_out[track] = {
            "best": {**short_eval(best), "checkpoint_step": best["checkpoint_step"]},
            "final": {**short_eval(final), "checkpoint_step": final["checkpoint_step"]},
        }
    return {
        "command": " ".join(["kerb", *args]).replace(str(out), "DIR"),
        "steps": summary["steps"],
        "wall_time_s": summary["wall_time_s"],
        "train_time_s": round(throughput["seconds"], 3),
        "steps_per_s": round(throughput["steps_per_s"], 1),
        "steps_per_s_with_evals": summary["steps_per_s"],
        "process_wall_time_s": round(process.wall_time_s, 3),
        "phases_s": summary["phases_s"],
        "updates": throughput["updates"],
        "validations": validations,
        "first_3_lap_validation": first_lapping(validations, cfg.eval_max_laps),
        "held_out": held_out,
        "held_out_note": "best: the checkpoint kerb eval picks (auto: the best validation one, "
        "most laps then best_by); final: the last one (like SB3's)",
    }


def first_lapping(validations: list[dict[str, Any]], laps: int) -> dict[str, Any] | None:
    """The first validation that drove ``laps`` laps (its step and times), None if none did."""
    for v in validations:
        if v["laps_mean"] >= laps:
            return {
                k: v[k]
                for k in ("step", "train_time_s", "wall_time_s", "off_track_rate", "mean_speed_kmh")
            }
    return None


# --- Stable-Baselines3 --------------------------------------------------------------------


def sb3_ppo(cfg: Any, env: Any, seed: int, num_envs: int, ortho_init: bool) -> tuple[Any, dict]:
    """The SB3 PPO counterpart of kerb's PPO config ``cfg`` over ``env`` (the VecNormalize'd
    adapter), matched field by field; the model and a record of the settings, how each shared
    one was matched and what still differs."""
    import torch
    from stable_baselines3 import PPO

    unmatched = {
        "net": cfg.net != "mlp",
        "actions": cfg.actions != "gaussian",
        "lr_end": cfg.lr_end is not None and cfg.lr_decay_steps > 0,
        "ent_coef_end": cfg.ent_coef_end is not None and cfg.ent_decay_steps > 0,
        "initial_action": bool(cfg.initial_action),
    }
    bad = [k for k, v in unmatched.items() if v]
    if bad:
        raise SystemExit(f"kerb's PPO setting(s) {', '.join(bad)} have no SB3 counterpart here")
    rollout = num_envs * cfg.n_steps
    if rollout % cfg.minibatches:
        raise SystemExit(f"a rollout of {rollout} does not split into {cfg.minibatches} batches")
    device = getattr(cfg, "device", "cpu")
    settings: dict[str, Any] = {
        "n_steps": cfg.n_steps,
        "batch_size": rollout // cfg.minibatches,
        "n_epochs": cfg.epochs,
        "learning_rate": cfg.lr,
        "gamma": cfg.gamma,
        "gae_lambda": cfg.gae_lambda,
        "clip_range": cfg.clip,
        "clip_range_vf": cfg.clip_value,
        "normalize_advantage": cfg.norm_adv,
        "ent_coef": cfg.ent_coef,
        # SB3's value loss is the mean squared error, kerb's half of it.
        "vf_coef": cfg.vf_coef / 2.0,
        "max_grad_norm": cfg.max_grad_norm,
        "target_kl": cfg.target_kl,
        "seed": seed,
        "device": device,
        "verbose": 0,
        "policy_kwargs": {
            "net_arch": {"pi": list(cfg.hidden), "vf": list(cfg.hidden)},
            "activation_fn": activation(cfg.activation),
            "log_std_init": cfg.log_std_init,
            "ortho_init": ortho_init,
        },
    }
    model = PPO("MlpPolicy", env, **settings)
    if not ortho_init:
        # kerb's initialisation: torch's default for every layer, then the policy's output
        # layer scaled by 0.01 with a zero bias (SB3 without ortho_init keeps torch's default).
        with torch.no_grad():
            model.policy.action_net.weight.mul_(0.01)
            model.policy.action_net.bias.zero_()
    matched = [
        f"num_envs {num_envs}, n_steps {cfg.n_steps}: a rollout of {rollout} transitions",
        f"minibatches {cfg.minibatches} -> batch_size {rollout // cfg.minibatches}, epochs "
        f"{cfg.epochs} -> n_epochs (both draw a fresh permutation per epoch)",
        f"hidden {list(cfg.hidden)} {cfg.activation}: separate policy and value MLPs in both "
        "(net_arch pi/vf; SB3's flatten extractor has no weights), one Adam (eps 1e-5 both) over "
        "both nets and the log std",
        f"lr {cfg.lr} constant, gamma {cfg.gamma}, gae_lambda {cfg.gae_lambda}, clip {cfg.clip}, "
        f"ent_coef {cfg.ent_coef}, max_grad_norm {cfg.max_grad_norm} (global norm), clip_value "
        f"{cfg.clip_value} -> clip_range_vf, target_kl {cfg.target_kl}",
        f"vf_coef {cfg.vf_coef} -> {cfg.vf_coef / 2.0}: kerb's value loss is MSE/2, SB3's MSE "
        "(the same gradient)",
        f"norm_adv {cfg.norm_adv}: per minibatch in both, (a - mean) / (std + 1e-8)",
        f"gaussian actions, log_std_init {cfg.log_std_init}, state-independent log std: kerb "
        "samples in units of the box's half-range, SB3 in env units; the box is [-1, 1]^2, so "
        "both clip the sample to the box for the env and score the unclipped one; the "
        "deterministic action is the mean clipped to the box in both",
        f"norm_obs {cfg.norm_obs} (clip {cfg.obs_clip}), norm_reward {cfg.norm_reward} (clip "
        f"{cfg.reward_clip}) -> VecNormalize with the same running mean/var (count 1e-4, eps "
        "1e-8), the same discounted-return scaling reset at episode ends, the same update order "
        "(statistics updated with each observation before it is normalised)",
        "GAE with truncations bootstrapped by the value of the true final observation and "
        "terminations not (SB3 adds gamma V(final) to the reward of a TimeLimit.truncated step)",
        "the same stop: kerb's step count, mid-rollout where kerb stopped mid-rollout (the "
        "partial rollout unlearnt in both); validations at the same steps",
    ]
    differs = [
        "the random streams (weights, action noise, minibatch order) are each library's own",
        "SB3 normalises observations in numpy float64 before the policy (VecNormalize), kerb in "
        "torch float32 inside its model",
        "kerb checkpoints every checkpoint_every_s (60 s) of wall time, at step 0 and at the "
        "end, and keeps the best validation checkpoint; SB3 does neither (train_time_s excludes "
        "kerb's checkpoints, wall_time_s includes them)",
        "kerb logs metrics.jsonl and TensorBoard every log_every (1000) env steps, here every "
        "vector step; SB3 runs with verbose=0 and log_interval=None",
        "held out: kerb's reported policy is its best validation checkpoint (also its final "
        "one, like with like); SB3's is the final policy",
    ]
    if ortho_init:
        differs.insert(
            0,
            "initialisation: SB3's orthogonal one (gains sqrt 2, 0.01 for the "
            "policy output, 1 for the value output); kerb's is torch's default with "
            "the policy output x0.01 and zero bias",
        )
    else:
        matched.append(
            "initialisation: torch's default for every layer, the policy output "
            "x0.01 with zero bias (SB3's ortho_init off): the same distribution"
        )
    if cfg.clip_value is not None:
        differs.append(
            "value clipping: SB3 takes the clipped value's error, kerb the larger of "
            "the clipped and unclipped errors"
        )
    if cfg.target_kl is not None:
        differs.append("target_kl: SB3 stops before the minibatch's step, kerb after it")
    plain = dict(settings)
    plain["policy_kwargs"] = {
        k: (v.__name__ if isinstance(v, type) else v) for k, v in settings["policy_kwargs"].items()
    }
    return model, {"settings": plain, "matched": matched, "differs": differs}


class Validations:
    """kerb's validation of a policy during training, as kerb's loop does it (one env on
    ``eval_track`` reused, ``eval_episodes`` deterministic episodes from ``seed``,
    ``eval_max_laps`` laps at most) every ``eval_every`` env steps; each with the training time
    before it (the validations excluded) and the wall time at its end, from ``t0``."""

    def __init__(self, policy: Any, cfg: Any) -> None:
        self.policy = policy
        self.cfg = cfg
        self.rows: list[dict[str, Any]] = []
        self.eval_s = 0.0
        self.t0 = 0.0
        self.env: Any = None
        self.next_step = cfg.eval_every if cfg.eval_every else math.inf

    def due(self, step: int) -> bool:
        return step >= self.next_step

    def run(self, step: int) -> None:
        cfg = self.cfg
        start = time.perf_counter()
        if self.env is None:
            self.env = make_eval_env(
                ENV_ID,
                env_kwargs=cfg.env_options,
                track=cfg.eval_track,
                max_laps=cfg.eval_max_laps,
                agent=self.policy,
            )
        ev = evaluate(
            self.policy,
            ENV_ID,
            cfg.eval_track,
            cfg.eval_episodes,
            seed=cfg.seed,
            max_laps=cfg.eval_max_laps,
            env=self.env,
        )
        end = time.perf_counter()
        train_s = start - self.t0 - self.eval_s
        self.eval_s += end - start
        times = {"train_time_s": round(train_s, 3), "wall_time_s": round(end - self.t0, 3)}
        self.rows.append({"step": step, **times, **short_eval(ev)})
        if cfg.eval_every:
            self.next_step = (step // cfg.eval_every + 1) * cfg.eval_every

    def final(self, step: int) -> None:
        """kerb's validation at the end of training (unless one ran at that step)."""
        if self.cfg.eval_every and (not self.rows or self.rows[-1]["step"] != step):
            self.run(step)
        if self.env is not None:
            self.env.close()


def _validation_callback(validations: Validations, stop_at: int, rollout: int) -> Any:
    """SB3 callback: the validations at kerb's steps (after the update where kerb validates
    after one), the collection time per rollout; stops the run at ``stop_at`` env steps when
    that falls mid-rollout (at a rollout's end SB3's own loop stops after learning from it, as
    kerb does)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class _Validation(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.collect_s = 0.0
            self._rollout_t0 = 0.0
            self._rollout_eval_s = 0.0
            self.pending: int | None = None

        def _on_training_start(self) -> None:
            validations.t0 = time.perf_counter()

        def _on_rollout_start(self) -> None:
            if self.pending is not None:  # due at the previous rollout's end: after its update
                validations.run(self.pending)
                self.pending = None
            self._rollout_t0 = time.perf_counter()
            self._rollout_eval_s = validations.eval_s

        def _on_rollout_end(self) -> None:
            spent = time.perf_counter() - self._rollout_t0
            self.collect_s += spent - (validations.eval_s - self._rollout_eval_s)

        def _on_step(self) -> bool:
            step = self.model.num_timesteps
            if step >= stop_at:
                return step % rollout == 0  # the final validation follows learn()
            if validations.due(step):
                if step % rollout:
                    validations.run(step)
                else:  # kerb validates after the update this step triggers
                    self.pending = step
                    validations.next_step = math.inf
            return True

    return _Validation()


def normalized_env(run: RunConfig) -> Any:
    """The run's native vector env (``kerb.make_vec``: its num_envs and env keywords, seeded
    with its seed) behind SB3's VecEnv API and ``VecNormalize`` with kerb PPO's observation
    and reward normalisation (the same running statistics, clips and discount)."""
    from stable_baselines3.common.vec_env import VecNormalize

    cfg, agent = run.train, run.agent
    venv = kerb.make_vec(ENV_ID, cfg.num_envs, **cfg.env_options)
    env = VecNormalize(
        sb3_vec_env(venv),
        norm_obs=agent.norm_obs,
        norm_reward=agent.norm_reward,
        clip_obs=agent.obs_clip,
        clip_reward=agent.reward_clip,
        gamma=agent.gamma,
        epsilon=1e-8,
    )
    env.seed(cfg.seed)
    return env


def sb3_side(run: RunConfig, steps: int, ortho_init: bool) -> dict[str, Any]:
    """SB3's PPO set up as kerb's run (:func:`sb3_ppo`) for exactly kerb's ``steps``, validated
    at kerb's steps, then its final policy on every held-out track."""
    import torch

    cfg, agent = run.train, run.agent
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    with Timer() as setup:
        env = normalized_env(run)
        model, record = sb3_ppo(agent, env, cfg.seed, cfg.num_envs, ortho_init)
    policy = SB3Policy(model, discrete=False, tiling=None, normalize_obs=env.normalize_obs)
    validations = Validations(policy, cfg)
    callback = _validation_callback(validations, steps, cfg.num_envs * agent.n_steps)
    start = time.perf_counter()
    model.learn(total_timesteps=steps, callback=callback, log_interval=None)
    t0 = validations.t0  # after SB3's env reset (kerb's clock starts after its own too)
    train_s = time.perf_counter() - t0 - validations.eval_s
    if model.num_timesteps != steps:
        raise SystemExit(f"SB3 stopped at {model.num_timesteps} steps, kerb at {steps}")
    validations.final(steps)  # kerb's final validation, after its last update
    wall = time.perf_counter() - t0
    env.close()
    held_out = {}
    for t in held_out_tracks():
        ev = evaluate(policy, ENV_ID, t, cfg.eval_episodes, seed=0, env_kwargs=cfg.env_options)
        held_out[t] = short_eval(ev)
    return {
        "steps": int(model.num_timesteps),
        "wall_time_s": round(wall, 3),
        "train_time_s": round(train_s, 3),
        "steps_per_s": round(steps / train_s, 1),
        "steps_per_s_with_evals": round(steps / wall, 1),
        "setup_s": round(setup.wall_time_s + t0 - start, 3),
        "device": str(model.device),
        "phases_s": {
            "collect": round(callback.collect_s, 3),
            "train_and_other": round(train_s - callback.collect_s, 3),
            "validation": round(validations.eval_s, 3),
        },
        # Gradient steps, as kerb counts them (SB3's _n_updates counts epochs).
        "updates": int(model._n_updates) * agent.minibatches,
        "torch_threads": torch.get_num_threads(),
        **record,
        "validations": validations.rows,
        "first_3_lap_validation": first_lapping(validations.rows, cfg.eval_max_laps),
        "held_out": {t: {"final": e} for t, e in held_out.items()},
    }


# --- PufferLib ----------------------------------------------------------------------------


def puffer_side(run: RunConfig, steps: int, op: Path | None, data_dir: Path) -> dict[str, Any]:
    """PufferLib's PuffeRL set up as kerb's run (:mod:`puffer_adapter`) for at least kerb's
    ``steps`` (whole rollouts), validated after the first rollout at or past each of kerb's
    validation steps, then its final policy on every held-out track."""
    import puffer_adapter as pa
    import torch

    pufferl = pa.import_pufferl(op)
    cfg, agent = run.train, run.agent
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)  # PuffeRL seeds nothing itself
    with Timer() as setup:
        norm = normalized_env(run)
        env = pa.puffer_env(norm)
        space = norm.action_space
        net = pa.Policy(norm.observation_space.shape[0], space.shape[0], agent)
        config = pa.puffer_config(agent, cfg.num_envs, steps, cfg.seed, data_dir)
        trainer = pufferl.PuffeRL(config, env, net)
    policy = pa.EvalPolicy(net, norm.normalize_obs, space.low, space.high)
    validations = Validations(policy, cfg)
    validations.t0 = t0 = time.perf_counter()
    collect_s = learn_s = 0.0
    try:
        while trainer.global_step < steps:
            c0 = time.perf_counter()
            trainer.evaluate()  # PuffeRL's name for collecting a rollout
            c1 = time.perf_counter()
            trainer.train()
            collect_s, learn_s = collect_s + c1 - c0, learn_s + time.perf_counter() - c1
            if validations.due(trainer.global_step) and trainer.global_step < steps:
                validations.run(trainer.global_step)
    finally:
        trainer.utilization.stop()
    done = int(trainer.global_step)
    train_s = time.perf_counter() - t0 - validations.eval_s
    validations.final(done)
    wall = time.perf_counter() - t0
    env.close()
    held_out = {}
    for t in held_out_tracks():
        ev = evaluate(policy, ENV_ID, t, cfg.eval_episodes, seed=0, env_kwargs=cfg.env_options)
        held_out[t] = {"final": short_eval(ev)}
    import pufferlib

    return {
        "version": getattr(pufferlib, "__version__", None) or "pufferlib-core 3.0.23",
        "steps": done,
        "wall_time_s": round(wall, 3),
        "train_time_s": round(train_s, 3),
        "steps_per_s": round(done / train_s, 1),
        "steps_per_s_with_evals": round(done / wall, 1),
        "setup_s": round(setup.wall_time_s, 3),
        "phases_s": {
            "collect": round(collect_s, 3),
            "train": round(learn_s, 3),
            "validation": round(validations.eval_s, 3),
        },
        "torch_threads": torch.get_num_threads(),
        "cpu_op": str(op) if op is not None else None,
        "settings": {k: v for k, v in config.items() if k not in ("data_dir", "env")},
        "matched": pa.MATCHED,
        "differs": pa.DIFFERS,
        "validations": validations.rows,
        "first_3_lap_validation": first_lapping(validations.rows, cfg.eval_max_laps),
        "held_out": held_out,
    }


# --- the comparison -----------------------------------------------------------------------


def ratios(k: dict[str, Any], o: dict[str, Any]) -> dict[str, Any]:
    """The other library's times over kerb's: to the same number of steps (its times scaled to
    kerb's steps where it stopped elsewhere, in whole rollouts) and to the first 3-lap
    validation (None where either never lapped), each without and with the validations."""

    def ratio(a: float | None, b: float | None) -> float | None:
        return round(a / b, 3) if a is not None and b else None

    scale = k["steps"] / o["steps"]
    fk, fo = k["first_3_lap_validation"] or {}, o["first_3_lap_validation"] or {}
    return {
        "time_to_same_steps": {
            "train_time": ratio(o["train_time_s"] * scale, k["train_time_s"]),
            "wall_time": ratio(o["wall_time_s"] * scale, k["wall_time_s"]),
            "steps_scale": round(scale, 6),
        },
        "time_to_first_3_lap_validation": {
            "train_time": ratio(fo.get("train_time_s"), fk.get("train_time_s")),
            "wall_time": ratio(fo.get("wall_time_s"), fk.get("wall_time_s")),
            "steps": ratio(fo.get("step"), fk.get("step")),
        },
        "kerb_steps_per_s_over_theirs": ratio(k["steps_per_s"], o["steps_per_s"]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=None, help="default: the tuned budget")
    parser.add_argument(
        "--eval-every",
        type=int,
        default=None,
        help="validation interval [env steps] (default: the tuned one)",
    )
    parser.add_argument(
        "--sb3-ortho-init",
        action="store_true",
        help="SB3's own orthogonal initialisation instead of kerb's",
    )
    parser.add_argument(
        "--puffer",
        action="store_true",
        help="also PufferLib's PuffeRL (see benchmarks/puffer_adapter.py)",
    )
    parser.add_argument(
        "--puffer-op",
        type=Path,
        default=None,
        metavar="SO",
        help="a CPU build of PufferLib's kernel (built here if missing)",
    )
    parser.add_argument("--wait-quiet", type=float, default=None, metavar="LOAD")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="the result file")
    parser.add_argument(
        "--keep-runs",
        type=Path,
        default=None,
        help="keep kerb's run directory here (default: deleted)",
    )
    args = parser.parse_args()
    run = resolve_run(args.seed, args.steps, args.eval_every)
    quiet = wait_for_quiet(args.wait_quiet) if args.wait_quiet else None
    prov = provenance()
    with tempfile.TemporaryDirectory(prefix="kerb-ppo-sb3-") as tmp:
        root = args.keep_runs or Path(tmp)
        kerb_result = kerb_side(run, root / f"kerb_ppo_seed{args.seed}")
    print(_line("kerb", kerb_result), flush=True)
    sb3_result = sb3_side(run, kerb_result["steps"], args.sb3_ortho_init)
    print(_line("sb3", sb3_result), flush=True)
    puffer: dict[str, Any] = dict(PUFFERLIB)
    if args.puffer:
        with tempfile.TemporaryDirectory(prefix="kerb-ppo-puffer-") as tmp:
            puffer_result = puffer_side(run, kerb_result["steps"], args.puffer_op, Path(tmp))
        print(_line("pufferlib", puffer_result), flush=True)
        puffer.update(
            in_table=True, run=puffer_result, over_kerb=ratios(kerb_result, puffer_result)
        )
    import stable_baselines3

    result = {
        "benchmark": "ppo_vs_sb3",
        "env_id": ENV_ID,
        "seed": args.seed,
        "steps": kerb_result["steps"],
        "tracks": {"validation": run.train.eval_track, "held_out": held_out_tracks()},
        "kerb_config": {
            "train": {k: v for k, v in to_plain(run.train).items() if k != "env_kwargs"},
            "env": to_plain(run.train.env_options),
            "agent": to_plain(run.agent),
        },
        "order": "kerb first, then SB3, one after the other in this process's invocation",
        "sb3_over_kerb": ratios(kerb_result, sb3_result),
        "kerb": kerb_result,
        "sb3": {"version": stable_baselines3.__version__, **sb3_result},
        "pufferlib": puffer,
        "quiet": quiet,
        "provenance": finish(prov),
    }
    atomic_write_text(args.out, json.dumps(result, indent=2))
    print(json.dumps({"sb3_over_kerb": result["sb3_over_kerb"]}, indent=2))
    print(f"wrote {args.out}")


def _line(name: str, r: dict[str, Any]) -> str:
    first = r["first_3_lap_validation"]
    lapped = (
        f"first 3-lap validation at {first['step']:,} steps ({first['train_time_s']:.0f} s "
        f"training, {first['wall_time_s']:.0f} s wall)"
        if first
        else "no 3-lap validation"
    )
    laps = "; ".join(f"{t} {e['final']['laps_mean']:.0f} laps" for t, e in r["held_out"].items())
    return (
        f"{name}: {r['steps']:,} steps in {r['train_time_s']:.1f} s training "
        f"({r['steps_per_s']:,.0f} steps/s), {r['wall_time_s']:.1f} s with validations; "
        f"{lapped}; final policy: {laps}"
    )


if __name__ == "__main__":
    main()
