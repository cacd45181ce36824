"""What the off-policy agents share: DQN and DDAC, each with a feed-forward or a recurrent net.

:class:`OffPolicyConfig` holds the fields every one of them has (seed, network, discount, the
replay and update schedule, the sequence replay of recurrent nets, the glimpse network); each
algorithm's config adds its own. Recurrence is a ``net=`` choice: a recurrent composition
(``lstm``, ``gru``, ``soft_attention``, ``glimpse``) trains from sequence replay with one
recurrent state per sub-environment.

:class:`OffPolicyAgent` does what the agents do alike, and nothing of the algorithm:

- checks the observation space, resolves ``device`` (networks and batches live there; see
  :mod:`kerb.agents.common`), draws the numpy and torch generators (on the CPU) from ``seed``;
- makes the replay memory: uniform replay (:class:`~kerb.buffers.replay.ReplayBuffer`) for a
  feed-forward net; for a recurrent one sequence replay
  (:class:`~kerb.buffers.sequence.SequenceReplay`) and the acting state
  (:class:`~kerb.agents.acting.RecurrentActing`, reset at episode starts);
- ``observe`` stores the transitions and counts the update rounds they make due: one per
  ``train_every`` env transitions (summed over the sub-environments) once ``learning_starts``
  are collected; ``update`` runs ``gradient_steps`` gradient steps per due round, each the
  agent's :meth:`OffPolicyAgent._gradient_step` on a sampled batch;
- counters, ``state_dict`` / ``load_state_dict`` (the networks of ``_modules``, the optimisers
  of ``_optimizers``, the counters, the generator states, the agent's ``_extra_state`` and the
  acting state, under flat keys) and ``buffer_state``.

Networks, acting, losses and the gradient step are each algorithm's own (``dqn.py``,
``drqn.py``, ``ddac.py``, ``recurrent_ddac.py``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from kerb import rng
from kerb.agents import common
from kerb.agents.acting import ATTENTION_KEYS, RecurrentActing
from kerb.buffers.replay import ReplayBuffer
from kerb.buffers.sequence import MODES, SequenceReplay
from kerb.errors import ConfigError
from kerb.nets.compose import RECURRENT_NETS, NetSpec
from kerb.nets.mlp import ACTIVATIONS


@dataclass(frozen=True)
class OffPolicyConfig:
    """The fields every off-policy agent's config has (see the module docstring)."""

    algo: ClassVar[str] = ""
    """The ``kerb train --algo`` name of this config (an agent's ``algo`` is its config's)."""

    seed: int = 0
    """Seed of every random draw: weights, exploration, replay sampling, target and glimpse
    noise."""
    device: str = "auto"
    """Where the networks learn: ``auto`` (CUDA when available, else the CPU), ``cpu``,
    ``cuda`` or ``cuda:N``; replay stays on the host."""
    net: str = "mlp"
    """Network composition (``kerb.nets.compose``): feed-forward ``mlp``, ``fusion``, ``cnn``;
    recurrent ``lstm``, ``gru``, ``soft_attention``, ``glimpse`` (sequence replay)."""
    obs_keys: str | tuple[str, ...] = "auto"
    """The observation vector's layout for ``fusion`` and attention: a preset name or SCR
    sensor names. ``kerb train`` sets it from the env; ``auto`` is only for networks that
    read no layout (``mlp``, ``cnn``, ``lstm`` ...): the others refuse to guess it."""
    activation: str = "relu"
    """Hidden activation (see ``kerb.nets.ACTIVATIONS``)."""
    gamma: float = 0.99
    """Discount per env step (50 Hz: a horizon of about 2 s)."""
    tau: float = 0.005
    """Polyak weight of the online nets in each target update."""
    batch_size: int = 256
    """Transitions per gradient step (windows of ``seq_len`` steps for recurrent nets)."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions (over all sub-environments)."""
    learning_starts: int = 5_000
    """Env transitions collected before the first update."""
    train_every: int = 4
    """Env transitions (over all sub-environments) per update round."""
    gradient_steps: int = 1
    """Gradient steps per update round."""
    grad_clip: float | None = None
    """Max global gradient norm of each network (None: no clipping)."""
    rnn_hidden: int = 128
    """Width of the recurrent state h (recurrent nets)."""
    seq_len: int = 16
    """Learning steps per replayed window (recurrent nets)."""
    burn_in: int = 0
    """Steps before them that only warm the recurrent state up, without loss (recurrent nets)."""
    seq_mode: str = "zero"
    """Windows start from the zero state (``zero``) or from the actor's stored state
    (``stored``, R2D2; ``net=glimpse`` needs it)."""
    reinforce_weight: float = 1.0
    """Weight of the glimpse location's REINFORCE loss (``net=glimpse``)."""
    glimpse_patch: int = 8
    """Side of the finest glimpse patch [px] (``net=glimpse``)."""
    glimpse_scales: int = 3
    """Patches per glimpse, each twice the side of the previous one (``net=glimpse``)."""
    glimpse_loc_std: float = 0.15
    """Standard deviation of the glimpse location policy, in image half-widths
    (``net=glimpse``)."""
    glimpse_start: tuple[float, ...] = (0.0, 0.0)
    """Where the first glimpse of an episode looks, (x, y) in (-1, 1) (``net=glimpse``)."""
    glimpse_dashboard: int = 0
    """Bottom rows of the image the glimpse core reads whole at every step (``net=glimpse``;
    6: the pixel env's speed bar)."""
    attention_coords: bool = True
    """``net=soft_attention`` on images: the attended context carries the (x, y) of where the
    attention looked (two coordinate channels on the feature map)."""
    attention_dashboard: int = 0
    """``net=soft_attention`` on images: bottom rows of the image read whole at every step and
    carried in the attended context whatever the weights (6: the pixel env's speed bar)."""

    @classmethod
    def implied(cls, values: Mapping[str, Any]) -> dict[str, tuple[Any, str]]:
        """Settings the given (merged, plain) field values force: {field: (value, reason)}."""
        out: dict[str, tuple[Any, str]] = {}
        if values.get("net") == "glimpse":
            out["seq_mode"] = (
                "stored",
                "net=glimpse trains on stored sequences (they keep where the actor glimpsed)",
            )
        return out

    def __post_init__(self) -> None:
        common.check_device(self.device)
        for name in ("batch_size", "buffer_size", "train_every", "gradient_steps", "seq_len"):
            if not getattr(self, name) >= 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("learning_starts", "burn_in", "reinforce_weight"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.gamma <= 1.0 or not 0.0 < self.tau <= 1.0:
            raise ConfigError(
                f"need gamma in [0, 1] and tau in (0, 1], got {self.gamma}, {self.tau}"
            )
        if self.activation not in ACTIVATIONS:
            raise ConfigError(
                f"unknown activation {self.activation!r}; choose one of {', '.join(ACTIVATIONS)}"
            )
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ConfigError(f"grad_clip must be > 0 or None, got {self.grad_clip}")
        if self.seq_mode not in MODES:
            raise ConfigError(f"seq_mode must be one of {', '.join(MODES)}, got {self.seq_mode!r}")
        if self.net == "glimpse" and self.seq_mode != "stored":
            raise ConfigError(
                "net=glimpse needs seq_mode=stored: replayed windows glimpse where the actor did"
            )

    @property
    def recurrent(self) -> bool:
        """True for a recurrent ``net`` (sequence replay, one state per sub-environment)."""
        return self.net in RECURRENT_NETS

    def net_spec_of(self, hidden: tuple[int, ...]) -> NetSpec:
        """The composition ``net`` with encoder widths ``hidden`` and the shared net fields."""
        return NetSpec(
            name=self.net,
            hidden=hidden,
            activation=self.activation,
            obs_keys=self.obs_keys,
            rnn_hidden=self.rnn_hidden,
            glimpse_patch=self.glimpse_patch,
            glimpse_scales=self.glimpse_scales,
            glimpse_loc_std=self.glimpse_loc_std,
            glimpse_start=self.glimpse_start,
            glimpse_dashboard=self.glimpse_dashboard,
            attention_coords=self.attention_coords,
            attention_dashboard=self.attention_dashboard,
        )


class OffPolicyAgent:
    """The shared machinery of the off-policy agents (see the module docstring).

    A subclass builds its networks and optimisers, calls :meth:`_init_replay`, and defines
    ``act``, ``policy``, :meth:`_gradient_step`, :meth:`_modules` and :meth:`_optimizers`.
    """

    discrete: ClassVar[bool]
    """True when the agent acts with tile indices."""
    recurrent: ClassVar[bool] = False
    """True for the agents over a recurrent net (sequence replay, an acting state)."""
    uses_torch_rng: ClassVar[bool] = True
    """False: the agent draws nothing from its torch generator (its state leaves it out)."""

    def __init__(self, obs_space: gym.Space, config: OffPolicyConfig, num_envs: int) -> None:
        self.config = config
        if config.recurrent != self.recurrent:
            kind, want = "recurrent", "feed-forward"
            if not config.recurrent:
                kind, want = want, kind
            raise ConfigError(
                f"net={config.net} is {kind}, {type(self).__name__} takes {want} nets: build "
                f"the agent with kerb.agents.registry (--algo {config.algo} picks it by net)"
            )
        if not isinstance(obs_space, gym.spaces.Box):
            raise ConfigError(f"{self.algo} needs a Box observation space, got {obs_space}")
        self.device = common.resolve_device(config.device)
        """Where the networks and batches live (the config's ``device`` resolved)."""
        self.num_envs = int(num_envs)
        self.obs_shape = tuple(obs_space.shape)
        self.obs_dtype = obs_space.dtype
        self.glimpse = config.net == "glimpse"
        """True for the glimpse core (its location network learns by REINFORCE)."""
        self.rng, self.torch_rng = rng.make_generators(config.seed)
        self.env_steps = 0
        """Transitions observed (summed over sub-environments)."""
        self.updates = 0
        """Gradient steps taken (DDAC: critic steps)."""
        self._since_round = 0
        self._pending_rounds = 0
        self.acting: RecurrentActing | None = None
        """The recurrent state the agent acts with, one row per sub-environment (recurrent
        nets; None for feed-forward ones)."""
        self.last_attention: dict[str, np.ndarray] = {}
        """What the last ``act`` of a recurrent net attended to (see
        :data:`~kerb.agents.acting.ATTENTION_KEYS`)."""

    @property
    def algo(self) -> str:
        """Name used by ``kerb train --algo``: the config's (``dqn``, ``drqn``, ``darqn``,
        ``ddac``), whatever the net."""
        return self.config.algo

    def _init_replay(
        self,
        action_shape: tuple[int, ...],
        action_dtype: type | np.dtype,
        *,
        acting_net: nn.Module,
        capacity: int | None = None,
    ) -> None:
        """The replay memory of actions ``action_shape`` / ``action_dtype``: ``capacity``
        transitions (default ``buffer_size``) of uniform replay, or for a recurrent agent
        sequence replay and the acting state of ``acting_net`` (its ``state_size`` and
        ``initial_state``)."""
        cfg = self.config
        seed = rng.derive_seed(cfg.seed, 1)
        if not self.recurrent:
            size = cfg.buffer_size if capacity is None else capacity
            self.buffer: ReplayBuffer | SequenceReplay = ReplayBuffer(
                size, self.obs_shape, self.obs_dtype, action_shape, action_dtype, seed=seed
            )
            return
        self.state_size = int(acting_net.state_size)
        """Width S of the acting state (what stored mode keeps per transition)."""
        self.buffer = SequenceReplay(
            cfg.buffer_size,
            self.num_envs,
            self.obs_shape,
            self.obs_dtype,
            action_shape,
            action_dtype,
            state_size=self.state_size,
            seq_len=cfg.seq_len,
            burn_in=cfg.burn_in,
            mode=cfg.seq_mode,
            seed=seed,
        )
        self.acting = RecurrentActing(acting_net.initial_state, self.state_size, self.num_envs)

    # --- acting ---------------------------------------------------------------------------

    def start_episodes(self, starts: np.ndarray) -> None:
        """Mark the sub-environments (B,) bool whose next observation begins an episode: a
        recurrent net starts them from the zero state at the next ``act`` (a batch of another
        size gets a fresh acting state: evaluation acts on batches of one); a feed-forward net
        keeps nothing between steps."""
        if self.acting is not None:
            self.acting.start_episodes(starts)

    def _recurrent_step(self, net: nn.Module, obs: np.ndarray) -> torch.Tensor:
        """One step (B, ...) of the recurrent ``net`` from each sub-environment's acting state
        (zero where an episode starts); keeps the next state and ``last_attention``."""
        assert self.acting is not None
        b = obs.shape[0]
        state_in = self.acting.begin_step(b)
        x = torch.as_tensor(obs, device=self.device).unsqueeze(0)
        with torch.no_grad():
            out, self.acting.state, info = net(
                x, state_in, torch.zeros(1, b, dtype=torch.bool, device=self.device)
            )
        self.last_attention = {k: info[k][0].cpu().numpy() for k in ATTENTION_KEYS if k in info}
        return out[0]

    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        """Store the B transitions (a recurrent net: with the acting states they were read with
        in stored mode, and mark ended episodes for the next ``act``); count due rounds."""
        if self.acting is None:
            self.buffer.add_batch(obs, actions, rewards, next_obs, terminated)
        else:
            stored = self.acting.state_in if self.config.seq_mode == "stored" else None
            self.buffer.add(obs, actions, rewards, next_obs, terminated, truncated, stored)
            self.acting.mark_done(terminated, truncated)
        b = len(obs)
        self.env_steps += b
        self._since_round += b
        rounds, self._since_round = divmod(self._since_round, self.config.train_every)
        if self.env_steps >= self.config.learning_starts:
            self._pending_rounds += rounds

    # --- learning -------------------------------------------------------------------------

    def _sample(self) -> dict[str, torch.Tensor]:
        """A batch of ``batch_size`` transitions (recurrent nets: windows), sampled on the host,
        as tensors on the agent's device."""
        batch = self.buffer.sample(self.config.batch_size)
        return common.batch_to_device(batch, self.device)

    def _gradient_step(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One gradient step (the ``updates``-th) on ``batch``; its metrics as 0-d tensors."""
        raise NotImplementedError

    def _charts(self) -> dict[str, float]:
        """Exploration charts logged with each update's metrics."""
        return {}

    def update(self) -> dict[str, float]:
        """Run the due gradient steps; mean metrics over them (empty when none ran)."""
        steps = self._pending_rounds * self.config.gradient_steps
        self._pending_rounds = 0
        if steps == 0 or (self.recurrent and self.buffer.num_windows == 0):
            return {}
        logged: dict[str, list[torch.Tensor]] = {}
        for _ in range(steps):
            batch = self._sample()
            self.updates += 1
            for k, v in self._gradient_step(batch).items():
                logged.setdefault(k, []).append(v)
        out = {k: float(torch.stack(v).mean()) for k, v in logged.items()}
        out.update(self._charts())
        out["charts/updates"] = float(self.updates)
        return out

    # --- state ----------------------------------------------------------------------------

    def _modules(self) -> dict[str, nn.Module]:
        """The networks (online and target) by state-dict prefix."""
        raise NotImplementedError

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """The optimisers by state-dict prefix."""
        raise NotImplementedError

    def _extra_state(self) -> dict[str, torch.Tensor]:
        """Entries besides networks, optimisers, counters, the numpy generator and the acting
        state (each checked on load against the shape it has now)."""
        return {"torch_rng": self.torch_rng.get_state()} if self.uses_torch_rng else {}

    def _load_extra_state(self, state: Mapping[str, torch.Tensor]) -> None:
        """Restore :meth:`_extra_state` (its entries are checked already)."""
        if self.uses_torch_rng:
            self.torch_rng.set_state(state["torch_rng"].to(torch.uint8).clone())

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Networks, targets, optimisers, counters, generator states (and the agent's noise
        and acting states), as flat tensors."""
        state: dict[str, torch.Tensor] = {}  # every entry on the CPU
        for name, module in self._modules().items():
            state.update(common.module_state(module, name))
        for name, optimizer in self._optimizers().items():
            state.update(common.optimizer_state(optimizer, name))
        state["counters"] = torch.tensor(
            [self.env_steps, self.updates, self._since_round, self._pending_rounds],
            dtype=torch.int64,
        )
        state["rng"] = rng.generator_state_tensor(self.rng)
        state.update(self._extra_state())
        if self.acting is not None:
            state.update(self.acting.state_dict())
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict`; a missing key or a shape mismatch raises ValueError
        naming the key (the networks and other entries are checked before anything changes)."""
        modules = self._modules()
        picked = {
            name: common.check_module_state(module, state, name) for name, module in modules.items()
        }
        common.check_entry_shape(state, "counters", (4,))
        common.check_entry_shape(state, "rng", (6,))
        for key, value in self._extra_state().items():
            common.check_entry_shape(state, key, tuple(value.shape))
        if self.acting is not None:
            self.acting.check_state_dict(state)
        for name, optimizer in self._optimizers().items():
            common.load_optimizer_state(optimizer, state, name)
        for name, module in modules.items():
            module.load_state_dict(picked[name])
        c = [int(v) for v in state["counters"]]
        self.env_steps, self.updates, self._since_round, self._pending_rounds = c
        rng.set_generator_state_tensor(self.rng, state["rng"])
        self._load_extra_state(state)
        if self.acting is not None:
            self.acting.load_state_dict(state)

    def buffer_state(self) -> dict[str, np.ndarray]:
        """The replay memory as plain arrays."""
        if isinstance(self.buffer, SequenceReplay):
            return self.buffer.state_dict()
        return self.buffer.state()

    def load_buffer_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore :meth:`buffer_state`."""
        if isinstance(self.buffer, SequenceReplay):
            self.buffer.load_state_dict(state)
        else:
            self.buffer.load_state(state)

    def __repr__(self) -> str:
        online = [m for name, m in self._modules().items() if not name.startswith("target")]
        n_params = sum(math.prod(p.shape) for m in online for p in m.parameters())
        return (
            f"{type(self).__name__}(net={self.config.net}, params={n_params}, config={self.config})"
        )
