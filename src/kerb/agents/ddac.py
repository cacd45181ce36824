"""DDAC: the paper's Deep Deterministic Actor Critic for continuous actions (steer, accel,
brake), with TD3's refinements as config switches.

The critic Q(s, a, w) is learnt by TD regression as in DQN; the actor pi(s, u) follows the
deterministic policy gradient ``dJ/du = dQ/da|_{a = pi(s, u)} dpi(s, u)/du`` (autograd through
``-Q(s, pi(s))``, :func:`losses.actor_loss`). Targets are Polyak-averaged copies. The TD3
switches: ``twin_critics`` (clipped double Q: the target takes the smaller of two critics),
``target_smoothing`` (clipped Gaussian noise on the target action) and ``policy_delay`` (actor
and target updates every k-th critic step); all off and ``policy_delay=1`` is DDPG, the paper's
DDAC. Exploration adds Gaussian or Ornstein-Uhlenbeck noise to the actor's action (its scale
decays linearly over env transitions) and clips to the action box.

Noise scales (``noise_sigma``, ``target_noise``, ``target_noise_clip``) are fractions of each
action dimension's half-range ``(high - low) / 2``: 0.1 is 0.1 of steering and 0.05 of a pedal.

A recurrent ``net`` (``lstm``, ``gru``, ``soft_attention``, ``glimpse``) is the recurrent DDAC,
the same algorithm from sequence replay (:mod:`kerb.agents.recurrent_ddac`;
:func:`kerb.agents.recurrent_ddac.ddac_agent` picks the agent of a config's net).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch

from kerb.agents import common
from kerb.agents.losses import actor_loss, critic_loss
from kerb.agents.off_policy import OffPolicyAgent, OffPolicyConfig
from kerb.errors import ConfigError
from kerb.nets.compose import NetSpec, build_actor, build_critic


@dataclass(frozen=True)
class DDACConfig(OffPolicyConfig):
    """Hyper-parameters of :class:`DDACAgent` (``kerb train --algo ddac key=value``); the
    shared fields are :class:`~kerb.agents.off_policy.OffPolicyConfig`'s (its
    ``gradient_steps`` are critic steps)."""

    algo: ClassVar[str] = "ddac"

    actor_hidden: tuple[int, ...] = (128, 128)
    """Hidden widths of the actor's encoder."""
    critic_hidden: tuple[int, ...] = (128, 128)
    """Hidden widths of each critic's MLP over [observation, action] (with another ``net``:
    of its encoder and of its head over [features, action])."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic(s)."""
    noise: str = "gaussian"
    """Exploration noise: ``"gaussian"`` (independent per step) or ``"ou"`` (Ornstein-Uhlenbeck,
    reset per sub-environment at episode end)."""
    noise_sigma: float = 0.2
    """Initial exploration noise scale, fraction of the action half-range."""
    noise_sigma_end: float = 0.05
    """Exploration noise scale after the decay, fraction of the action half-range."""
    noise_decay_steps: int = 500_000
    """Env transitions over which the noise scale decays linearly (0: constant ``noise_sigma``)."""
    noise_theta: float = 0.15
    """OU mean-reversion rate per ``noise_dt``."""
    noise_dt: float = 1.0
    """OU time step in the units of ``noise_theta`` (1: one env step)."""
    twin_critics: bool = True
    """TD3: two critics, the target uses the smaller estimate."""
    target_smoothing: bool = True
    """TD3: clipped Gaussian noise on the target policy's action."""
    target_noise: float = 0.2
    """Std of the target smoothing noise, fraction of the action half-range."""
    target_noise_clip: float = 0.5
    """Clip of the target smoothing noise, fraction of the action half-range."""
    policy_delay: int = 2
    """Critic steps per actor and target update (1: DDPG/DDAC, 2: TD3)."""
    actor_warmup: int = 0
    """Critic steps before the first actor step. A pre-trained actor (a warm start) then keeps
    its behaviour while a fresh critic learns the reward under it, instead of following the
    gradient of an untrained critic; the targets are still updated every ``policy_delay``."""
    initial_action: tuple[float, ...] = ()
    """Action (env units) the untrained actor outputs, one value per action dimension; empty:
    the centre of the box. Lane keeping starts there at half throttle and half brake, which
    holds the car still; the actor learnt to release the brake within ~15 s of training, and
    ``0,0.5,0`` (half throttle, no brake) skips that."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("actor_lr", "critic_lr"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.policy_delay < 1:
            raise ConfigError(f"policy_delay must be >= 1, got {self.policy_delay}")
        if self.noise not in ("gaussian", "ou"):
            raise ConfigError(f"noise must be 'gaussian' or 'ou', got {self.noise!r}")
        for name in ("noise_sigma", "noise_sigma_end", "target_noise", "target_noise_clip"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.noise_theta < 0 or self.noise_dt <= 0:
            raise ConfigError(
                f"need noise_theta >= 0 and noise_dt > 0, got {self.noise_theta}, {self.noise_dt}"
            )
        if self.noise_decay_steps < 0 or self.actor_warmup < 0:
            raise ConfigError("noise_decay_steps and actor_warmup must be >= 0")
        for name in ("actor_hidden", "critic_hidden"):
            widths = getattr(self, name)
            if not widths or any(h < 1 for h in widths):
                raise ConfigError(f"{name} needs at least one positive width, got {widths}")
        self.actor_spec  # noqa: B018  (validates the network fields)

    @property
    def actor_spec(self) -> NetSpec:
        """The actor's network: encoder widths ``actor_hidden``."""
        return self.net_spec_of(self.actor_hidden)

    @property
    def critic_spec(self) -> NetSpec:
        """Each critic's network: encoder and head widths ``critic_hidden``."""
        return self.net_spec_of(self.critic_hidden)


class DDACAgent(OffPolicyAgent):
    """Deterministic actor-critic on B sub-environments (see the module docstring).

    Args:
        obs_space: one sub-environment's observation space (Box).
        action_space: one sub-environment's action space (bounded 1-d Box).
        config: the hyper-parameters (a feed-forward ``net``).
        num_envs: B, the number of sub-environments acting together.
    """

    discrete: ClassVar[bool] = False

    def __init__(
        self,
        obs_space: gym.Space,
        action_space: gym.Space,
        config: DDACConfig | None = None,
        num_envs: int = 1,
    ) -> None:
        super().__init__(obs_space, config or DDACConfig(), num_envs)
        cfg: DDACConfig = self.config
        low, high = common.bounded_box(action_space, self.algo)
        self.action_dim = a_dim = int(action_space.shape[0])
        if cfg.initial_action and len(cfg.initial_action) != a_dim:
            raise ConfigError(
                f"initial_action has {len(cfg.initial_action)} values, the action box {a_dim}"
            )
        self.low, self.high = low, high
        self.half_range = (high - low) / 2.0
        dev = self.device
        self.low_t, self.high_t = torch.from_numpy(low).to(dev), torch.from_numpy(high).to(dev)
        self._half_range_t = torch.from_numpy(self.half_range).to(dev)
        n_critics = 2 if cfg.twin_critics else 1
        with common.seeded_init(cfg.seed):
            self.actor = build_actor(cfg.actor_spec, self.obs_shape, low, high)
            self.critics = [
                build_critic(cfg.critic_spec, self.obs_shape, a_dim) for _ in range(n_critics)
            ]
        if cfg.initial_action:
            self._set_initial_action(np.asarray(cfg.initial_action, dtype=np.float32))
        for net in (self.actor, *self.critics):
            net.to(dev)
        self.target_actor = common.frozen_copy(self.actor)
        self.target_critics = [common.frozen_copy(c) for c in self.critics]
        self.critic_params = [p for c in self.critics for p in c.parameters()]
        self._actor_params = list(self.actor.parameters())
        self._actor_critic_params = list(self.critics[0].parameters())
        self._target_params = [
            p for m in (self.target_actor, *self.target_critics) for p in m.parameters()
        ]
        self._online_params = [p for m in (self.actor, *self.critics) for p in m.parameters()]
        self.actor_optimizer = torch.optim.Adam(self._actor_params, lr=cfg.actor_lr, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic_params, lr=cfg.critic_lr, fused=True)
        self._init_replay((a_dim,), np.float32, acting_net=self.actor)
        self.sigma_schedule = common.LinearSchedule(
            cfg.noise_sigma, cfg.noise_sigma_end, cfg.noise_decay_steps
        )
        shape = (self.num_envs, a_dim)
        if cfg.noise == "ou":
            self.noise: common.GaussianNoise | common.OrnsteinUhlenbeckNoise = (
                common.OrnsteinUhlenbeckNoise(
                    cfg.noise_theta, cfg.noise_sigma, cfg.noise_dt, shape, self.rng
                )
            )
        else:
            self.noise = common.GaussianNoise(cfg.noise_sigma, shape, self.rng)

    def _set_initial_action(self, action: np.ndarray) -> None:
        """Point the actor's output bias at ``action`` (A,) in env units (its small last-layer
        weights keep the untrained output close to it for every observation)."""
        if np.any(action < self.low) or np.any(action > self.high):
            raise ConfigError(
                f"initial_action {action} lies outside the box {self.low}..{self.high}"
            )
        u = np.clip((action - (self.high + self.low) / 2.0) / self.half_range, -0.95, 0.95)
        last = self.actor.head.net[-1]
        with torch.no_grad():
            last.bias.copy_(torch.from_numpy(np.arctanh(u).astype(np.float32)))

    # --- acting ---------------------------------------------------------------------------

    @property
    def noise_sigma(self) -> float:
        """The current exploration noise scale (fraction of the action half-range)."""
        return self.sigma_schedule(self.env_steps)

    def _actions(self, obs: np.ndarray, explore: bool) -> np.ndarray:
        """The actor's actions (B, A) of observations (B, ...)."""
        with torch.no_grad():
            return self.actor(torch.as_tensor(obs, device=self.device)).cpu().numpy()

    def act(self, obs: np.ndarray, *, explore: bool) -> np.ndarray:
        """Actions (B, A) float32 in the box: the actor's, plus clipped noise when ``explore``
        (which needs B = num_envs)."""
        if explore and obs.shape[0] != self.num_envs:
            raise ValueError(
                f"exploring needs one observation per sub-environment ({self.num_envs}), "
                f"got {obs.shape[0]}"
            )
        action = self._actions(obs, explore)
        if not explore:
            return action
        self.noise.sigma = np.float64(self.noise_sigma) * self.half_range
        noisy = action + self.noise.sample()
        return np.clip(noisy, self.low, self.high).astype(np.float32)

    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        """Store the B transitions, restart the noise of ended episodes, count due rounds."""
        super().observe(obs, actions, rewards, next_obs, terminated, truncated)
        done = np.logical_or(terminated, truncated)
        if done.any():
            self.noise.reset(done)

    def policy(self) -> torch.nn.Module:
        """The actor: observations (B, ...) float32 -> actions (B, A) inside the box."""
        return self.actor

    # --- learning -------------------------------------------------------------------------

    def _smoothing_noise(self, n: int) -> torch.Tensor | None:
        """TD3's clipped target noise (N, A) in action units on the agent's device, drawn on the
        CPU from the agent's torch generator (None when ``target_smoothing`` is off)."""
        cfg = self.config
        if not cfg.target_smoothing:
            return None
        eps = torch.randn((n, self.action_dim), generator=self.torch_rng).to(self.device)
        eps = (eps * cfg.target_noise).clamp(-cfg.target_noise_clip, cfg.target_noise_clip)
        return eps * self._half_range_t

    def critic_loss(
        self, b: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The summed TD losses of the critics on a batch (:func:`losses.critic_loss`)."""
        cfg = self.config
        noise = self._smoothing_noise(cfg.batch_size)
        return critic_loss(
            self.critics, self.target_critics, self.target_actor, b, cfg.gamma, self.low_t,
            self.high_t, noise,
        )  # fmt: skip

    def actor_loss(
        self, b: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``-mean Q_1(s, pi(s))`` over a batch (:func:`losses.actor_loss`)."""
        return actor_loss(self.actor, self.critics[0], b["obs"])

    def _gradient_step(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A critic step; every ``policy_delay``-th an actor step (after ``actor_warmup``
        critic steps) and the target updates."""
        cfg = self.config
        loss, metrics = self.critic_loss(batch)
        self.critic_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(self.critic_params, cfg.grad_clip)
        self.critic_optimizer.step()
        if self.updates % cfg.policy_delay == 0:
            if self.updates > cfg.actor_warmup:
                metrics.update(
                    common.actor_step(
                        functools.partial(self.actor_loss, batch),
                        self.actor_optimizer,
                        self._actor_critic_params,
                        self._actor_params,
                        cfg.grad_clip,
                    )
                )
            # Target buffers (the actor's action bounds) never change: parameters only.
            common.polyak_update_tensors(self._target_params, self._online_params, cfg.tau)
        return metrics

    def _charts(self) -> dict[str, float]:
        return {"charts/noise_sigma": self.noise_sigma}

    # --- state ----------------------------------------------------------------------------

    def _modules(self) -> dict[str, torch.nn.Module]:
        mods: dict[str, torch.nn.Module] = {
            "actor": self.actor,
            "target_actor": self.target_actor,
        }
        for i, (c, t) in enumerate(zip(self.critics, self.target_critics, strict=True)):
            mods[f"critic{i}"] = c
            mods[f"target_critic{i}"] = t
        return mods

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor_optimizer": self.actor_optimizer, "critic_optimizer": self.critic_optimizer}

    def _extra_state(self) -> dict[str, torch.Tensor]:
        return {**super()._extra_state(), "noise": torch.from_numpy(self.noise.state())}

    def _load_extra_state(self, state: dict[str, torch.Tensor]) -> None:
        super()._load_extra_state(state)
        self.noise.load_state(state["noise"].double().numpy())
