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
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch

from kerb import rng
from kerb.agents import common
from kerb.agents.losses import actor_loss, critic_loss
from kerb.buffers.replay import ReplayBuffer
from kerb.buffers.sequence import MODES
from kerb.nets.compose import NetSpec, build_encoder
from kerb.nets.mlp import (
    ACTIVATIONS,
    Actor,
    ActorHead,
    Critic,
    CriticHead,
    mlp_actor,
    mlp_critic,
)


@dataclass(frozen=True)
class DDACConfig:
    """Hyper-parameters of :class:`DDACAgent` (``kerb train --algo ddac key=value``)."""

    seed: int = 0
    """Seed of every random draw: weights, exploration noise, smoothing noise, replay."""
    net: str = "mlp"
    """Network composition (``kerb.nets.compose``): feed-forward ``mlp``, ``fusion``, ``cnn``;
    recurrent ``lstm``, ``gru``, ``soft_attention`` (the recurrent DDAC, sequence replay)."""
    obs_keys: str = "auto"
    """SCR sensors of the observation vector for ``fusion`` and attention (``auto``: the preset
    of the observation's size)."""
    rnn_hidden: int = 128
    """Width of the recurrent state h (recurrent nets)."""
    seq_len: int = 16
    """Learning steps per replayed window (recurrent nets)."""
    burn_in: int = 0
    """Steps before them that only warm the recurrent state up (recurrent nets)."""
    seq_mode: str = "zero"
    """Windows start from the zero state (``zero``) or the actor's stored state (``stored``)."""
    actor_hidden: tuple[int, ...] = (128, 128)
    """Hidden widths of the actor's MLP encoder."""
    critic_hidden: tuple[int, ...] = (128, 128)
    """Hidden widths of each critic's MLP over [observation, action]."""
    activation: str = "relu"
    """Hidden activation (see ``kerb.nets.ACTIVATIONS``)."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic(s)."""
    gamma: float = 0.99
    """Discount per env step (50 Hz: a horizon of about 2 s)."""
    tau: float = 0.005
    """Polyak weight of the online nets in each target update."""
    batch_size: int = 256
    """Transitions per gradient step."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions."""
    learning_starts: int = 5_000
    """Env transitions collected (with the initial actor plus noise) before the first update."""
    train_every: int = 4
    """Env transitions (over all sub-environments) per update round."""
    gradient_steps: int = 1
    """Critic gradient steps per update round."""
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
    grad_clip: float | None = None
    """Max global gradient norm of each network (None: no clipping)."""

    def __post_init__(self) -> None:
        for name in ("actor_lr", "critic_lr", "batch_size", "buffer_size", "train_every"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.gradient_steps < 1 or self.policy_delay < 1:
            raise ValueError("gradient_steps and policy_delay must be >= 1")
        if not 0.0 <= self.gamma <= 1.0 or not 0.0 < self.tau <= 1.0:
            raise ValueError(
                f"need gamma in [0, 1] and tau in (0, 1], got {self.gamma}, {self.tau}"
            )
        if self.noise not in ("gaussian", "ou"):
            raise ValueError(f"noise must be 'gaussian' or 'ou', got {self.noise!r}")
        for name in ("noise_sigma", "noise_sigma_end", "target_noise", "target_noise_clip"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.noise_theta < 0 or self.noise_dt <= 0:
            raise ValueError("need noise_theta >= 0 and noise_dt > 0")
        if self.learning_starts < 0 or self.noise_decay_steps < 0 or self.actor_warmup < 0:
            raise ValueError("learning_starts, noise_decay_steps and actor_warmup must be >= 0")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {self.activation!r}")
        for name in ("actor_hidden", "critic_hidden"):
            widths = getattr(self, name)
            if not widths or any(h < 1 for h in widths):
                raise ValueError(f"{name} needs at least one positive width, got {widths}")
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise ValueError(f"grad_clip must be > 0 or None, got {self.grad_clip}")
        if self.net == "glimpse":
            raise ValueError(
                "net=glimpse trains its location network with REINFORCE inside Q-learning: "
                "use --algo darqn net=glimpse"
            )
        if self.seq_mode not in MODES:
            raise ValueError(f"seq_mode must be one of {', '.join(MODES)}, got {self.seq_mode!r}")
        if self.seq_len < 1 or self.burn_in < 0:
            raise ValueError(
                f"need seq_len >= 1 and burn_in >= 0, got {self.seq_len}, {self.burn_in}"
            )
        self.actor_spec  # noqa: B018  (validates the network fields)

    def _spec(self, hidden: tuple[int, ...]) -> NetSpec:
        return NetSpec(
            name=self.net,
            hidden=hidden,
            activation=self.activation,
            obs_keys=self.obs_keys,
            rnn_hidden=self.rnn_hidden,
        )

    @property
    def actor_spec(self) -> NetSpec:
        """The actor's network: encoder widths ``actor_hidden``."""
        return self._spec(self.actor_hidden)

    @property
    def critic_spec(self) -> NetSpec:
        """Each critic's encoder (its last ``critic_hidden`` width is the feature width)."""
        return self._spec(self.critic_hidden)


def _actor(cfg: DDACConfig, obs_shape: tuple[int, ...], low: np.ndarray, high: np.ndarray) -> Actor:
    """The actor of ``cfg.net``: the MLP of TD3, or a fusion/CNN encoder and a tanh head."""
    if cfg.net == "mlp":
        return mlp_actor(obs_shape, low, high, cfg.actor_hidden, cfg.activation)
    encoder = build_encoder(cfg.actor_spec, obs_shape)
    return Actor(encoder, ActorHead(encoder.out_dim, len(low)), low, high)


def _critic(cfg: DDACConfig, obs_shape: tuple[int, ...], action_dim: int) -> Critic:
    """A critic of ``cfg.net``: [observation, action] into an MLP (TD3's layout), or the
    fusion/CNN features of the observation concatenated with the action."""
    if cfg.net == "mlp":
        return mlp_critic(obs_shape, action_dim, cfg.critic_hidden, cfg.activation)
    encoder = build_encoder(cfg.critic_spec, obs_shape)
    head = CriticHead(encoder.out_dim, action_dim, cfg.critic_hidden, cfg.activation)
    return Critic(encoder, head)


class DDACAgent:
    """Deterministic actor-critic on B sub-environments (see the module docstring).

    Args:
        obs_space: one sub-environment's observation space (Box).
        action_space: one sub-environment's action space (bounded Box).
        config: the hyper-parameters.
        num_envs: B, the number of sub-environments acting together.
    """

    algo: ClassVar[str] = "ddac"
    discrete: ClassVar[bool] = False

    def __init__(
        self,
        obs_space: gym.Space,
        action_space: gym.Space,
        config: DDACConfig | None = None,
        num_envs: int = 1,
    ) -> None:
        self.config = cfg = config or DDACConfig()
        if not isinstance(obs_space, gym.spaces.Box):
            raise ValueError(f"DDAC needs a Box observation space, got {obs_space}")
        if not isinstance(action_space, gym.spaces.Box) or len(action_space.shape) != 1:
            raise ValueError(f"DDAC needs a 1-d Box action space, got {action_space}")
        low = np.asarray(action_space.low, dtype=np.float32)
        high = np.asarray(action_space.high, dtype=np.float32)
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise ValueError(f"DDAC needs a bounded action box, got {action_space}")
        self.num_envs = int(num_envs)
        self.obs_shape = tuple(obs_space.shape)
        self.action_dim = a_dim = int(action_space.shape[0])
        if cfg.initial_action and len(cfg.initial_action) != a_dim:
            raise ValueError(
                f"initial_action has {len(cfg.initial_action)} values, the action box {a_dim}"
            )
        self.low, self.high = low, high
        self.half_range = (high - low) / 2.0
        self.low_t, self.high_t = torch.from_numpy(low), torch.from_numpy(high)
        self.rng, self.torch_rng = rng.make_generators(cfg.seed)
        n_critics = 2 if cfg.twin_critics else 1
        if cfg.actor_spec.recurrent:
            raise ValueError(
                f"net={cfg.net} is recurrent: build the agent with kerb.agents.registry "
                "(RecurrentDDACAgent)"
            )
        with common.seeded_init(cfg.seed):
            self.actor: Actor = _actor(cfg, self.obs_shape, low, high)
            self.critics: list[Critic] = [
                _critic(cfg, self.obs_shape, a_dim) for _ in range(n_critics)
            ]
        if cfg.initial_action:
            self._set_initial_action(np.asarray(cfg.initial_action, dtype=np.float32))
        self.target_actor = common.frozen_copy(self.actor)
        self.target_critics = [common.frozen_copy(c) for c in self.critics]
        self.critic_params = [p for c in self.critics for p in c.parameters()]
        self._actor_critic_params = list(self.critics[0].parameters())
        self._target_params = [
            p for m in (self.target_actor, *self.target_critics) for p in m.parameters()
        ]
        self._online_params = [p for m in (self.actor, *self.critics) for p in m.parameters()]
        self.actor_optimizer = torch.optim.Adam(
            self.actor.parameters(), lr=cfg.actor_lr, fused=True
        )
        self.critic_optimizer = torch.optim.Adam(self.critic_params, lr=cfg.critic_lr, fused=True)
        self.buffer = ReplayBuffer(
            cfg.buffer_size,
            self.obs_shape,
            obs_space.dtype,
            (a_dim,),
            np.float32,
            seed=rng.derive_seed(cfg.seed, 1),
        )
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
        self.env_steps = 0
        """Transitions observed (summed over sub-environments)."""
        self.updates = 0
        """Critic gradient steps taken."""
        self._since_round = 0
        self._pending_rounds = 0

    def _set_initial_action(self, action: np.ndarray) -> None:
        """Point the actor's output bias at ``action`` (its small last-layer weights keep the
        untrained output close to it for every observation)."""
        if np.any(action < self.low) or np.any(action > self.high):
            raise ValueError(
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

    def act(self, obs: np.ndarray, *, explore: bool) -> np.ndarray:
        """Actions (B, A) float32 in the box: the actor's, plus clipped noise when ``explore``."""
        with torch.no_grad():
            action = self.actor(torch.as_tensor(obs)).numpy()
        if not explore:
            return action
        if obs.shape[0] != self.num_envs:
            raise ValueError(
                f"exploring needs one observation per sub-environment ({self.num_envs}), "
                f"got {obs.shape[0]}"
            )
        self.noise.sigma = np.float64(self.noise_sigma) * self.half_range
        noisy = action + self.noise.sample()
        return np.clip(noisy, self.low, self.high).astype(np.float32)

    def start_episodes(self, starts: np.ndarray) -> None:
        """Nothing to reset: the policy keeps no state between steps."""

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
        self.buffer.add_batch(obs, actions, rewards, next_obs, terminated)
        done = np.logical_or(terminated, truncated)
        if done.any():
            self.noise.reset(done)
        b = len(obs)
        self.env_steps += b
        self._since_round += b
        rounds, self._since_round = divmod(self._since_round, self.config.train_every)
        if self.env_steps >= self.config.learning_starts:
            self._pending_rounds += rounds

    # --- learning -------------------------------------------------------------------------

    def _smoothing_noise(self, n: int) -> torch.Tensor | None:
        cfg = self.config
        if not cfg.target_smoothing:
            return None
        eps = torch.randn((n, self.action_dim), generator=self.torch_rng) * cfg.target_noise
        eps = eps.clamp(-cfg.target_noise_clip, cfg.target_noise_clip)
        return eps * torch.from_numpy(self.half_range)

    def update(self) -> dict[str, float]:
        """Run the due critic steps (and every ``policy_delay``-th an actor step and the
        target updates); mean metrics over them (empty when none ran)."""
        cfg = self.config
        steps = self._pending_rounds * cfg.gradient_steps
        self._pending_rounds = 0
        if steps == 0:
            return {}
        logged: dict[str, list[torch.Tensor]] = {}
        actor_params = list(self.actor.parameters())
        for _ in range(steps):
            batch = self.buffer.sample(cfg.batch_size)
            loss, metrics = critic_loss(
                self.critics,
                self.target_critics,
                self.target_actor,
                batch,
                cfg.gamma,
                self.low_t,
                self.high_t,
                self._smoothing_noise(cfg.batch_size),
            )
            self.critic_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(self.critic_params, cfg.grad_clip)
            self.critic_optimizer.step()
            self.updates += 1
            if self.updates % cfg.policy_delay == 0:
                if self.updates > cfg.actor_warmup:
                    metrics.update(
                        common.actor_step(
                            functools.partial(
                                actor_loss, self.actor, self.critics[0], batch["obs"]
                            ),
                            self.actor_optimizer,
                            self._actor_critic_params,
                            actor_params,
                            cfg.grad_clip,
                        )
                    )
                # Target buffers (the actor's action bounds) never change: parameters only.
                common.polyak_update_tensors(self._target_params, self._online_params, cfg.tau)
            for k, v in metrics.items():
                logged.setdefault(k, []).append(v)
        out = {k: float(torch.stack(v).mean()) for k, v in logged.items()}
        out["charts/noise_sigma"] = self.noise_sigma
        out["charts/updates"] = float(self.updates)
        return out

    def policy(self) -> torch.nn.Module:
        """The actor: observations (B, ...) float32 -> actions (B, A) inside the box."""
        return self.actor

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

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Networks, targets, optimisers, counters, noise and generator states (flat tensors)."""
        state: dict[str, torch.Tensor] = {}
        for name, module in self._modules().items():
            state.update(common.module_state(module, name))
        state.update(common.optimizer_state(self.actor_optimizer, "actor_optimizer"))
        state.update(common.optimizer_state(self.critic_optimizer, "critic_optimizer"))
        state["counters"] = torch.tensor(
            [self.env_steps, self.updates, self._since_round, self._pending_rounds],
            dtype=torch.int64,
        )
        state["rng"] = rng.generator_state_tensor(self.rng)
        state["torch_rng"] = self.torch_rng.get_state()
        state["noise"] = torch.from_numpy(self.noise.state())
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict`; a missing key or a shape mismatch raises ValueError."""
        picked = {
            name: common.check_module_state(module, state, name)
            for name, module in self._modules().items()
        }
        common.check_entry_shape(state, "counters", (4,))
        common.check_entry_shape(state, "rng", (6,))
        common.check_entry_shape(state, "torch_rng", tuple(self.torch_rng.get_state().shape))
        common.check_entry_shape(state, "noise", self.noise.shape)
        common.load_optimizer_state(self.actor_optimizer, state, "actor_optimizer")
        common.load_optimizer_state(self.critic_optimizer, state, "critic_optimizer")
        for name, module in self._modules().items():
            module.load_state_dict(picked[name])
        c = [int(v) for v in state["counters"]]
        self.env_steps, self.updates, self._since_round, self._pending_rounds = c
        rng.set_generator_state_tensor(self.rng, state["rng"])
        self.torch_rng.set_state(state["torch_rng"].to(torch.uint8).clone())
        self.noise.load_state(state["noise"].double().numpy())

    def buffer_state(self) -> dict[str, np.ndarray]:
        """The replay memory as plain arrays."""
        return self.buffer.state()

    def load_buffer_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore :meth:`buffer_state`."""
        self.buffer.load_state(state)
