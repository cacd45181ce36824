"""Recurrent DDAC: the deterministic actor-critic of :mod:`kerb.agents.ddac` (TD3 switches
included) with a recurrent network, for partially observed driving (``net=lstm``, ``gru`` or
``soft_attention``), trained from sequence replay.

Networks: the actor is ``sequence encoder -> core -> ActorHead -> affine map onto the action
box`` over time-major sequences (:class:`RecurrentActor`); each critic (two with
``twin_critics``) has its own encoder and core over the observations and a
:class:`~kerb.nets.mlp.CriticHead` over (h_t, a_t) (:class:`RecurrentCritic`), so its state
summarises the observations only and the action enters at the head. Targets are frozen copies.

Acting (as :mod:`kerb.agents.drqn`): one actor state per sub-environment; ``observe`` marks the
ones whose episode ended and ``start_episodes`` the ones just reset, and the next ``act`` starts
them from the zero state (:func:`kerb.nets.recurrent.reset_where`, the one place that resets).
Exploration adds Gaussian or Ornstein-Uhlenbeck noise (decaying scale, OU reset at episode ends)
and clips to the box, as in :class:`kerb.agents.ddac.DDACAgent`.

Learning: windows of ``burn_in + seq_len`` steps from :class:`kerb.buffers.SequenceReplay`.
The online and target actors start a window from the zero state (``seq_mode=zero``) or from the
state the actor had at its first step (``stored``, R2D2; only the actor's state is stored). The
critics always start a window from the zero state (their states are not stored); ``burn_in``
steps, masked out of the losses, let them (and the actor) warm up. Every step resets the states
where an episode starts inside the window. Critic target for step t:
``a'_t = clip(pi'(next_obs_t | s'_t) + smoothing noise, low, high)`` with ``s'_t`` the target
actor's state after step t, ``Q'_t = min_j Q'_j(next_obs_t, a'_t | c'_j,t)`` with ``c'_j,t``
each target critic's state after step t, and ``y_t = r_t + gamma (1 - terminated_t) Q'_t``
(``next_obs_t`` is the true final observation where an episode ended, so truncation keeps its
bootstrap); the loss is the masked MSE, summed over critics. Every ``policy_delay`` critic steps
the actor minimises ``-masked mean_t Q_1(obs_t, pi(obs_t))`` over the window (back-propagation
through time in the actor's core; the critic's weights are fixed for it), then every target is
Polyak-averaged towards its online network.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from kerb import rng
from kerb.agents import common
from kerb.agents.acting import RecurrentActing
from kerb.agents.ddac import DDACConfig
from kerb.agents.losses import masked_td_loss, td_target
from kerb.buffers.sequence import SequenceReplay
from kerb.nets.compose import RECURRENT_NETS, RecurrentPolicy, build_recurrent
from kerb.nets.mlp import ActorHead, CriticHead

RECURRENT_DDAC_NETS = tuple(n for n in RECURRENT_NETS if n != "glimpse")
"""The recurrent compositions the recurrent DDAC takes (``glimpse`` needs REINFORCE: darqn)."""


class RecurrentActor(nn.Module):
    """``sequence encoder -> core -> ActorHead``, then the affine map of (-1, 1) onto the action
    box [``action_low``, ``action_high``]: observations (T, B, ...) to actions (T, B, A)."""

    def __init__(
        self,
        encoder: nn.Module,
        core: nn.Module,
        head: ActorHead,
        action_low: np.ndarray | Sequence[float],
        action_high: np.ndarray | Sequence[float],
    ) -> None:
        super().__init__()
        low = torch.as_tensor(np.asarray(action_low, dtype=np.float32))
        high = torch.as_tensor(np.asarray(action_high, dtype=np.float32))
        if low.shape != high.shape or low.ndim != 1 or not bool(torch.all(high > low)):
            raise ValueError(f"need 1-d action bounds with high > low, got {low} and {high}")
        self.encoder = encoder
        self.core = core
        self.head = head
        self.register_buffer("action_scale", (high - low) / 2.0)
        self.register_buffer("action_bias", (high + low) / 2.0)

    @property
    def state_size(self) -> int:
        """Width S of the core's state (B, S)."""
        return int(self.core.state_size)

    def initial_state(self, batch_size: int) -> torch.Tensor:
        """The zero state (B, S)."""
        return self.core.initial_state(batch_size)

    def forward(
        self, obs: torch.Tensor, state: torch.Tensor, starts: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Actions (T, B, A) in the box, the final state (B, S) and the core's per-step info
        (``"states"`` (T, B, S): the state after each step) of observations (T, B, ...) from
        ``state`` (B, S), resetting it where ``starts`` (T, B) bool is true."""
        y, state, info = self.core(self.encoder(obs), state, starts)
        return self.action_bias + self.action_scale * self.head(y), state, info

    def step_from(self, obs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """Actions (N, A) of single observations (N, ...) each read from its own state (N, S),
        with no episode start in between."""
        starts = torch.zeros(1, obs.shape[0], dtype=torch.bool)
        actions, _, _ = self.forward(obs.unsqueeze(0), states, starts)
        return actions[0]


class RecurrentCritic(nn.Module):
    """``sequence encoder -> core`` over observations, then a :class:`CriticHead` over the
    core's output h_t (T, B, F) and the action a_t (T, B, A): Q (T, B)."""

    def __init__(self, encoder: nn.Module, core: nn.Module, head: CriticHead) -> None:
        super().__init__()
        self.encoder = encoder
        self.core = core
        self.head = head

    @property
    def state_size(self) -> int:
        """Width S of the core's state (B, S)."""
        return int(self.core.state_size)

    def initial_state(self, batch_size: int) -> torch.Tensor:
        """The zero state (B, S)."""
        return self.core.initial_state(batch_size)

    def features(
        self, obs: torch.Tensor, state: torch.Tensor, starts: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """The core's outputs h (T, B, F), final state (B, S) and info (``"states"``
        (T, B, S)) of observations (T, B, ...), resetting where ``starts`` (T, B) is true."""
        return self.core(self.encoder(obs), state, starts)

    def forward(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        state: torch.Tensor,
        starts: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Q (T, B) of observations (T, B, ...) and actions (T, B, A) in env units, the final
        state (B, S) and the core's per-step info."""
        h, state, info = self.features(obs, state, starts)
        return self.head(h, actions), state, info

    def step_from(
        self, obs: torch.Tensor, actions: torch.Tensor, states: torch.Tensor
    ) -> torch.Tensor:
        """Q (N,) of single observations (N, ...) and actions (N, A), each observation read
        from its own state (N, S) with no episode start in between."""
        starts = torch.zeros(1, obs.shape[0], dtype=torch.bool)
        q, _, _ = self.forward(obs.unsqueeze(0), actions.unsqueeze(0), states, starts)
        return q[0]


def recurrent_actor(
    cfg: DDACConfig, obs_shape: tuple[int, ...], low: np.ndarray, high: np.ndarray
) -> RecurrentActor:
    """The actor of ``cfg.net`` (encoder widths ``actor_hidden``, state width ``rnn_hidden``)."""
    encoder, core = build_recurrent(cfg.actor_spec, obs_shape)
    return RecurrentActor(encoder, core, ActorHead(core.out_dim, len(low)), low, high)


def recurrent_critic(
    cfg: DDACConfig, obs_shape: tuple[int, ...], action_dim: int
) -> RecurrentCritic:
    """A critic of ``cfg.net``: encoder widths and head MLP ``critic_hidden``."""
    encoder, core = build_recurrent(cfg.critic_spec, obs_shape)
    head = CriticHead(core.out_dim, action_dim, cfg.critic_hidden, cfg.activation)
    return RecurrentCritic(encoder, core, head)


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` (T, N) over the entries where ``mask`` (T, N) float is 1."""
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


class RecurrentDDACAgent:
    """Recurrent deterministic actor-critic on B sub-environments (see the module docstring).

    Args:
        obs_space: one sub-environment's observation space (Box).
        action_space: one sub-environment's action space (bounded 1-d Box).
        config: the hyper-parameters; ``net`` must be ``lstm``, ``gru`` or ``soft_attention``.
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
        self.config = cfg = config or DDACConfig(net="lstm")
        if cfg.net not in RECURRENT_DDAC_NETS:
            raise ValueError(
                f"the recurrent DDAC takes net={', '.join(RECURRENT_DDAC_NETS)}, got "
                f"net={cfg.net} (feed-forward nets: DDACAgent)"
            )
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
        with common.seeded_init(cfg.seed):
            self.actor = recurrent_actor(cfg, self.obs_shape, low, high)
            self.critics = [recurrent_critic(cfg, self.obs_shape, a_dim) for _ in range(n_critics)]
        if cfg.initial_action:
            self._set_initial_action(np.asarray(cfg.initial_action, dtype=np.float32))
        self.target_actor: RecurrentActor = common.frozen_copy(self.actor)
        self.target_critics: list[RecurrentCritic] = [common.frozen_copy(c) for c in self.critics]
        self.critic_params = [p for c in self.critics for p in c.parameters()]
        self._actor_critic_params = list(self.critics[0].head.parameters())
        self._target_params = [
            p for m in (self.target_actor, *self.target_critics) for p in m.parameters()
        ]
        self._online_params = [p for m in (self.actor, *self.critics) for p in m.parameters()]
        self.actor_optimizer = torch.optim.Adam(
            self.actor.parameters(), lr=cfg.actor_lr, fused=True
        )
        self.critic_optimizer = torch.optim.Adam(self.critic_params, lr=cfg.critic_lr, fused=True)
        self.state_size = self.actor.state_size
        """Width S of the actor's state (what stored mode keeps per transition)."""
        self.buffer = SequenceReplay(
            cfg.buffer_size,
            self.num_envs,
            self.obs_shape,
            obs_space.dtype,
            (a_dim,),
            np.float32,
            state_size=self.state_size,
            seq_len=cfg.seq_len,
            burn_in=cfg.burn_in,
            mode=cfg.seq_mode,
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
        self.acting = RecurrentActing(self.actor.initial_state, self.state_size, self.num_envs)
        """The actor's recurrent state, one row per sub-environment."""

    def _set_initial_action(self, action: np.ndarray) -> None:
        """Point the actor's output bias at ``action`` (A,) in env units (its small last-layer
        weights keep the untrained output close to it whatever the observation and state)."""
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

    def start_episodes(self, starts: np.ndarray) -> None:
        """The marked sub-environments (B,) bool start from the zero state at the next ``act``
        (a batch of another size gets a fresh acting state: evaluation acts on batches of one)."""
        self.acting.start_episodes(starts)

    def act(self, obs: np.ndarray, *, explore: bool) -> np.ndarray:
        """Actions (B, A) float32 in the box from each sub-environment's actor state: the
        actor's, plus clipped noise when ``explore`` (which needs B = num_envs)."""
        b = obs.shape[0]
        if explore and b != self.num_envs:
            raise ValueError(
                f"exploring needs one observation per sub-environment ({self.num_envs}), got {b}"
            )
        state_in = self.acting.begin_step(b)
        with torch.no_grad():
            action, self.acting.state, _ = self.actor(
                torch.as_tensor(obs).unsqueeze(0), state_in, torch.zeros(1, b, dtype=torch.bool)
            )
        out = action[0].numpy()
        if not explore:
            return out
        self.noise.sigma = np.float64(self.noise_sigma) * self.half_range
        noisy = out + self.noise.sample()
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
        """Store the B steps (with the actor states they were read with in stored mode), mark
        ended episodes for the next ``act``, restart their OU noise, count due rounds."""
        stored = self.acting.state_in if self.config.seq_mode == "stored" else None
        self.buffer.add(obs, actions, rewards, next_obs, terminated, truncated, stored)
        done = np.logical_or(terminated, truncated)
        self.acting.mark_done(terminated, truncated)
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
        """TD3's clipped target noise (N, A) in action units, from the agent's torch generator
        (None when ``target_smoothing`` is off)."""
        cfg = self.config
        if not cfg.target_smoothing:
            return None
        eps = torch.randn((n, self.action_dim), generator=self.torch_rng) * cfg.target_noise
        eps = eps.clamp(-cfg.target_noise_clip, cfg.target_noise_clip)
        return eps * torch.from_numpy(self.half_range)

    def critic_loss(
        self, b: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Sum over critics of the masked MSE between Q_i(obs_t, a_t) (T, N) and the shared
        target y_t (see the module docstring) of a batch of windows (tensors)."""
        cfg = self.config
        obs, next_obs, starts, init = b["obs"], b["next_obs"], b["starts"], b["init_state"]
        steps, n = obs.shape[:2]
        zero = self.critics[0].initial_state(n)
        flat_next = next_obs.reshape(steps * n, *next_obs.shape[2:])
        with torch.no_grad():
            _, _, actor_info = self.target_actor(obs, init, starts)
            next_action = self.target_actor.step_from(
                flat_next, actor_info["states"].reshape(steps * n, -1)
            )
            noise = self._smoothing_noise(steps * n)
            if noise is not None:
                next_action = torch.maximum(
                    torch.minimum(next_action + noise, self.high_t), self.low_t
                )
            next_qs = []
            for tc in self.target_critics:
                _, _, info = tc.features(obs, zero, starts)
                states = info["states"].reshape(steps * n, -1)
                next_qs.append(tc.step_from(flat_next, next_action, states))
            next_q = next_qs[0]
            for q_j in next_qs[1:]:
                next_q = torch.minimum(next_q, q_j)
            target = td_target(
                b["reward"].reshape(-1), b["terminated"].reshape(-1), next_q, cfg.gamma
            ).reshape(steps, n)
        mask = b["mask"]
        qs = [c(obs, b["action"], zero, starts)[0] for c in self.critics]
        loss = sum((masked_td_loss(q, target, mask, huber=False) for q in qs), torch.zeros(()))
        metrics = {
            "losses/critic": loss.detach(),
            "charts/q_mean": _masked_mean(qs[0].detach(), mask),
            "charts/target_mean": _masked_mean(target, mask),
        }
        return loss, metrics

    def actor_loss(
        self, b: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``-masked mean_t Q_1(obs_t, pi(obs_t))`` (T, N) over a batch of windows: gradients
        reach the actor through the critic's head and back through time in the actor's core."""
        obs, starts = b["obs"], b["starts"]
        critic = self.critics[0]
        with torch.no_grad():
            h, _, _ = critic.features(obs, critic.initial_state(obs.shape[1]), starts)
        actions, _, _ = self.actor(obs, b["init_state"], starts)
        loss = -_masked_mean(critic.head(h, actions), b["mask"])
        return loss, {"losses/actor": loss.detach()}

    def update(self) -> dict[str, float]:
        """Run the due critic steps (and every ``policy_delay``-th an actor step and the
        target updates); mean metrics over them (empty when none ran)."""
        cfg = self.config
        steps = self._pending_rounds * cfg.gradient_steps
        self._pending_rounds = 0
        if steps == 0 or self.buffer.num_windows == 0:
            return {}
        logged: dict[str, list[torch.Tensor]] = {}
        actor_params = list(self.actor.parameters())
        for _ in range(steps):
            batch = {k: torch.as_tensor(v) for k, v in self.buffer.sample(cfg.batch_size).items()}
            loss, metrics = self.critic_loss(batch)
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
                            functools.partial(self.actor_loss, batch),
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
        """One decision: (observations (B, ...), actor state (B, S)) -> (actions (B, A) in the
        box, next state (B, S)); the caller zeroes the state at an episode start."""
        return RecurrentPolicy(self.actor)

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
        """Networks, targets, optimisers, counters, noise, generator and acting states, as
        flat tensors."""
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
        state.update(self.acting.state_dict())
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict`; a missing key or a shape mismatch raises ValueError
        naming the key (the networks and acting state are checked before anything changes)."""
        picked = {
            name: common.check_module_state(module, state, name)
            for name, module in self._modules().items()
        }
        common.check_entry_shape(state, "counters", (4,))
        common.check_entry_shape(state, "rng", (6,))
        common.check_entry_shape(state, "torch_rng", tuple(self.torch_rng.get_state().shape))
        common.check_entry_shape(state, "noise", self.noise.shape)
        self.acting.check_state_dict(state)
        common.load_optimizer_state(self.actor_optimizer, state, "actor_optimizer")
        common.load_optimizer_state(self.critic_optimizer, state, "critic_optimizer")
        for name, module in self._modules().items():
            module.load_state_dict(picked[name])
        c = [int(v) for v in state["counters"]]
        self.env_steps, self.updates, self._since_round, self._pending_rounds = c
        rng.set_generator_state_tensor(self.rng, state["rng"])
        self.torch_rng.set_state(state["torch_rng"].to(torch.uint8).clone())
        self.noise.load_state(state["noise"].double().numpy())
        self.acting.load_state_dict(state)

    def buffer_state(self) -> dict[str, np.ndarray]:
        """The sequence replay as plain arrays."""
        return self.buffer.state_dict()

    def load_buffer_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore :meth:`buffer_state`."""
        self.buffer.load_state_dict(state)

    def __repr__(self) -> str:
        n_params = sum(
            math.prod(p.shape) for m in (self.actor, *self.critics) for p in m.parameters()
        )
        return (
            f"{type(self).__name__}(net={self.config.net}, critics={len(self.critics)}, "
            f"params={n_params}, config={self.config})"
        )
