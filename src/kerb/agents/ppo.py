"""PPO: clipped proximal policy optimisation with GAE, over one wide batch of cars.

On-policy learning that keeps up with the batched simulator: every vector step acts for all
``B`` cars with one forward pass, ``n_steps`` of them make a rollout of ``n_steps * B``
transitions, and the update runs ``epochs`` passes of ``minibatches`` Adam steps over it. No
Python loop runs over cars.

- The policy and the value function are separate networks of the ``net`` composition (an MLP
  by default) over the observation normalised by running statistics (``norm_obs``; they live in
  the state dict, so checkpoints, ``kerb eval`` and ``kerb export`` use them).
- ``actions``: ``gaussian`` samples u ~ N(mean, std) in units of the action box's half-range
  and clips ``center + half_range * u`` to the box; ``squashed`` maps it through tanh instead
  (its log-probability has the tanh Jacobian); ``tiles`` is a categorical policy over the tiled
  actions of DQN (``steer_tiles`` x ``pedal_tiles``).
- Advantages by GAE(``gamma``, ``gae_lambda``): a truncated episode is bootstrapped with the
  value of its true final observation, a terminated one is not. Advantages are normalised per
  minibatch (``norm_adv``), rewards scaled by the running std of the discounted return
  (``norm_reward``).
- Schedules: the learning rate decays linearly from ``lr`` to ``lr_end`` and the entropy bonus
  from ``ent_coef`` to ``ent_coef_end`` over ``*_decay_steps`` env transitions.

A partial rollout is part of :meth:`PPOAgent.buffer_state`, so a run killed mid-rollout resumes
exactly.

Device (``device``): the networks, the observation statistics and the rollout live on it; the
reward statistics stay on the host with the rewards, and action sampling and minibatch order
are drawn on the CPU (the agent's torch generator) and moved over, so a seed draws the same on
every device.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from kerb import rng
from kerb.agents import common
from kerb.agents.ppo_math import (
    ObservationNormalizer,
    RunningMeanStd,
    clipped_policy_loss,
    gae,
    gaussian_entropy,
    gaussian_log_prob,
    squashed_log_prob,
    value_loss,
)
from kerb.envs.actions import ActionTiling
from kerb.errors import ConfigError
from kerb.nets.compose import FEEDFORWARD_NETS, NetSpec, build_encoder, is_image
from kerb.nets.mlp import ACTIVATIONS
from kerb.nets.numpy_mlp import numpy_forward

ACTION_MODES = ("gaussian", "squashed", "tiles")
FAST_BATCH = 16
"""Deterministic actions of at most this many observations are computed in numpy (a plain
MLP policy): evaluation's single car is bound by torch's per-call overhead otherwise."""


@dataclass(frozen=True)
class PPOConfig:
    """Hyper-parameters of :class:`PPOAgent` (``kerb train --algo ppo key=value``)."""

    algo: ClassVar[str] = "ppo"

    seed: int = 0
    """Seed of every random draw: weights, action sampling, minibatch order."""
    device: str = "auto"
    """Where the networks and the rollout live: ``auto`` (CUDA when available, else the CPU),
    ``cpu``, ``cuda`` or ``cuda:N``."""
    net: str = "mlp"
    """Feed-forward network composition (``mlp``, ``fusion``, ``cnn``) of both networks."""
    obs_keys: str | tuple[str, ...] = "auto"
    """The observation vector's layout for ``fusion`` (``kerb train`` sets it from the env)."""
    activation: str = "tanh"
    """Hidden activation."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the policy's and of the value function's encoders."""
    actions: str = "gaussian"
    """``gaussian`` (clipped to the box), ``squashed`` (tanh) or ``tiles`` (categorical)."""
    steer_tiles: tuple[float, ...] = (-0.5, -0.2, -0.07, 0.0, 0.07, 0.2, 0.5)
    """Steering values of the tiles (``actions=tiles``)."""
    pedal_tiles: tuple[float, ...] = (-1.0, 0.0, 0.5, 1.0)
    """Pedal values of the tiles, > 0 throttle, < 0 brake (``actions=tiles``)."""
    n_steps: int = 16
    """Vector steps per rollout (each of ``num_envs`` transitions)."""
    minibatches: int = 4
    """Minibatches per epoch over the rollout."""
    epochs: int = 4
    """Passes over each rollout."""
    lr: float = 3e-4
    """Adam learning rate (at the start of the decay)."""
    lr_end: float | None = None
    """Learning rate after ``lr_decay_steps`` (None: constant ``lr``)."""
    lr_decay_steps: int = 0
    """Env transitions over which the learning rate decays linearly to ``lr_end``."""
    gamma: float = 0.99
    """Discount per env step."""
    gae_lambda: float = 0.95
    """GAE's lambda."""
    clip: float = 0.2
    """Clip of the probability ratio."""
    clip_value: float | None = None
    """Clip of the value change per update, in (normalised) return units (None: no clip)."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    ent_coef: float = 0.0
    """Weight of the entropy bonus (at the start of its decay)."""
    ent_coef_end: float | None = None
    """Entropy weight after ``ent_decay_steps`` (None: constant ``ent_coef``)."""
    ent_decay_steps: int = 0
    """Env transitions over which the entropy weight decays linearly to ``ent_coef_end``."""
    max_grad_norm: float = 0.5
    """Max global gradient norm per Adam step."""
    target_kl: float | None = None
    """Stop a rollout's epochs once the approximate KL passes 1.5x this (None: never)."""
    norm_obs: bool = True
    """Normalise vector observations by running statistics (images are left as they are)."""
    obs_clip: float = 10.0
    """Clip of the normalised observations."""
    norm_adv: bool = True
    """Normalise advantages per minibatch."""
    norm_reward: bool = True
    """Scale rewards by the running std of the discounted return."""
    reward_clip: float = 10.0
    """Clip of the scaled rewards."""
    log_std_init: float = -0.5
    """Initial log std of the Gaussian policy, in half-range units."""
    initial_action: tuple[float, ...] = ()
    """Action (env units) the untrained policy's mean gives; empty: the centre of the box."""
    population: int = 1
    """K learners over K equal blocks of the cars; at each evaluation the best becomes the
    policy and the others copy it (:mod:`kerb.agents.ppo_population`). 1: one learner."""

    def __post_init__(self) -> None:
        common.check_device(self.device)
        if self.net not in FEEDFORWARD_NETS:
            raise ConfigError(
                f"--algo ppo takes a feed-forward net ({', '.join(FEEDFORWARD_NETS)}), got "
                f"net={self.net} (recurrent PPO is not there yet)"
            )
        if self.activation not in ACTIVATIONS:
            raise ConfigError(
                f"unknown activation {self.activation!r}; choose one of {', '.join(ACTIVATIONS)}"
            )
        if self.actions not in ACTION_MODES:
            raise ConfigError(
                f"actions must be one of {', '.join(ACTION_MODES)}, got {self.actions!r}"
            )
        for name in ("n_steps", "minibatches", "epochs", "population"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr", "clip", "max_grad_norm", "obs_clip", "reward_clip"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("lr_end", "clip_value", "target_kl"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ConfigError(f"{name} must be > 0 or None, got {value}")
        for name in ("vf_coef", "ent_coef", "lr_decay_steps", "ent_decay_steps"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.ent_coef_end is not None and self.ent_coef_end < 0:
            raise ConfigError(f"ent_coef_end must be >= 0 or None, got {self.ent_coef_end}")
        if not 0.0 <= self.gamma <= 1.0 or not 0.0 <= self.gae_lambda <= 1.0:
            raise ConfigError(
                f"need gamma and gae_lambda in [0, 1], got {self.gamma}, {self.gae_lambda}"
            )
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ConfigError(f"hidden needs at least one positive width, got {self.hidden}")
        if self.actions == "tiles":
            try:
                self.tiling  # noqa: B018
            except ValueError as err:
                raise ConfigError(f"steer_tiles / pedal_tiles: {err}") from None
        self.net_spec  # noqa: B018  (validates the network fields)

    @property
    def net_spec(self) -> NetSpec:
        """The composition of both networks' encoders."""
        return NetSpec(
            name=self.net, hidden=self.hidden, activation=self.activation, obs_keys=self.obs_keys
        )

    @property
    def tiling(self) -> ActionTiling | None:
        """The action tiling of ``actions=tiles`` (the loop wraps the env with it), else None."""
        if self.actions != "tiles":
            return None
        return ActionTiling(steer=self.steer_tiles, pedal=self.pedal_tiles)


def _linear(start: float, end: float | None, steps: int, t: int) -> float:
    if end is None or steps <= 0:
        return start if end is None or steps > 0 else end
    frac = min(t / steps, 1.0)
    return start + frac * (end - start)


class _Model(nn.Module):
    """The policy and the value function over normalised observations."""

    def __init__(
        self, spec: NetSpec, obs_shape: tuple[int, ...], outputs: int, cfg: PPOConfig
    ) -> None:
        super().__init__()
        self.normalizer = (
            ObservationNormalizer(obs_shape, cfg.obs_clip)
            if cfg.norm_obs and not is_image(obs_shape)
            else None
        )
        self.policy_encoder = build_encoder(spec, obs_shape)
        self.policy_head = nn.Linear(self.policy_encoder.out_dim, outputs)
        self.value_encoder = build_encoder(spec, obs_shape)
        self.value_head = nn.Linear(self.value_encoder.out_dim, 1)
        self.log_std = nn.Parameter(torch.full((outputs,), float(cfg.log_std_init)))
        with torch.no_grad():
            # Small policy outputs at the start (near-uniform tiles, the mean near the centre).
            self.policy_head.weight.mul_(0.01)
            self.policy_head.bias.zero_()

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        return self.normalizer(obs) if self.normalizer is not None else obs.float()

    def head(self, z: torch.Tensor) -> torch.Tensor:
        """Policy output of normalised observations: the Gaussian's mean or the tiles' logits."""
        return self.policy_head(self.policy_encoder(z))

    def value(self, z: torch.Tensor) -> torch.Tensor:
        return self.value_head(self.value_encoder(z)).squeeze(-1)


class DeterministicPolicy(nn.Module):
    """Observations -> the policy's deterministic action in env units (the Gaussian's mean,
    clipped or squashed into the box) or the tiles' logits; for evaluation and export."""

    def __init__(self, model: _Model, mode: str, center: np.ndarray, half: np.ndarray) -> None:
        super().__init__()
        # The policy's parts only (not the value function): what profile and export count.
        self.normalizer = model.normalizer
        self.encoder = model.policy_encoder
        self.head = model.policy_head
        self.mode = mode
        self.register_buffer("action_center", torch.as_tensor(center, dtype=torch.float32))
        self.register_buffer("action_half", torch.as_tensor(half, dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        z = self.normalizer(obs) if self.normalizer is not None else obs.float()
        out = self.head(self.encoder(z))
        if self.mode == "tiles":
            return out
        u = torch.tanh(out) if self.mode == "squashed" else out.clamp(-1.0, 1.0)
        return self.action_center + self.action_half * u


class PPOAgent:
    """PPO on B sub-environments (see the module docstring).

    Args:
        obs_space: one sub-environment's observation space (Box).
        action_space: one sub-environment's action space (bounded 1-d Box; with
            ``actions=tiles`` the config's tiling gives the choices).
        config: the hyper-parameters.
        num_envs: B, the number of sub-environments acting together.
    """

    discrete: ClassVar[bool] = False

    def __init__(
        self,
        obs_space: gym.Space,
        action_space: gym.Space,
        config: PPOConfig | None = None,
        num_envs: int = 1,
    ) -> None:
        cfg = config or PPOConfig()
        self.config = cfg
        if (cfg.actions == "tiles") != self.discrete:
            other = "PPOAgent" if self.discrete else "PPOTiledAgent"
            raise ConfigError(
                f"actions={cfg.actions} needs {other}: build the agent with "
                "kerb.agents.registry (--algo ppo picks it)"
            )
        if cfg.population != 1:
            raise ConfigError(
                f"population={cfg.population} needs PPOPopulation: build the agent with "
                "kerb.agents.ppo.ppo_agent (--algo ppo picks it)"
            )
        if not isinstance(obs_space, gym.spaces.Box):
            raise ConfigError(f"ppo needs a Box observation space, got {obs_space}")
        low, high = common.bounded_box(action_space, cfg.algo)
        self.device = dev = common.resolve_device(cfg.device)
        """Where the networks and the rollout live (the config's ``device`` resolved)."""
        self.num_envs = b = int(num_envs)
        self.obs_shape = tuple(obs_space.shape)
        self.center, self.half = (high + low) / 2.0, (high - low) / 2.0
        self.low_t, self.high_t = torch.from_numpy(low).to(dev), torch.from_numpy(high).to(dev)
        self.center_t = torch.from_numpy(self.center).to(dev)
        self.half_t = torch.from_numpy(self.half).to(dev)
        self.tiles = cfg.tiling.table if cfg.tiling is not None else None
        outputs = len(self.tiles) if self.tiles is not None else int(action_space.shape[0])
        self.rng, self.torch_rng = rng.make_generators(cfg.seed)
        with common.seeded_init(cfg.seed):
            self.model = _Model(cfg.net_spec, self.obs_shape, outputs, cfg)
        if cfg.initial_action:
            self._set_initial_action(np.asarray(cfg.initial_action, dtype=np.float32), low, high)
        self.model.to(dev)
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        if self.discrete:
            self.params = [p for p in self.params if p is not self.model.log_std]
        self.optimizer = torch.optim.Adam(self.params, lr=cfg.lr, eps=1e-5)
        self.reward_stats = RunningMeanStd(())
        """Running statistics of the discounted return (on the host, with the rewards)."""
        self.discounted = torch.zeros(b, dtype=torch.float64)
        """Running discounted return per sub-environment (for ``norm_reward``; on the host)."""
        self.env_steps = 0
        self.updates = 0
        z_shape = (cfg.n_steps, b)
        # Normalised observations are stored as float32; without a normaliser (images) the
        # observations are stored as the env gives them (uint8 pixels: 4x less memory).
        self.store_raw = self.model.normalizer is None
        obs_dtype = (
            torch.from_numpy(np.zeros(0, dtype=obs_space.dtype)).dtype
            if self.store_raw
            else torch.float32
        )
        self.rollout = {
            "obs": torch.zeros((*z_shape, *self.obs_shape), dtype=obs_dtype, device=dev),
            "u": torch.zeros(z_shape if self.discrete else (*z_shape, outputs), device=dev),
            "logp": torch.zeros(z_shape, device=dev),
            "values": torch.zeros(z_shape, device=dev),
            "rewards": torch.zeros(z_shape, device=dev),
            "terminated": torch.zeros(z_shape, dtype=torch.bool, device=dev),
            "truncated": torch.zeros(z_shape, dtype=torch.bool, device=dev),
            "bootstrap": torch.zeros(z_shape, device=dev),
        }
        self.last_values = torch.zeros(b, device=dev)
        self._fast: Callable[[np.ndarray], np.ndarray] | None = None
        """The numpy policy of :meth:`_fast_policy` (None: build it at the next use)."""
        self.t = 0
        """Steps of the current rollout collected so far (``n_steps``: ready to learn)."""

    @property
    def algo(self) -> str:
        return self.config.algo

    def _set_initial_action(self, action: np.ndarray, low: np.ndarray, high: np.ndarray) -> None:
        if self.discrete:
            raise ConfigError("initial_action applies to actions=gaussian or squashed")
        if action.shape != self.center.shape:
            raise ConfigError(
                f"initial_action has {action.size} values, the action box {self.center.size}"
            )
        if np.any(action < low) or np.any(action > high):
            raise ConfigError(f"initial_action {action} lies outside the box {low}..{high}")
        u = np.clip((action - self.center) / np.where(self.half > 0, self.half, 1.0), -0.95, 0.95)
        if self.config.actions == "squashed":
            u = np.arctanh(u)
        with torch.no_grad():
            self.model.policy_head.bias.copy_(torch.from_numpy(u.astype(np.float32)))

    # --- acting ---------------------------------------------------------------------------

    def start_episodes(self, starts: np.ndarray) -> None:
        """Feed-forward: nothing is kept between steps."""

    def _to_env(self, out: torch.Tensor) -> torch.Tensor:
        """Env actions of policy outputs u (B, A) or tile indices (B,)."""
        if self.discrete:
            return out
        u = torch.tanh(out) if self.config.actions == "squashed" else out.clamp(-1.0, 1.0)
        return self.center_t + self.half_t * u

    def _log_prob(self, head: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(log-probability, entropy) of outputs ``u`` under the policy with output ``head``."""
        if self.discrete:
            logits = torch.log_softmax(head, dim=-1)
            logp = logits.gather(-1, u.long().unsqueeze(-1)).squeeze(-1)
            entropy = -(logits.exp() * logits).sum(-1)
            return logp, entropy
        log_std = self.model.log_std.expand_as(head)
        if self.config.actions == "squashed":
            logp = squashed_log_prob(u, head, log_std)
        else:
            logp = gaussian_log_prob(u, head, log_std)
        return logp, gaussian_entropy(log_std)

    @torch.no_grad()
    def act(self, obs: np.ndarray, *, explore: bool) -> np.ndarray:
        """Actions (B, A) in env units or tile indices (B,); with ``explore`` they are sampled
        and recorded for the rollout (and the observation statistics updated)."""
        if not explore and len(obs) <= FAST_BATCH:
            fast = self._fast_policy()
            if fast is not None:
                return fast(np.asarray(obs))
        x = torch.as_tensor(obs, device=self.device)
        model = self.model
        self._fast = None  # the statistics (and soon the weights) change
        if not explore:
            head = model.head(model.normalize(x))
            out = head.argmax(-1) if self.discrete else head
            return self._to_env(out).cpu().numpy()
        if model.normalizer is not None:
            model.normalizer.stats.update(x)
        z = model.normalize(x)
        head = model.head(z)
        # Drawn on the CPU from the agent's generator (the same draws on every device).
        if self.discrete:
            probs = torch.softmax(head, -1).cpu()
            u = torch.multinomial(probs, 1, generator=self.torch_rng).squeeze(-1).to(self.device)
        else:
            noise = torch.randn(head.shape, generator=self.torch_rng).to(self.device)
            u = head + model.log_std.exp() * noise
        logp, _ = self._log_prob(head, u)
        r, t = self.rollout, self.t
        r["obs"][t] = x if self.store_raw else z
        r["u"][t] = u.float()
        r["logp"][t] = logp
        r["values"][t] = model.value(z)
        return self._to_env(u).cpu().numpy()

    def _fast_policy(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """The deterministic policy in numpy for small batches (evaluation drives one car),
        built from the current weights and statistics; None where the net is not a plain MLP
        (then torch acts)."""
        if self._fast is not None:
            return self._fast
        model = self.model
        encoder, head = numpy_forward(model.policy_encoder), numpy_forward(model.policy_head)
        if encoder is None or head is None or is_image(self.obs_shape):
            return None
        norm = model.normalizer
        if norm is not None:
            mean = norm.stats.mean.cpu().numpy().astype(np.float32)
            std = np.sqrt(norm.stats.var.cpu().numpy().astype(np.float32) + np.float32(norm.eps))
            clip = np.float32(norm.clip)
        mode, center, half = self.config.actions, self.center, self.half

        def act(obs: np.ndarray) -> np.ndarray:
            z = obs.astype(np.float32, copy=False)
            if norm is not None:
                z = np.clip((z - mean) / std, -clip, clip)
            out = head(encoder(z))
            if mode == "tiles":
                return out.argmax(-1)
            u = np.tanh(out) if mode == "squashed" else np.clip(out, -1.0, 1.0)
            return (center + half * u).astype(np.float32)

        self._fast = act
        return act

    # --- observing ------------------------------------------------------------------------

    @torch.no_grad()
    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        """Record the rewards and ends of the step :meth:`act` recorded; the value of the true
        final observation of truncated episodes; after ``n_steps`` steps the value of the
        next observations (the rollout is then ready for :meth:`update`)."""
        cfg = self.config
        r_t = torch.as_tensor(rewards, dtype=torch.float64)
        term = torch.as_tensor(terminated, dtype=torch.bool)
        trunc = torch.as_tensor(truncated, dtype=torch.bool)
        if cfg.norm_reward:
            self.discounted.mul_(cfg.gamma).add_(r_t)
            self.reward_stats.update(self.discounted)
            scale = torch.sqrt(self.reward_stats.var + 1e-8)
            r_t = (r_t / scale).clamp(-cfg.reward_clip, cfg.reward_clip)
            self.discounted[term | trunc] = 0.0
        r, t, dev = self.rollout, self.t, self.device
        r["rewards"][t] = r_t.float().to(dev)
        r["terminated"][t] = term.to(dev)
        r["truncated"][t] = trunc.to(dev)
        r["bootstrap"][t] = 0.0
        if bool(trunc.any()):
            idx = trunc.nonzero().squeeze(-1)
            nxt = torch.as_tensor(next_obs)[idx].to(dev)
            r["bootstrap"][t, idx.to(dev)] = self.model.value(self.model.normalize(nxt))
        self.t += 1
        self.env_steps += self.num_envs
        if self.t == cfg.n_steps:
            x = torch.as_tensor(next_obs, device=dev)
            self.last_values = self.model.value(self.model.normalize(x))

    # --- learning -------------------------------------------------------------------------

    def _schedules(self) -> tuple[float, float]:
        cfg = self.config
        lr = _linear(cfg.lr, cfg.lr_end, cfg.lr_decay_steps, self.env_steps)
        ent = _linear(cfg.ent_coef, cfg.ent_coef_end, cfg.ent_decay_steps, self.env_steps)
        return lr, ent

    def update(self) -> dict[str, float]:
        """PPO's epochs over a complete rollout (empty before the rollout is complete)."""
        cfg = self.config
        if self.t < cfg.n_steps:
            return {}
        self._fast = None
        r = self.rollout
        advantages, returns = gae(
            r["rewards"], r["values"], r["terminated"], r["truncated"], r["bootstrap"],
            self.last_values, cfg.gamma, cfg.gae_lambda,
        )  # fmt: skip
        n = cfg.n_steps * self.num_envs
        obs = r["obs"].reshape(n, *self.obs_shape)
        u = r["u"].reshape(n, *r["u"].shape[2:])
        old_logp, old_values = r["logp"].reshape(n), r["values"].reshape(n)
        adv, ret = advantages.reshape(n), returns.reshape(n)
        take = torch.index_select  # rows of a minibatch (several times faster than x[idx])
        lr, ent_coef = self._schedules()
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        size = max(n // cfg.minibatches, 1)
        sums = {"policy": 0.0, "value": 0.0, "entropy": 0.0, "kl": 0.0, "clip": 0.0}
        steps = 0
        stop = False
        for _ in range(cfg.epochs):
            order = torch.randperm(n, generator=self.torch_rng).to(self.device)
            for start in range(0, n - size + 1, size):
                idx = order[start : start + size]
                z = take(obs, 0, idx)
                if self.store_raw:
                    z = self.model.normalize(z)
                head = self.model.head(z)
                logp, entropy = self._log_prob(head, take(u, 0, idx))
                a = take(adv, 0, idx)
                if cfg.norm_adv and a.numel() > 1:
                    a = (a - a.mean()) / (a.std() + 1e-8)
                pg, clip_frac, kl = clipped_policy_loss(logp, take(old_logp, 0, idx), a, cfg.clip)
                vl = value_loss(
                    self.model.value(z), take(old_values, 0, idx), take(ret, 0, idx),
                    cfg.clip_value,
                )  # fmt: skip
                ent = entropy.mean()
                loss = pg + cfg.vf_coef * vl - ent_coef * ent
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(self.params, cfg.max_grad_norm)
                self.optimizer.step()
                steps += 1
                for key, value in (("policy", pg), ("value", vl), ("entropy", ent),
                                   ("kl", kl), ("clip", clip_frac)):  # fmt: skip
                    sums[key] += float(value.detach())
                if cfg.target_kl is not None and float(kl) > 1.5 * cfg.target_kl:
                    stop = True
                    break
            if stop:
                break
        self.updates += steps
        self.t = 0
        var = float(ret.var())
        explained = 1.0 - float((ret - old_values).var()) / var if var > 0 else math.nan
        out = {
            "losses/policy": sums["policy"] / steps,
            "losses/value": sums["value"] / steps,
            "losses/entropy": sums["entropy"] / steps,
            "charts/approx_kl": sums["kl"] / steps,
            "charts/clip_fraction": sums["clip"] / steps,
            "charts/explained_variance": explained,
            "charts/lr": lr,
            "charts/ent_coef": ent_coef,
            "charts/updates": float(self.updates),
        }
        if not self.discrete:
            out["charts/action_std"] = float(self.model.log_std.detach().exp().mean())
        return out

    # --- evaluation, export ---------------------------------------------------------------

    def policy(self) -> nn.Module:
        """The deterministic policy: observations -> env actions (tiles: logits), on the agent's
        device."""
        policy = DeterministicPolicy(self.model, self.config.actions, self.center, self.half)
        return policy.to(self.device)

    # --- state ----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Networks, observation and reward statistics, optimiser, counters, generators (CPU
        tensors)."""
        state = common.module_state(self.model, "model")
        state.update(common.module_state(self.reward_stats, "reward_stats"))
        state.update(common.optimizer_state(self.optimizer, "optimizer"))
        state["discounted"] = self.discounted.clone()
        state["counters"] = torch.tensor([self.env_steps, self.updates], dtype=torch.int64)
        state["rng"] = rng.generator_state_tensor(self.rng)
        state["torch_rng"] = self.torch_rng.get_state()
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict`; ValueError naming a missing or misshapen entry."""
        model = common.check_module_state(self.model, state, "model")
        stats = common.check_module_state(self.reward_stats, state, "reward_stats")
        common.check_entry_shape(state, "discounted", (self.num_envs,))
        common.check_entry_shape(state, "counters", (2,))
        common.check_entry_shape(state, "rng", (6,))
        common.require_keys(state, ["torch_rng"])
        common.load_optimizer_state(self.optimizer, state, "optimizer")
        self.model.load_state_dict(model)
        self._fast = None
        self.reward_stats.load_state_dict(stats)
        self.discounted = state["discounted"].to(torch.float64).clone()
        self.env_steps, self.updates = (int(v) for v in state["counters"])
        rng.set_generator_state_tensor(self.rng, state["rng"])
        self.torch_rng.set_state(state["torch_rng"].to(torch.uint8).clone())

    def buffer_state(self) -> dict[str, np.ndarray]:
        """The rollout collected so far (its first ``t`` steps) and the last values."""
        out = {k: v[: self.t].cpu().numpy().copy() for k, v in self.rollout.items()}
        out["t"] = np.asarray(self.t, dtype=np.int64)
        out["last_values"] = self.last_values.cpu().numpy().copy()
        return out

    def load_buffer_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore :meth:`buffer_state`."""
        missing = [k for k in (*self.rollout, "t", "last_values") if k not in state]
        if missing:
            raise ValueError(f"the rollout state lacks {', '.join(missing)}")
        t = int(state["t"])
        if not 0 <= t <= self.config.n_steps:
            raise ValueError(f"the rollout state has t={t}, the rollout {self.config.n_steps}")
        for key, value in self.rollout.items():
            saved = torch.from_numpy(np.asarray(state[key]))
            if tuple(saved.shape) != (t, *value.shape[1:]):
                raise ValueError(
                    f"rollout {key!r} has shape {tuple(saved.shape)}, need {(t, *value.shape[1:])}"
                )
            value[:t] = saved.to(device=value.device, dtype=value.dtype)
        self.t = t
        last = torch.from_numpy(np.asarray(state["last_values"], np.float32))
        self.last_values = last.to(self.device, copy=True)

    def __repr__(self) -> str:
        n_params = sum(p.numel() for p in self.params)
        return (
            f"{type(self).__name__}(net={self.config.net}, params={n_params}, config={self.config})"
        )


class PPOTiledAgent(PPOAgent):
    """PPO with a categorical policy over the tiled actions (``actions=tiles``)."""

    discrete: ClassVar[bool] = True


def ppo_agent(
    obs_space: gym.Space, action_space: gym.Space, config: PPOConfig, num_envs: int = 1
) -> Any:
    """The PPO agent of ``config``: a population of learners for ``population`` >= 2
    (:class:`kerb.agents.ppo_population.PPOPopulation`), else :class:`PPOTiledAgent` for tiles
    and :class:`PPOAgent` otherwise."""
    if config.population >= 2:
        from kerb.agents.ppo_population import PPOPopulation  # it builds on this module

        return PPOPopulation(obs_space, action_space, config, num_envs)
    cls = PPOTiledAgent if config.actions == "tiles" else PPOAgent
    return cls(obs_space, action_space, config, num_envs)
