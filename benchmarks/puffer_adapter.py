"""PufferLib's PPO (PuffeRL, pufferlib-core 3.0.23) over kerb's native vector env, for
``ppo_vs_sb3.py --puffer``. Not a dependency of kerb: PufferLib is found on ``PYTHONPATH``.

Setting it up here (no CUDA, CPU torch 2.13; see ``PUFFERLIB`` in ``ppo_vs_sb3.py`` for why
``pip install pufferlib`` does not do it)::

    .venv/bin/pip install --no-deps --target /tmp/puffer_pkgs pufferlib-core==3.0.23 psutil \\
        rich-argparse pyro-ppl pyro-api opt_einsum nvidia-ml-py tqdm
    PYTHONPATH=/tmp/puffer_pkgs .venv/bin/python benchmarks/ppo_vs_sb3.py --puffer \\
        --puffer-op /tmp/puffer_cpu_op.so

The wheel's compiled ``pufferlib._C`` needs CUDA torch 2.9.0; without it PuffeRL cannot train
(its advantage kernel lives there). ``--puffer-op PATH`` loads a CPU build of that kernel from
PATH, compiling it first with g++ from the C++ source the wheel ships
(``pufferlib/extensions/pufferlib.cpp``, about 40 s) when PATH does not exist yet.

The env: kerb's vector env behind SB3's VecEnv API and SB3's ``VecNormalize`` (kerb's
observation and reward normalisation, which PufferLib has not got), then a ``PufferEnv`` over
that. PuffeRL ignores truncations, so an episode end of either kind is a terminal here.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import sysconfig
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from sb3_adapter import activation
from torch import nn


def import_pufferl(op: Path | None) -> Any:
    """``pufferlib.pufferl`` with a working advantage kernel (its own ``_C``, else the CPU build
    at ``op``, compiled there first if missing); the interpreter-wide settings its import makes
    (RuntimeWarnings as errors, a SIGINT handler that exits at once, rich tracebacks) undone."""
    excepthook = sys.excepthook
    sigint = signal.getsignal(signal.SIGINT)
    try:
        import pufferlib
        import pufferlib.pufferl as pufferl
    except ImportError as err:
        raise SystemExit(f"--puffer: PufferLib is not importable ({err}); see {__file__}") from None
    finally:
        warnings.filterwarnings("default", category=RuntimeWarning)
        signal.signal(signal.SIGINT, sigint)
        sys.excepthook = excepthook
    if not pufferl._C_AVAILABLE:
        if op is None:
            raise SystemExit(
                "--puffer: pufferlib._C does not load here (it needs CUDA torch 2.9.0) and "
                "PuffeRL cannot train without it: pass --puffer-op PATH for a CPU build of its "
                "kernel"
            )
        if not op.exists():
            build_cpu_op(Path(pufferlib.__file__).parent / "extensions" / "pufferlib.cpp", op)
        torch.ops.load_library(str(op))
        pufferl._C_AVAILABLE = True
    pufferl.PuffeRL.print_dashboard = lambda self, *a, **k: None  # no terminal dashboard
    return pufferl


def build_cpu_op(source: Path, out: Path) -> None:
    """Compile PufferLib's C++ operators (``compute_puff_advantage`` has a CPU kernel) against
    this torch."""
    root = Path(torch.__file__).parent
    abi = int(torch._C._GLIBCXX_USE_CXX11_ABI)
    cmd = ["g++", "-shared", "-fPIC", "-O2", "-std=c++17", f"-D_GLIBCXX_USE_CXX11_ABI={abi}",
           f"-I{root / 'include'}", f"-I{root / 'include/torch/csrc/api/include'}",
           f"-I{sysconfig.get_paths()['include']}", str(source), f"-L{root / 'lib'}", "-ltorch",
           "-ltorch_cpu", "-lc10", f"-Wl,-rpath,{root / 'lib'}", "-o", str(out)]  # fmt: skip
    print(f"--puffer: compiling {source.name} -> {out}", file=sys.stderr, flush=True)
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"--puffer: g++ failed ({proc.returncode}):\n{proc.stderr[-3000:]}")


def puffer_env(vec_env: Any) -> Any:
    """A ``PufferEnv`` of ``vec_env``'s sub-environments (an SB3 VecEnv, same-step autoreset)."""
    import pufferlib

    class _KerbPuffer(pufferlib.PufferEnv):
        def __init__(self) -> None:
            self.single_observation_space = vec_env.observation_space
            self.single_action_space = vec_env.action_space
            self.num_agents = vec_env.num_envs
            super().__init__()

        def reset(self, seed: int | None = None) -> tuple[np.ndarray, list]:
            self.observations[:] = vec_env.reset()
            return self.observations, []

        def step(self, actions: np.ndarray) -> tuple:
            obs, rewards, dones, _ = vec_env.step(np.asarray(actions, dtype=np.float32))
            self.observations[:] = obs
            self.rewards[:] = rewards
            self.terminals[:] = dones
            self.truncations[:] = False
            return self.observations, self.rewards, self.terminals, self.truncations, []

        def close(self) -> None:
            vec_env.close()

    return _KerbPuffer()


class Policy(nn.Module):
    """kerb's PPO networks for PuffeRL: separate policy and value MLPs, a state-independent log
    std, kerb's initialisation (torch's default, the policy output x0.01 with zero bias)."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: Any) -> None:
        super().__init__()
        self.pi = _mlp(obs_dim, cfg.hidden, act_dim, cfg.activation)
        self.vf = _mlp(obs_dim, cfg.hidden, 1, cfg.activation)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(cfg.log_std_init)))
        self.hidden_size = int(cfg.hidden[-1])
        with torch.no_grad():
            self.pi[-1].weight.mul_(0.01)
            self.pi[-1].bias.zero_()

    def forward_eval(self, obs: torch.Tensor, state: Any = None) -> tuple[Any, torch.Tensor]:
        x = obs.float()
        mean = self.pi(x)
        return torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean)), self.vf(x)

    def forward(self, obs: torch.Tensor, state: Any = None) -> tuple[Any, torch.Tensor]:
        return self.forward_eval(obs, state)


def _mlp(inputs: int, hidden: tuple[int, ...], outputs: int, act: str) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(inputs, width), activation(act)()]
        inputs = width
    return nn.Sequential(*layers, nn.Linear(inputs, outputs))


class EvalPolicy:
    """The deterministic policy as kerb's evaluation drives it: the observation normalised by
    the training statistics, the Gaussian's mean clipped to the action box."""

    algo = "pufferlib"
    discrete = False

    def __init__(self, policy: Policy, normalize_obs: Any, low: np.ndarray, high: np.ndarray):
        self.policy = policy
        self.normalize_obs = normalize_obs
        self.low, self.high = low, high

    def start_episodes(self, starts: np.ndarray) -> None:
        """Feed-forward: nothing is kept between steps."""

    @torch.no_grad()
    def act(self, obs: np.ndarray, *, explore: bool) -> np.ndarray:
        x = torch.as_tensor(np.asarray(self.normalize_obs(obs), dtype=np.float32))
        return np.clip(self.policy.pi(x).numpy(), self.low, self.high)


def puffer_config(cfg: Any, num_envs: int, steps: int, seed: int, data_dir: Path) -> dict:
    """PuffeRL's config from kerb's PPO config ``cfg``, the shared settings matched."""
    batch = num_envs * cfg.n_steps
    return {
        "env": "kerb/LaneKeeping-v0",
        "seed": seed,
        "torch_deterministic": True,
        "device": "cpu",
        "cpu_offload": False,
        "use_rnn": False,
        "compile": False,
        "compile_mode": "default",
        "compile_fullgraph": False,
        "precision": "float32",
        "optimizer": "adam",
        "learning_rate": cfg.lr,
        "adam_beta1": 0.9,
        "adam_beta2": 0.999,
        "adam_eps": 1e-5,
        "anneal_lr": False,
        "total_timesteps": steps,
        "batch_size": batch,
        "bptt_horizon": cfg.n_steps,
        "minibatch_size": batch // cfg.minibatches,
        "max_minibatch_size": batch // cfg.minibatches,
        "update_epochs": cfg.epochs,
        "gamma": cfg.gamma,
        "gae_lambda": cfg.gae_lambda,
        "clip_coef": cfg.clip,
        "vf_clip_coef": cfg.clip_value if cfg.clip_value is not None else 1e9,
        "vf_coef": cfg.vf_coef,
        "ent_coef": cfg.ent_coef,
        "max_grad_norm": cfg.max_grad_norm,
        "prio_alpha": 0.0,
        "prio_beta0": 1.0,
        "vtrace_rho_clip": 1.0,
        "vtrace_c_clip": 1.0,
        "checkpoint_interval": 10**9,
        "data_dir": str(data_dir),
    }


MATCHED = [
    "num_envs x n_steps -> batch_size, bptt_horizon = n_steps; minibatches -> minibatch_size "
    "(= max_minibatch_size), epochs -> update_epochs: the same gradient steps per rollout",
    "lr constant (anneal_lr off), Adam eps 1e-5, gamma, gae_lambda, clip -> clip_coef, "
    "vf_coef (its value loss is MSE/2 like kerb's), ent_coef, max_grad_norm",
    "networks: kerb's MLPs, separate policy and value, state-independent log std from "
    "log_std_init, kerb's initialisation",
    "observation and reward normalisation: kerb's, by SB3's VecNormalize in the env adapter "
    "(PufferLib has none); advantages normalised per minibatch (PuffeRL always does)",
    "the same env, seed and track schedule; the sample clipped to the box for the env, the "
    "unclipped one scored; deterministic action: the mean clipped to the box",
]

DIFFERS = [
    "advantages: PuffeRL's V-trace form of GAE (rho and c clipped at 1) recomputed with the "
    "latest ratios before every minibatch, per bptt_horizon segment: a segment's last step gets "
    "no advantage and is not bootstrapped into the next rollout",
    "minibatches: segments (one env's n_steps steps) drawn by torch.multinomial per minibatch "
    "(prio_alpha 0: uniform), not a permutation of transitions per epoch",
    "normalised rewards clamped to [-1, 1] (kerb: reward_clip 10)",
    "truncations end the episode unbootstrapped (PuffeRL ignores its truncation flag)",
    "value clipping is always on in PuffeRL: vf_clip_coef 1e9 here (kerb: no clip)",
    "steps in whole rollouts: PuffeRL stops at the first rollout end at or past kerb's steps; "
    "validations after the first rollout at or past each eval_every",
    "pufferlib-core pins torch 2.9.0 (CUDA); run here on torch 2.13 CPU with a hand-built CPU "
    "advantage kernel",
    "the random streams are each library's own",
]
