"""The paper's apprenticeship learning as a training-loop agent: DAgger with the epsilon schedule
(``--algo dagger``) and behaviour cloning from the same number of expert labels (``--algo bc``).

Training runs in ``rounds`` of ``round_steps`` env transitions. In round i the demonstrator
(the P-controller, reading the SCR sensors of every sub-environment) acts with probability
epsilon_i and the regression network otherwise (:func:`kerb.agents.imitation.mixed_actions`);
every visited state is labelled with the demonstrator's action, whoever acted. At the end of
each round the network is refit on all labels so far (:func:`train_regression`, early stopping
on a held-out split). DAgger lowers epsilon from 1 to 0 (linear or exponential): in its last
round the network drives alone while the demonstrator only labels. BC keeps epsilon at 1: the
demonstrator drives throughout, so the network only ever sees the demonstrator's states.

The training loop binds the demonstrator (:meth:`DAggerAgent.bind_expert`); evaluation uses the
network alone.
"""

from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch

from kerb import rng
from kerb.agents import common
from kerb.agents.acting import ATTENTION_KEYS, RecurrentActing
from kerb.agents.imitation import (
    BCConfig,
    DAggerAggregate,
    MixingSchedule,
    mixed_actions,
    predict_actions,
    train_regression,
)
from kerb.agents.sequence_imitation import SequenceFit, train_sequence_regression
from kerb.errors import ConfigError
from kerb.nets.compose import NETS, NetSpec, RecurrentPolicy, build_actor

EXPERTS = ("pcontroller", "speedprofile", "racingline", "traffic", "follower", "convoy")
"""Demonstrators ``--expert`` accepts: the paper's P-controller (SCR sensors), the
speed-profile driver (:mod:`kerb.agents.speed_profile`: SCR sensors and the track's map, near
the grip limit, for racing), its sibling on a racing line (``racingline``:
:mod:`kerb.agents.racing_line`, faster), the traffic driver
(:class:`kerb.agents.traffic_expert.TrafficExpert`: privileged simulator state) and the traffic
driver kept in its lane (``follower``: it follows, never passes) and on the centre
line (``convoy``, for cars in single file); see :meth:`TrafficExpertConfig.named`."""
PLANNED_TRACKS = 32
"""How many plans of tracks no longer driven a DAgger map driver keeps, for ones that come
back."""
SCHEDULES = ("linear", "exponential", "expert")


REGRESSION = BCConfig(epochs=30, patience=4)
"""DAgger's refit: :class:`~kerb.agents.imitation.BCConfig` with fewer epochs and less
patience (each round refits on all labels so far)."""


@dataclass(frozen=True)
class DAggerConfig:
    """Hyper-parameters of :class:`DAggerAgent` (``kerb train --algo dagger key=value``;
    the refit's as ``regression.KEY=VALUE``)."""

    seed: int = 0
    """Seed of the mixing draws, the validation split and the network's weights."""
    device: str = "auto"
    """Where the regression network acts and is refit: ``auto`` (CUDA when available, else the
    CPU), ``cpu``, ``cuda`` or ``cuda:N``; the labels stay on the host."""
    expert: str = "pcontroller"
    """The demonstrator (``--expert``)."""
    expert_grip_scale: float = 0.0
    """``racingline``: the share of the tyres' peak friction its speed profile plans with (0:
    the driver's default, :class:`kerb.agents.racing_line.RacingLineConfig`)."""
    expert_margin_m: float = 0.0
    """``racingline``: the least distance [m] of its line from the road's edges (0: the
    driver's default)."""
    teacher: str = ""
    """A kerb run directory whose policy labels instead of ``expert`` (``--teacher RUN_DIR``:
    a privileged teacher reading the state while the student reads its own env, pixels say;
    :mod:`kerb.train.teacher`)."""
    rounds: int = 8
    """Rounds of data collection, each followed by a refit."""
    round_steps: int = 20_000
    """Env transitions (over all sub-environments) per round."""
    schedule: str = "linear"
    """Epsilon per round: ``linear`` or ``exponential`` from 1 to 0, or ``expert`` (always 1:
    behaviour cloning)."""
    decay: float = 0.5
    """Per-round factor of the exponential schedule."""
    regression: BCConfig = REGRESSION
    """The regression network and each refit (hidden widths, AdamW, epochs, early stopping);
    its ``seed`` is replaced by ``seed``."""
    net: str = "mlp"
    """The regression network's composition (:mod:`kerb.nets.compose`): ``mlp``, ``fusion``
    (per sensor group), ``cnn`` (the 2-D CNN over a pixel observation), or a recurrent one
    (``lstm``, ``gru``, ``soft_attention``: DARQN's soft attention, ``glimpse``: RAM's glimpses)
    refit by windows (:mod:`kerb.agents.sequence_imitation`); encoder widths
    ``regression.hidden``."""
    activation: str = "relu"
    """Hidden activation of a ``fusion``, ``cnn`` or recurrent network (an ``mlp`` keeps ReLU)."""
    rnn_hidden: int = 128
    """Width of a recurrent network's state h."""
    glimpse_patch: int = 8
    """Side of the finest glimpse patch [px] (``net=glimpse``)."""
    glimpse_scales: int = 3
    """Patches per glimpse, each twice the side of the previous one (``net=glimpse``)."""
    glimpse_loc_std: float = 0.15
    """Standard deviation of the sampled glimpse locations in a refit (image half-widths)."""
    glimpse_start: tuple[float, ...] = (0.0, 0.0)
    """Where the first glimpse of an episode looks, (x, y) in (-1, 1) (``net=glimpse``; on
    the pixel env's ego view, (0, 0.6) is the ego car with the speed bar below it)."""
    glimpse_dashboard: int = 0
    """Bottom rows of the image the glimpse core reads whole at every step (``net=glimpse``;
    6 reads the pixel env's speed bar, which a glimpse up the road would otherwise miss)."""
    glimpse_learn: str = "reinforce"
    """How the glimpse location network learns (``net=glimpse``): ``reinforce`` (REINFORCE on
    the negative imitation error of the following steps, against a baseline: RAM's signal) or
    ``backprop`` (the imitation loss's gradient through the retina's bilinear sampling, as a
    spatial transformer; no REINFORCE then)."""
    attention_coords: bool = True
    """``net=soft_attention`` on images: the attended context carries the (x, y) of where the
    attention looked (two coordinate channels on the feature map)."""
    attention_dashboard: int = 0
    """``net=soft_attention`` on images: bottom rows of the image read whole at every step and
    carried in the attended context whatever the weights (6: the pixel env's speed bar)."""
    seq: SequenceFit = SequenceFit()
    """A recurrent network's refit: window length, burn-in, and the glimpse locations'
    REINFORCE weight and discount (``seq.KEY=VALUE``)."""
    obs_keys: str | tuple[str, ...] = "auto"
    """The observation's layout (``fusion`` reads its sensor groups; kerb train sets it)."""
    warm_start: bool = False
    """Refit each round from the previous round's weights instead of fresh ones (a pixel
    network: fewer epochs per round buy the same fit)."""

    def __post_init__(self) -> None:
        common.check_device(self.device)
        if self.expert not in EXPERTS:
            raise ConfigError(f"unknown expert {self.expert!r}; choose one of {', '.join(EXPERTS)}")
        for name in ("expert_grip_scale", "expert_margin_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"{name} must be >= 0 (0: the driver's default), got {value}")
            if value and self.expert != "racingline":
                raise ConfigError(f"{name} sets the racingline expert's line, not {self.expert}'s")
        if self.teacher and self.expert != "pcontroller":
            raise ConfigError(
                f"give a teacher run or a demonstrator, not both (teacher={self.teacher!r}, "
                f"expert={self.expert!r})"
            )
        if self.schedule not in SCHEDULES:
            raise ConfigError(
                f"schedule must be one of {', '.join(SCHEDULES)}, got {self.schedule!r}"
            )
        if self.rounds < 2 or self.round_steps < 1:
            raise ConfigError(
                f"need rounds >= 2 and round_steps >= 1, got {self.rounds}, {self.round_steps}"
            )
        if not isinstance(self.regression, BCConfig):
            raise ConfigError(f"regression must be a BCConfig, got {self.regression!r}")
        if self.regression.seed != REGRESSION.seed:
            raise ConfigError(
                f"regression.seed={self.regression.seed} would be ignored: the refits use the "
                f"agent's seed (set seed={self.regression.seed})"
            )
        if self.schedule != "expert":
            self.mixing  # noqa: B018
        if self.net not in NETS:
            raise ConfigError(f"unknown net {self.net!r}; choose one of {', '.join(NETS)}")
        if not isinstance(self.seq, SequenceFit):
            raise ConfigError(f"seq must be a SequenceFit, got {self.seq!r}")
        self.spec  # noqa: B018

    @property
    def spec(self) -> NetSpec:
        """The regression network's composition."""
        return NetSpec(name=self.net, hidden=self.regression.hidden,
                       activation="relu" if self.net == "mlp" else self.activation,
                       obs_keys=self.obs_keys, rnn_hidden=self.rnn_hidden,
                       glimpse_patch=self.glimpse_patch, glimpse_scales=self.glimpse_scales,
                       glimpse_loc_std=self.glimpse_loc_std,
                       glimpse_start=self.glimpse_start,
                       glimpse_dashboard=self.glimpse_dashboard,
                       glimpse_learn=self.glimpse_learn,
                       attention_coords=self.attention_coords,
                       attention_dashboard=self.attention_dashboard)  # fmt: skip

    @property
    def bc(self) -> BCConfig:
        """The refit's settings: ``regression`` with the agent's ``seed``."""
        return dataclasses.replace(self.regression, seed=self.seed)

    @property
    def mixing(self) -> MixingSchedule:
        return MixingSchedule(self.rounds, self.schedule, self.decay)

    def epsilon(self, round_index: int) -> float:
        """Probability that the demonstrator acts in round ``round_index``."""
        return 1.0 if self.schedule == "expert" else self.mixing(round_index)


@dataclass(frozen=True)
class CloningConfig(DAggerConfig):
    """:class:`DAggerConfig` with the demonstrator driving throughout: behaviour cloning."""

    schedule: str = "expert"
    """``expert``: epsilon stays 1 (see :class:`DAggerConfig`)."""


def expert_source(
    name: str, venv: object, line: Mapping[str, float] | None = None
) -> Callable[[], np.ndarray]:
    """The demonstrator ``name`` driving a kerb vector env: its actions (B, A) in the env's
    action space for the current states (the demonstrator keeps the env's speed limit, 90 km/h
    when the env has none). The P-controller reads the SCR sensors; the traffic driver the
    simulator's state, of a vector env over one track (``tracks_at_once`` 1). ``line``: the
    racing-line driver's settings (:class:`kerb.agents.racing_line.RacingLineConfig` fields)."""
    from kerb.agents.demos import DEFAULT_SPEED_LIMIT_KMH, expert_to_env_actions
    from kerb.agents.experts import PController, PControllerConfig
    from kerb.agents.traffic_expert import TrafficExpert, TrafficExpertConfig

    if name not in EXPERTS:
        raise ConfigError(f"unknown expert {name!r}; choose one of {', '.join(EXPERTS)}")
    task_config = venv.task.config
    if name in ("speedprofile", "racingline"):
        return _speed_profile_source(venv, name, line)
    limit = task_config.speed_limit_kmh
    limit = limit if limit and math.isfinite(limit) else DEFAULT_SPEED_LIMIT_KMH
    if name != "pcontroller":
        if len(venv.tasks) != 1:
            raise ConfigError(f"the {name} expert drives a vector env over one track: set "
                              "env.tracks_at_once=1")  # fmt: skip
        driver = TrafficExpert(TrafficExpertConfig.named(name, limit))
        return lambda: driver.act(venv.task)
    expert = PController(
        PControllerConfig(speed_limit_kmh=limit), track_angles_deg=task_config.track_angles_deg
    )
    pedal = bool(task_config.pedal)

    def actions() -> np.ndarray:
        return expert_to_env_actions(expert.act(venv.scr_sensors()), pedal=pedal)

    return actions


def _speed_profile_source(
    venv: object, name: str = "speedprofile", line: Mapping[str, float] | None = None
) -> Callable[[], np.ndarray]:
    """The map driver ``name`` (speedprofile or racingline) on every track of a kerb vector
    env (its profile rebuilt when a task draws a new track), capped at the env's speed limit if
    it has one."""
    from kerb.agents.demos import expert_to_env_actions
    from kerb.agents.speed_profile import map_driver

    task_config = venv.task.config
    limit = task_config.speed_limit_kmh
    pedal = bool(task_config.pedal)
    # The drivers (stateless) of the tracks driven now and of the last PLANNED_TRACKS before
    # them, by identity: a track_pool track, loaded once and shared, comes back, and its plan
    # (seconds of work for a long circuit's racing line) is reused.
    planned: OrderedDict[int, Any] = OrderedDict()
    keep = PLANNED_TRACKS + len(venv.tasks)

    def driver_on(task: Any) -> Any:
        track = task.world.track
        driver = planned.get(id(track))
        if driver is None or driver.track is not track:
            driver = map_driver(name, track, task.car_params, limit or None, **(line or {}))
            planned[id(track)] = driver
            while len(planned) > keep:
                planned.popitem(last=False)
        planned.move_to_end(id(track))
        return driver

    def actions() -> np.ndarray:
        rows = [driver_on(task).act(task.world.sensors[task.ego]) for task in venv.tasks]
        return expert_to_env_actions(np.concatenate(rows), pedal=pedal)

    return actions


class DAggerAgent:
    """DAgger / behaviour cloning on B sub-environments (see the module docstring)."""

    algo: ClassVar[str] = "dagger"
    discrete: ClassVar[bool] = False

    def __init__(
        self,
        obs_space: gym.Space,
        action_space: gym.Space,
        config: DAggerConfig | None = None,
        num_envs: int = 1,
    ) -> None:
        self.config = cfg = config or DAggerConfig()
        if not isinstance(obs_space, gym.spaces.Box) or not isinstance(
            action_space, gym.spaces.Box
        ):
            raise ConfigError(
                f"{self.algo} needs Box observations and actions, got {obs_space} and "
                f"{action_space}"
            )
        self.device = common.resolve_device(cfg.device)
        """Where the network acts and is refit (the config's ``device`` resolved)."""
        self.num_envs = int(num_envs)
        self.obs_shape = tuple(obs_space.shape)
        self.low = np.asarray(action_space.low, dtype=np.float32)
        self.high = np.asarray(action_space.high, dtype=np.float32)
        self.obs_dtype = np.dtype(obs_space.dtype)
        self.rng, _ = rng.make_generators(cfg.seed)
        self.model = self._fresh_model()
        self.model.to(self.device)
        self.recurrent = cfg.spec.recurrent
        """A recurrent network acts from one state per sub-environment and is refit by
        windows."""
        self.acting: RecurrentActing | None = None
        if self.recurrent:
            self.acting = RecurrentActing(self.model.initial_state, self.model.state_size,
                                          self.num_envs)  # fmt: skip
        self.last_attention: dict[str, np.ndarray] = {}
        """What the last ``act`` of a recurrent network attended to
        (:data:`~kerb.agents.acting.ATTENTION_KEYS`)."""
        self._episode_starts = np.ones(self.num_envs, dtype=np.bool_)
        """Which sub-environments' next labelled observation begins an episode."""
        self.labels = DAggerAggregate(self.obs_shape, int(self.low.shape[0]), self.obs_dtype)
        self._expert: Callable[[], np.ndarray] | None = None
        self.env_steps = 0
        """Transitions observed (summed over sub-environments)."""
        self.round = 0
        """The current round (== ``rounds`` once training is complete)."""
        self.refits = 0
        self._round_expert = 0
        self._round_steps = 0

    def _fresh_model(self) -> torch.nn.Module:
        """The regression network with its seeded initial weights."""
        cfg = self.config
        with common.seeded_init(cfg.seed):
            return build_actor(cfg.spec, self.obs_shape, self.low, self.high)

    def bind_expert(self, expert_actions: Callable[[], np.ndarray]) -> None:
        """The demonstrator's actions (B, A) in env units for the sub-environments' current
        states (the training loop binds the P-controller on the vector env's SCR sensors)."""
        self._expert = expert_actions

    @property
    def epsilon(self) -> float:
        return self.config.epsilon(min(self.round, self.config.rounds - 1))

    def start_episodes(self, starts: np.ndarray) -> None:
        """Mark the sub-environments (B,) bool whose next observation begins an episode: a
        recurrent network (and a recurrent teacher) starts them from the zero state; a batch of
        another size gets a fresh acting state (evaluation acts on batches of one)."""
        starts = np.asarray(starts, dtype=np.bool_).reshape(-1)
        self._start_teacher(starts)
        if self.acting is not None:
            self.acting.start_episodes(starts)
        if starts.shape == self._episode_starts.shape:
            self._episode_starts |= starts

    def _start_teacher(self, starts: np.ndarray) -> None:
        start = getattr(self._expert, "start_episodes", None)
        if start is not None:
            start(starts)

    def act(self, obs: np.ndarray, *, explore: bool) -> np.ndarray:
        """The network's actions; while training (``explore``), each sub-environment's action is
        the demonstrator's with probability epsilon, and its state gets the expert label."""
        model = self._predict(obs)
        if not explore:
            return model
        if self._expert is None:
            raise ConfigError(f"{self.algo} needs a demonstrator: train with --expert pcontroller")
        expert = np.asarray(self._expert(), dtype=np.float32)
        if expert.shape != model.shape:
            raise ValueError(f"expert actions {expert.shape}, the policy's {model.shape}")
        actions, used = mixed_actions(expert, model, self.epsilon, self.rng)
        starts = self._episode_starts if len(obs) == self.num_envs else None
        self.labels.append(np.asarray(obs), np.clip(expert, self.low, self.high), self.round,
                           starts)  # fmt: skip
        self._episode_starts = np.zeros(self.num_envs, dtype=np.bool_)
        self._round_expert += int(used.sum())
        return actions.astype(np.float32)

    def _predict(self, obs: np.ndarray) -> np.ndarray:
        """The network's actions (B, A) for observations (B, ...): a recurrent network steps
        from each sub-environment's state (glimpses at the mean location) and keeps
        ``last_attention``."""
        if self.acting is None:
            return predict_actions(self.model, obs)
        core = self.model.core
        if hasattr(core, "set_stochastic"):
            core.set_stochastic(False)
        b = len(obs)
        state_in = self.acting.begin_step(b)
        x = torch.as_tensor(np.asarray(obs), device=self.device).unsqueeze(0)
        self.model.eval()
        with torch.no_grad():
            out, self.acting.state, info = self.model(
                x, state_in, torch.zeros(1, b, dtype=torch.bool, device=self.device)
            )
        self.last_attention = {k: info[k][0].cpu().numpy() for k in ATTENTION_KEYS if k in info}
        return out[0].cpu().numpy().astype(np.float32)

    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        """Count the transitions of the round (the labels were taken in ``act``)."""
        ended = np.asarray(terminated) | np.asarray(truncated)
        self._start_teacher(ended)
        if self.acting is not None:
            self.acting.mark_done(terminated, truncated)
        if ended.shape == self._episode_starts.shape:
            self._episode_starts |= ended
        b = len(obs)
        self.env_steps += b
        self._round_steps += b

    def update(self) -> dict[str, float]:
        """At the end of a round: refit the network on every label; metrics of the round."""
        cfg = self.config
        if self.round >= cfg.rounds or self._round_steps < cfg.round_steps:
            return {}
        obs, labels = self.labels.as_arrays()
        if self.recurrent:
            model, history = train_sequence_regression(
                obs, labels, self.labels.starts, self.num_envs, self._refit_start(), cfg.bc,
                cfg.seq, device=self.device,
            )  # fmt: skip
        else:
            start = None if cfg.net == "mlp" and not cfg.warm_start else self._refit_start()
            model, history = train_regression(
                obs, labels, cfg.bc, self.low, self.high, device=self.device, init_model=start
            )
        self.model.load_state_dict(model.state_dict())
        metrics = {
            "charts/epsilon": self.epsilon,
            "charts/expert_share": self._round_expert / max(self._round_steps, 1),
            "charts/labels": float(len(self.labels)),
            "charts/round": float(self.round),
            "losses/bc_train": float(history.train_loss[history.best_epoch]),
            "losses/bc_val": float(history.best_val_loss),
            "charts/updates": float(self.refits + 1),
        }
        self.round += 1
        self.refits += 1
        self._round_expert = 0
        # Transitions past the round's end (a vector step that overshoots it) open the next.
        self._round_steps -= cfg.round_steps
        return metrics

    def _refit_start(self) -> torch.nn.Module:
        """Where a refit starts: the current weights (``warm_start``) or fresh ones."""
        return self.model if self.config.warm_start else self._fresh_model().to(self.device)

    def policy(self) -> torch.nn.Module:
        """The regression network: observations (B, ...) -> actions (B, A) in the box (a
        recurrent one as one decision: (observations, state (B, S)) -> (actions, state), the
        glimpses at the mean location)."""
        if not self.recurrent:
            return self.model
        if hasattr(self.model.core, "set_stochastic"):
            self.model.core.set_stochastic(False)
        return RecurrentPolicy(self.model)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The network, counters and the mixing generator, as flat tensors."""
        state = common.module_state(self.model, "model")
        state["counters"] = torch.tensor(
            [self.env_steps, self.round, self.refits, self._round_expert, self._round_steps],
            dtype=torch.int64,
        )
        state["rng"] = rng.generator_state_tensor(self.rng)
        state["episode_starts"] = torch.from_numpy(self._episode_starts.copy())
        if self.acting is not None:
            state.update(self.acting.state_dict())
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict`; a missing key or a shape mismatch raises ValueError."""
        weights = common.check_module_state(self.model, state, "model")
        common.check_entry_shape(state, "counters", (5,))
        common.check_entry_shape(state, "rng", (6,))
        if self.acting is not None:
            self.acting.check_state_dict(state)
        self.model.load_state_dict(weights)
        if self.acting is not None:
            self.acting.load_state_dict(state)
        # Checkpoints of kerb 0.1 keep no episode starts: every sub-environment starts one.
        starts = state.get("episode_starts")
        self._episode_starts = (np.ones(self.num_envs, dtype=np.bool_) if starts is None
                                else starts.numpy().astype(np.bool_))  # fmt: skip
        c = [int(v) for v in state["counters"]]
        self.env_steps, self.round, self.refits, self._round_expert, self._round_steps = c
        rng.set_generator_state_tensor(self.rng, state["rng"])

    def buffer_state(self) -> dict[str, np.ndarray]:
        """The labels collected so far (observations, expert actions, rounds)."""
        obs, labels = self.labels.as_arrays()
        return {"obs": obs, "labels": labels, "rounds": self.labels.rounds,
                "starts": self.labels.starts}  # fmt: skip

    def load_buffer_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore :meth:`buffer_state`."""
        for key in ("obs", "labels", "rounds"):
            if key not in state:
                raise ValueError(f"label store has no entry {key!r}")
        self.labels = DAggerAggregate(self.obs_shape, int(self.low.shape[0]), self.obs_dtype)
        obs, labels, rounds = state["obs"], state["labels"], state["rounds"]
        starts = state.get("starts")
        for r in np.unique(rounds):
            sel = rounds == r
            self.labels.append(obs[sel], labels[sel], int(r),
                               None if starts is None else starts[sel])  # fmt: skip

    def __repr__(self) -> str:
        n_params = sum(math.prod(p.shape) for p in self.model.parameters())
        return f"{type(self).__name__}(params={n_params}, config={self.config})"


class BCAgent(DAggerAgent):
    """Behaviour cloning: the demonstrator drives every round (``--algo bc``)."""

    algo: ClassVar[str] = "bc"

    def __init__(
        self,
        obs_space: gym.Space,
        action_space: gym.Space,
        config: DAggerConfig | None = None,
        num_envs: int = 1,
    ) -> None:
        super().__init__(obs_space, action_space, config or CloningConfig(), num_envs)
