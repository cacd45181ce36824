"""The driving task over a batched world: actions in, observations, rewards and episode ends out.

One :class:`DrivingTask` serves both the single Gymnasium env (one group) and the natively
batched vector env (one group per sub-environment): the logic lives here once.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from kerb.envs.observations import ObservationSpec
from kerb.envs.rewards import BASE_WEIGHTS, TERMS, RewardSpec
from kerb.envs.step_kernel import first_bad_action, task_outcome
from kerb.sim import car as car_model
from kerb.sim import render as sim_render
from kerb.sim import traffic
from kerb.sim.layouts import DEFAULT_TRACK, PROCEDURAL_SIZE_M
from kerb.sim.scr_fields import COL
from kerb.sim.torcs_car import KERB_CAR, resolve_car
from kerb.sim.track import Track
from kerb.sim.world import World, WorldConfig

GRIDS = ("two_columns", "single_file")
"""Start layouts of a group with several learnt cars (``TaskConfig.grid``)."""


@dataclass(frozen=True)
class TaskConfig:
    """Options of the kerb driving environments (each is also a keyword of ``gymnasium.make``)."""

    track: str = DEFAULT_TRACK
    """Built-in layout, ``"random"`` (procedural, from the reset seed), TORCS name or XML path."""
    obs_keys: str | tuple[str, ...] = "default"
    """Observation preset (default, paper, traffic, full) or a tuple of SCR sensor names."""
    reward: str = "lane_keeping"
    """The reward weights ``reward_weights`` overrides: ``lane_keeping`` (speed along the
    axis against sliding and leaving the centre) or ``racing`` (progress per unit time only,
    penalties for leaving the road and collisions; :data:`kerb.envs.rewards.BASE_WEIGHTS`)."""
    reward_weights: tuple[tuple[str, float], ...] = ()
    """Overrides of the ``reward`` set's weights, as (term, weight) pairs or a mapping."""
    pedal: bool = False
    """One pedal axis instead of accel and brake: actions [steer, pedal] with pedal in [-1, 1],
    throttle = max(pedal, 0), brake = max(-pedal, 0) (throttle and brake never together)."""
    gear: str = "auto"
    """``"auto"`` gearbox, or ``"manual"``: a fourth action component picks the gear (-1..6)."""
    start: str = "random"
    """``"random"``: a random point of the track each episode; ``"start_line"``: s = 0."""
    initial_speed_kmh: float = 0.0
    """Speed at the start of an episode [km/h] (random starts draw up to this value)."""
    max_steps: int = 15000
    """Truncate after this many steps (300 s at 50 Hz)."""
    max_laps: int | None = 3
    """Truncate when the car completes this many laps (None: no lap limit)."""
    no_progress_steps: int = 250
    """Truncate when the car gains less than ``min_progress_m`` of track in this many steps."""
    min_progress_m: float = 2.0
    """Progress that resets the no-progress counter [m]."""
    terminate_off_track: bool = True
    """Terminate when |trackPos| > 1 (the car leaves the road)."""
    backward_speed_kmh: float = 5.0
    """Terminate when the speed along the track is below minus this [km/h] (driving backwards)."""
    speed_limit_kmh: float | None = None
    """Speed limit for the ``speed_limit`` reward term and the expert [km/h]."""
    noisy: bool = False
    """TORCS ``-noisy`` sensor noise."""
    flicker_p: float = 0.0
    """Probability that an observation is blanked (all zeros), as DRQN's Flickering Pong."""
    pixels: bool = False
    """Observations are egocentric bird's-eye images (H, W, 3) uint8 instead of sensor vectors."""
    image_size: int = 64
    """Height and width of pixel observations [px]."""
    speed_bar: bool = False
    """Draw the ego car's speed into pixel observations, as Gym's CarRacing shows its own: the
    bottom ``SPEED_BAR_PX`` rows are white from the left over speed / ``SPEED_BAR_FULL_KMH`` of
    the width, black after (a single image shows no speed otherwise)."""
    num_opponents: int = 0
    """Scripted opponent cars sharing the track (the traffic task)."""
    learnt_cars: int = 1
    """Cars per group driven by the agent (the first ones of each group; every one is a
    sub-environment); the ``num_opponents`` after them are scripted."""
    opponent_speed_kmh: tuple[float, float] = (60.0, 140.0)
    """Range of the opponents' target speeds, each drawn uniformly in it per spawn [km/h]."""
    terminate_on_collision: bool = False
    """Terminate when the ego car touches another car."""
    terminate_on_stall: bool = False
    """End an episode as terminated, not truncated, when the car gains less than
    ``min_progress_m`` in ``no_progress_steps`` steps (the ``stalled`` reward term marks that
    step): standing or crawling is then a failure, as leaving the road is."""
    grid: str = "two_columns"
    """Start layout of a group with several learnt cars: ``two_columns`` (staggered in the
    lanes at +-W/4, GRID_GAP apart in each) or ``single_file`` (on the centre line, GRID_GAP
    apart)."""
    new_track_every: int = 0
    """With ``track="random"`` in a vector env: draw a new procedural track every this many
    vector steps, ending the running episodes as truncated (0: one track per seeded reset)."""
    tracks_at_once: int = 1
    """With ``track="random"`` in a vector env: this many procedural tracks driven at once,
    each by an equal share of the sub-environments (with ``new_track_every`` their redraws
    are staggered), so a wide batch sees several tracks per update."""
    track_width_m: tuple[float, float] = (12.0, 12.0)
    """With ``track="random"``: the width of each procedural track is drawn uniformly in this
    range, from the track's own seed (the same track always has the same width) [m]."""
    track_size_m: tuple[float, float] = PROCEDURAL_SIZE_M
    """With ``track="random"``: the size of each procedural circuit (how far its polygon's
    corners lie from its centre) is drawn uniformly in this range, from the track's own seed
    [m]. Larger circuits have longer straights: at 250-450 m (the generator's own draw)
    they are 120-280 m long, while g-track-1 has two of 350-410 m."""
    track_pool: tuple[str, ...] = ()
    """With ``track="random"``: named tracks (built-in layouts, TORCS track names or XML paths)
    drawn among the procedural circuits: each draw is one of them, chosen uniformly, with
    probability ``track_pool_share``, else a procedural circuit, both decided by the draw's
    own track seed (so a seed always gives the same track)."""
    track_pool_share: float = 0.5
    """With ``track_pool``: the probability that a draw is a pool track, in (0, 1]."""
    render_view: str = "chase"
    """``render()`` frames: ``"chase"`` (a camera following the ego car) or ``"scene"`` (the
    whole track from above with every car and the ego's trail)."""
    track_angles_deg: tuple[float, ...] | None = None
    """Rangefinder angles [deg, SCR convention]; None: -90..90 every 10 degrees."""
    car: str = KERB_CAR
    """The car model: ``"kerb"`` (kerb's own, :class:`kerb.sim.car.CarParams` defaults), or a
    TORCS car read from its XML (:func:`kerb.sim.torcs_car.car_params_from_torcs_xml`): the
    name of an installed one (``"car1-stock1"``, the SCR car) or a path."""

    @classmethod
    def implied(cls, values: Mapping[str, Any]) -> dict[str, tuple[Any, str]]:
        """Settings the others force (see :func:`kerb.typed_config.build`): a fixed track is
        never redrawn."""
        forced: dict[str, tuple[Any, str]] = {}
        if values.get("track") != "random" and values.get("new_track_every"):
            forced["new_track_every"] = (0, f"track={values.get('track')!r} is not redrawn")
        if values.get("track") != "random" and (values.get("tracks_at_once") or 1) > 1:
            forced["tracks_at_once"] = (1, f"track={values.get('track')!r} is one track")
        if values.get("track") != "random" and values.get("track_pool"):
            forced["track_pool"] = ((), f"track={values.get('track')!r} is one track")
        for key, default in (("track_width_m", (12.0, 12.0)), ("track_size_m", PROCEDURAL_SIZE_M)):
            given = values.get(key)
            if values.get("track") != "random" and given is not None and tuple(given) != default:
                forced[key] = (default, f"track={values.get('track')!r} has its own")
        return forced

    def __post_init__(self) -> None:
        if self.reward not in BASE_WEIGHTS:
            raise ValueError(
                f"unknown reward {self.reward!r}; choose one of {', '.join(BASE_WEIGHTS)}"
            )
        if self.gear not in ("auto", "manual"):
            raise ValueError(f"gear must be 'auto' or 'manual', got {self.gear!r}")
        if self.render_view not in ("chase", "scene"):
            raise ValueError(f"render_view must be 'chase' or 'scene', got {self.render_view!r}")
        if self.start not in ("random", "start_line"):
            raise ValueError(f"start must be 'random' or 'start_line', got {self.start!r}")
        if self.grid not in GRIDS:
            raise ValueError(f"grid must be one of {', '.join(GRIDS)}, got {self.grid!r}")
        if not 0.0 <= self.flicker_p < 1.0:
            raise ValueError(f"flicker_p must be in [0, 1), got {self.flicker_p}")
        if self.new_track_every < 0:
            raise ValueError(f"new_track_every must be >= 0, got {self.new_track_every}")
        if self.new_track_every and self.track != "random":
            raise ValueError("new_track_every needs track='random' (procedural tracks)")
        if self.tracks_at_once < 1:
            raise ValueError(f"tracks_at_once must be >= 1, got {self.tracks_at_once}")
        if self.tracks_at_once > 1 and self.track != "random":
            raise ValueError("tracks_at_once > 1 needs track='random' (procedural tracks)")
        low, high = (float(w) for w in self.track_width_m)
        if not (math.isfinite(low) and math.isfinite(high) and 0.0 < low <= high):
            raise ValueError(f"track_width_m must be [low, high] with 0 < low <= high, got "
                             f"{self.track_width_m}")  # fmt: skip
        low, high = (float(v) for v in self.track_size_m)
        if not (math.isfinite(low) and math.isfinite(high) and 100.0 <= low <= high <= 2000.0):
            raise ValueError(f"track_size_m must be [low, high] with 100 <= low <= high <= 2000, "
                             f"got {self.track_size_m}")  # fmt: skip
        self._check_track_pool()
        if self.no_progress_steps < 1:
            raise ValueError(f"no_progress_steps must be >= 1, got {self.no_progress_steps}")
        if not self.min_progress_m >= 0:
            raise ValueError(f"min_progress_m must be >= 0, got {self.min_progress_m}")
        if not self.backward_speed_kmh >= 0:
            raise ValueError(f"backward_speed_kmh must be >= 0, got {self.backward_speed_kmh}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.max_laps is not None and self.max_laps < 1:
            raise ValueError(f"max_laps must be >= 1 or None, got {self.max_laps}")
        if self.num_opponents < 0 or self.num_opponents > 31:
            raise ValueError(f"num_opponents must be in 0..31, got {self.num_opponents}")
        if self.learnt_cars < 1 or self.learnt_cars + self.num_opponents > 32:
            raise ValueError(
                f"learnt_cars must be >= 1 with learnt_cars + num_opponents <= 32, got "
                f"{self.learnt_cars} + {self.num_opponents}"
            )
        lo_hi = tuple(self.opponent_speed_kmh)
        if len(lo_hi) != 2 or not 0.0 < lo_hi[0] <= lo_hi[1] < 400.0:
            raise ValueError(
                f"opponent_speed_kmh must be [low, high] with 0 < low <= high < 400, "
                f"got {self.opponent_speed_kmh}"
            )
        if self.speed_bar and not self.pixels:
            raise ValueError("speed_bar draws into pixel observations: it needs pixels=True")
        if not 16 <= self.image_size <= 256:
            raise ValueError(f"image_size must be in 16..256 px, got {self.image_size}")
        if self.initial_speed_kmh < 0 or self.initial_speed_kmh > 250:
            raise ValueError(f"initial_speed_kmh must be in [0, 250], got {self.initial_speed_kmh}")
        if self.speed_limit_kmh is not None and self.speed_limit_kmh <= 0:
            raise ValueError(f"speed_limit_kmh must be > 0, got {self.speed_limit_kmh}")
        if not isinstance(self.track, str):
            raise ValueError(f"track must be a name or a path string, got {self.track!r}")
        if not isinstance(self.car, str) or not self.car:
            raise ValueError(f"car must be 'kerb', a TORCS car name or a path, got {self.car!r}")

    def _check_track_pool(self) -> None:
        """ValueError unless ``track_pool`` names loadable tracks (and needs procedural draws)
        and ``track_pool_share`` is in (0, 1]."""
        if not self.track_pool:
            return
        if self.track != "random":
            raise ValueError("track_pool needs track='random' (it is drawn among the circuits)")
        if isinstance(self.track_pool, str) or not all(
            isinstance(n, str) and n for n in self.track_pool
        ):
            raise ValueError(f"track_pool must be a list of track names, got {self.track_pool!r}")
        if not 0.0 < float(self.track_pool_share) <= 1.0:
            raise ValueError(f"track_pool_share must be in (0, 1], got {self.track_pool_share}")
        for name in self.track_pool:
            if name == "random" or name.startswith("random:"):
                raise ValueError(f"track_pool holds named tracks, got {name!r}")
            try:
                Track.load(name)
            except ValueError as err:
                raise ValueError(f"track_pool: {err}") from None

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> TaskConfig:
        """A config from env keywords, with clear errors for unknown or malformed ones."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(kwargs) - names)
        if unknown:
            raise TypeError(
                f"unknown kerb env option(s) {', '.join(unknown)}; "
                f"options: {', '.join(sorted(names))}"
            )
        for key in ("track", "car"):
            if key in kwargs and kwargs[key] is not None:
                kwargs[key] = str(kwargs[key])
        if isinstance(kwargs.get("reward_weights"), Mapping):
            kwargs["reward_weights"] = tuple(kwargs["reward_weights"].items())
        if isinstance(kwargs.get("obs_keys"), Sequence) and not isinstance(
            kwargs.get("obs_keys"), str
        ):
            kwargs["obs_keys"] = tuple(kwargs["obs_keys"])
        pool = kwargs.get("track_pool")
        if isinstance(pool, Sequence) and not isinstance(pool, str):
            kwargs["track_pool"] = tuple(str(name) for name in pool)
        if kwargs.get("track_angles_deg") is not None:
            kwargs["track_angles_deg"] = tuple(float(a) for a in kwargs["track_angles_deg"])
        return cls(**kwargs)

    def with_overrides(self, **kwargs: Any) -> TaskConfig:
        return replace(self, **kwargs)


@dataclass
class StepResult:
    """What one task step returns for every group."""

    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    terms: dict[str, np.ndarray] = field(default_factory=dict)


TRAIN_ONLY_OPTIONS = frozenset(
    {
        "new_track_every",
        "tracks_at_once",
        "track_width_m",
        "track_size_m",
        "track_pool",
        "track_pool_share",
        "initial_speed_kmh",
    }
)
"""Options that shape training only: an evaluation on a fixed track drops them (a held-out
track is never redrawn, has its own width and size, and every judged episode starts at
rest)."""
WIDTH_STREAM = 7
"""Second key of the generator that draws a procedural track's width from its seed."""
SIZE_STREAM = 8
"""Second key of the generator that draws a procedural track's size from its seed."""
POOL_STREAM = 9
"""Second key of the generator that decides whether a draw is a pool track, and which."""

GRID_GAP = 16.0
"""Distance along s between grid rows of a group with several learnt cars [m]."""
RESPAWN_CLEAR = 40.0
"""A learnt car restarting alone is put where no car of its group is within this [m]."""


class DrivingTask:
    """The lane-keeping / traffic task for ``num_envs`` independent groups of one world."""

    def __init__(self, config: TaskConfig, num_envs: int = 1, seed: int | None = None) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.config = config
        self.num_envs = num_envs
        self.obs_spec = ObservationSpec.from_keys(config.obs_keys)
        self.reward_spec = RewardSpec.from_weights(dict(config.reward_weights), config.reward)
        self.manual_gear = config.gear == "manual"
        if config.pedal:
            self.action_names = ["steer", "pedal"]
            low, high = [-1.0, -1.0], [1.0, 1.0]
        else:
            self.action_names = ["steer", "accel", "brake"]
            low, high = [-1.0, 0.0, 0.0], [1.0, 1.0, 1.0]
        if self.manual_gear:
            self.action_names.append("gear")
            low.append(-1.0)
            high.append(6.0)
        self.action_dim = len(self.action_names)
        self.action_low = np.array(low, dtype=np.float32)
        self.action_high = np.array(high, dtype=np.float32)
        self.action_low64 = self.action_low.astype(np.float64)
        self.action_high64 = self.action_high.astype(np.float64)
        self.learnt_cars = config.learnt_cars
        if num_envs % self.learnt_cars:
            raise ValueError(
                f"num_envs={num_envs} must be a multiple of learnt_cars={self.learnt_cars} "
                "(every learnt car is a sub-environment)"
            )
        self.num_groups = num_envs // self.learnt_cars
        self.cars_per_group = self.learnt_cars + config.num_opponents
        self.traffic_config = traffic.TrafficConfig(
            num_opponents=config.num_opponents,
            speed_min_kmh=float(config.opponent_speed_kmh[0]),
            speed_max_kmh=float(config.opponent_speed_kmh[1]),
        )
        self.ego = (
            np.arange(self.num_groups, dtype=np.int64)[:, None] * self.cars_per_group
            + np.arange(self.learnt_cars)[None, :]
        ).ravel()
        """The learnt cars' rows in the world, one per sub-environment (group-major)."""
        self.ego_view = sim_render.EgoView(height_px=config.image_size, width_px=config.image_size)
        self.car_params = resolve_car(config.car)
        """The car model of every car in the world (``TaskConfig.car``)."""
        self.rng = np.random.default_rng(seed)
        self.track = self._load_track(seed)
        self.world = self._make_world()
        g = num_envs
        self.steps = np.zeros(g, dtype=np.int64)
        self.no_progress = np.zeros(g, dtype=np.int64)
        self.progress_mark = np.zeros(g)
        self.prev_steer = np.zeros(g)
        self.collisions = np.zeros(g, dtype=np.int64)
        self.terms = np.zeros((g, len(TERMS)))
        self.reward = np.zeros(g)
        self.terminated = np.zeros(g, dtype=np.bool_)
        self.truncated = np.zeros(g, dtype=np.bool_)
        self.reward_weights = self.reward_spec.vector
        self._limits = np.array(
            [
                np.inf if config.speed_limit_kmh is None else config.speed_limit_kmh / 3.6,
                config.backward_speed_kmh / 3.6,
                config.min_progress_m,
                config.no_progress_steps,
                config.max_steps,
                0 if config.max_laps is None else config.max_laps,
            ],
            dtype=np.float64,
        )
        self._flags = np.array(
            [config.terminate_off_track, config.terminate_on_collision, config.terminate_on_stall]
        )
        self.obs_buffer = np.zeros((g, self.obs_spec.size), dtype=np.float32)
        self._clear_opponents()

    # --- set-up -------------------------------------------------------------------------

    def _clear_opponents(self) -> None:
        """Scripted-driver state per world car: target speed [m/s], lane and home lane (-1,
        no lane, for the learnt cars: the scripted drivers see them as cars, not lanes)."""
        n = self.world.num_cars
        self.opponent_target_speed = np.zeros(n)
        self.opponent_lane = np.full(n, -1, dtype=np.int64)
        self.opponent_home_lane = np.full(n, -1, dtype=np.int64)

    def _load_track(self, seed: int | None) -> Track:
        if self.config.track == "random":
            self.track_seed = int(self.rng.integers(2**31)) if seed is None else int(seed)
            named = self.pool_track(self.track_seed)
            if named is not None:
                return Track.load(named)
            return Track.procedural(
                self.track_seed,
                width=self.procedural_width(self.track_seed),
                **self.procedural_size(self.track_seed),
            )
        self.track_seed = -1
        return Track.load(self.config.track)

    def pool_track(self, track_seed: int) -> str | None:
        """The ``track_pool`` track the draw of ``track_seed`` gives, None for a procedural
        circuit (always None without a pool)."""
        pool = self.config.track_pool
        if not pool:
            return None
        draw = np.random.default_rng([track_seed, POOL_STREAM])
        if draw.random() >= float(self.config.track_pool_share):
            return None
        return pool[int(draw.integers(len(pool)))]

    def procedural_width(self, track_seed: int) -> float:
        """The width of the procedural track of ``track_seed`` (``track_width_m``) [m]."""
        low, high = (float(w) for w in self.config.track_width_m)
        if low == high:
            return low
        return float(np.random.default_rng([track_seed, WIDTH_STREAM]).uniform(low, high))

    def procedural_size(self, track_seed: int) -> dict[str, float]:
        """The generator's keywords for the size of the procedural track of ``track_seed``
        (``track_size_m``): none at the default range (the generator draws it, as it always
        has), else ``size`` [m] from the track's seed and a ``max_length`` that admits it."""
        low, high = (float(v) for v in self.config.track_size_m)
        if (low, high) == PROCEDURAL_SIZE_M:
            return {}
        size = (
            low
            if low == high
            else float(np.random.default_rng([track_seed, SIZE_STREAM]).uniform(low, high))
        )
        return {"size": size, "max_length": max(4000.0, 10.0 * size)}

    def _make_world(self) -> World:
        angles = self.config.track_angles_deg
        wcfg = WorldConfig(noisy=self.config.noisy, car=self.car_params)
        if angles is not None:
            wcfg = replace(wcfg, track_angles_deg=angles)
        seed = int(self.rng.integers(2**63))
        world = World(self.track, self.num_groups, self.cars_per_group, wcfg, seed=seed)
        if self.manual_gear:
            world.auto_gear[self.ego] = 0
        return world

    def reseed(self, seed: int) -> None:
        """Restart the task's random stream from ``seed`` (and redraw a procedural track)."""
        self.rng = np.random.default_rng(seed)
        if self.config.track == "random":
            self.track = self._load_track(seed)
            self.world = self._make_world()
        else:
            self.world.rng = np.random.default_rng(self.rng.integers(2**63))

    def new_track(self) -> None:
        """Draw the next procedural track from the task's stream and rebuild the world on it."""
        self.use_procedural_track(int(self.rng.integers(2**31)))

    def use_procedural_track(self, seed: int) -> None:
        """Rebuild the world on the procedural track of ``seed`` (``track_seed`` names it)."""
        self.track = self._load_track(seed)
        self.world = self._make_world()
        self._clear_opponents()

    # --- episodes -----------------------------------------------------------------------

    def reset_envs(self, envs: np.ndarray) -> None:
        """Start new episodes in the sub-environments ``envs`` (with one learnt car per group,
        the groups; with more, see :meth:`_reset_cars`)."""
        envs = np.asarray(envs, dtype=np.int64)
        if envs.size == 0:
            return
        if self.learnt_cars > 1:
            self._reset_cars(envs)
            return
        cfg = self.config
        n = envs.size
        length = self.track.length
        if cfg.start == "random":
            s = self.rng.uniform(0.0, length, n)
            half = self.track.width_at(s) / 2.0
            t = self.rng.uniform(-0.3, 0.3, n) * half
            yaw = self.rng.uniform(-0.1, 0.1, n)
            speed = self.rng.uniform(0.0, cfg.initial_speed_kmh / 3.6, n)
        else:
            s = np.zeros(n)
            t = np.zeros(n)
            yaw = np.zeros(n)
            speed = np.full(n, cfg.initial_speed_kmh / 3.6)
        ego = self.ego[envs]
        self.world.place(ego, s, t, speed, yaw)
        if cfg.num_opponents:
            self._spawn_opponents(envs, s)
        self.steps[envs] = 0
        self.no_progress[envs] = 0
        self.progress_mark[envs] = 0.0
        self.prev_steer[envs] = 0.0
        self.collisions[envs] = 0
        if cfg.num_opponents:  # the groups' readings with their opponents placed
            self.world.compute_sensors(ego)

    def _reset_cars(self, envs: np.ndarray) -> None:
        """New episodes for learnt cars ``envs`` of groups with several. A group whose every
        learnt car restarts is laid out afresh on a grid: two columns (the lanes, +-W/4)
        GRID_GAP apart along s, or one on the centre line (``grid``), the learnt cars first,
        then the scripted ones, behind the start line (``start="start_line"``) or behind a
        random point; learnt cars start at up to ``initial_speed_kmh``, scripted ones stand.
        A car that restarts alone (its group drives on) is put back at the centre of the
        road where no car of its group is within RESPAWN_CLEAR along s, standing."""
        cfg = self.config
        lc, cpg = self.learnt_cars, self.cars_per_group
        group_of = envs // lc
        groups, counts = np.unique(group_of, return_counts=True)
        whole = groups[counts == lc]
        length = self.track.length
        w = self.world
        if whole.size:
            base = (
                self.rng.uniform(0.0, length, whole.size)
                if cfg.start == "random"
                else np.zeros(whole.size)
            )
            slot = np.arange(cpg)
            if cfg.grid == "single_file":
                ds = -slot * GRID_GAP
                side = np.zeros(cpg)
            else:
                ds = -(slot // 2) * GRID_GAP - (slot % 2) * 0.5 * GRID_GAP
                side = np.where(slot % 2 == 0, 0.5, -0.5)
            s = (base[:, None] + ds[None, :]) % length
            t = side[None, :] * 0.5 * self.track.width_at(s.ravel()).reshape(s.shape)
            speed = np.zeros(s.shape)
            speed[:, :lc] = self.rng.uniform(0.0, cfg.initial_speed_kmh / 3.6, (whole.size, lc))
            cars = (whole[:, None] * cpg + slot[None, :]).ravel()
            w.place(cars, s.ravel(), t.ravel(), speed.ravel())
            if cfg.num_opponents:
                tc = self.traffic_config
                opp = (whole[:, None] * cpg + np.arange(lc, cpg)[None, :]).ravel()
                self.opponent_target_speed[opp] = (
                    self.rng.uniform(tc.speed_min_kmh, tc.speed_max_kmh, opp.size) / 3.6
                )
                lanes = np.where(np.arange(lc, cpg) % 2 == 0, 0, 1)
                self.opponent_lane[opp] = np.tile(lanes, whole.size)
                self.opponent_home_lane[opp] = self.opponent_lane[opp]
        single = envs[np.isin(group_of, whole, invert=True)]
        for e in single:
            g = int(e // lc)
            others = np.delete(np.arange(g * cpg, (g + 1) * cpg), int(self.ego[e] - g * cpg))
            spot = self.rng.uniform(0.0, length)
            for cand in self.rng.uniform(0.0, length, 64):
                gap = np.abs((w.s[others] - cand + 0.5 * length) % length - 0.5 * length)
                if gap.min() >= RESPAWN_CLEAR:
                    spot = float(cand)
                    break
            w.place(self.ego[e : e + 1], np.array([spot]), np.zeros(1), np.zeros(1))
        self.steps[envs] = 0
        self.no_progress[envs] = 0
        self.progress_mark[envs] = w.dist_raced[self.ego[envs]]
        self.prev_steer[envs] = 0.0
        self.collisions[envs] = 0
        w.compute_sensors(self.ego[envs])

    def _spawn_opponents(self, envs: np.ndarray, ego_s: np.ndarray) -> None:
        cpg = self.cars_per_group
        group_start = np.arange(0, (envs.size + 1) * cpg, cpg, dtype=np.int64)
        s, t, speed, lane = traffic.spawn_opponents(
            self.track.table, self.track.length, group_start, ego_s, self.rng,
            self.traffic_config,
        )  # fmt: skip
        idx = (envs[:, None] * cpg + np.arange(1, cpg)[None, :]).ravel()
        opp = np.ones(envs.size * cpg, dtype=bool)
        opp[::cpg] = False
        start = traffic.start_speeds(
            self.track.table, self.track.length, s, t, speed, self.traffic_config
        )
        self.world.place(idx, s[opp], t[opp], start[opp])
        self.opponent_target_speed[idx] = speed[opp]
        self.opponent_lane[idx] = lane[opp]
        self.opponent_home_lane[idx] = lane[opp]

    # --- stepping -----------------------------------------------------------------------

    def check_actions(self, actions: np.ndarray) -> np.ndarray:
        """Actions as float64 (G, action_dim), or a ValueError naming what is wrong."""
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.num_envs, self.action_dim):
            if self.num_envs == 1 and a.shape == (self.action_dim,):
                a = a.reshape(1, -1)
            else:
                raise ValueError(
                    f"actions must have shape ({self.num_envs}, {self.action_dim}) "
                    f"[{', '.join(self.action_names)}], got {a.shape}"
                )
        code, env_i, comp = first_bad_action(a, self.action_low64, self.action_high64)
        if code == 1:
            raise ValueError(f"action contains NaN or inf: {a[env_i].tolist()}")
        if code == 2:
            raise ValueError(
                f"action {self.action_names[comp]} = {a[env_i, comp]} is out of range "
                f"[{self.action_low[comp]}, {self.action_high[comp]}]"
            )
        return a

    def step(self, actions: np.ndarray) -> StepResult:
        """Apply checked actions (G, action_dim) to the ego cars and advance the world."""
        a = actions
        w = self.world
        ego = self.ego
        w.actions[ego, car_model.A_STEER] = a[:, 0]
        if self.config.pedal:
            w.actions[ego, car_model.A_ACCEL] = np.maximum(a[:, 1], 0.0)
            w.actions[ego, car_model.A_BRAKE] = np.maximum(-a[:, 1], 0.0)
        else:
            w.actions[ego, car_model.A_ACCEL] = a[:, 1]
            w.actions[ego, car_model.A_BRAKE] = a[:, 2]
        if self.manual_gear:
            w.actions[ego, car_model.A_GEAR] = np.rint(a[:, -1])
        if self.config.num_opponents:
            self._drive_opponents()
        w.step()
        return self._outcome(a[:, 0])

    def _drive_opponents(self) -> None:
        w = self.world
        st = w.state
        traffic.opponent_actions(
            self.track.table, self.track.length, w.group_start, st[:, car_model.X],
            st[:, car_model.Y], st[:, car_model.YAW], st[:, car_model.VX], w.s, w.t, w.piece,
            self.opponent_target_speed, self.opponent_lane, self.traffic_config, w.actions,
            home_lane=self.opponent_home_lane, learnt=self.learnt_cars,
        )  # fmt: skip

    def _outcome(self, steer: np.ndarray) -> StepResult:
        w = self.world
        task_outcome(
            w.sensors, self.ego, w.collided, w.dist_raced, w.best_laps,
            np.ascontiguousarray(steer, dtype=np.float64), self.prev_steer, self.progress_mark,
            self.no_progress, self.steps, self.collisions, self.reward_weights, self._limits,
            self._flags, self.terms, self.reward, self.terminated, self.truncated,
        )  # fmt: skip
        terms = {name: self.terms[:, j] for j, name in enumerate(TERMS)}
        return StepResult(self.reward, self.terminated, self.truncated, terms)

    # --- observations -------------------------------------------------------------------

    def observe(self) -> np.ndarray:
        """Observations of every group: (G, D) float32 vectors, or (G, H, W, 3) uint8 images."""
        if self.config.pixels:
            obs = self.render_ego()
        else:
            obs = self.obs_spec.build_rows(self.world.sensors, self.ego, self.obs_buffer).copy()
        if self.config.flicker_p > 0.0:
            blank = self.rng.random(self.num_envs) < self.config.flicker_p
            obs[blank] = 0
        return obs

    def render_ego(self) -> np.ndarray:
        """Egocentric bird's-eye images (G, H, W, 3) uint8 of every ego car."""
        w = self.world
        st = w.state
        out = np.zeros(
            (self.num_envs, self.ego_view.height_px, self.ego_view.width_px, 3), np.uint8
        )
        sim_render.render_ego_batch(
            self.track.table, w.piece, st[:, car_model.X], st[:, car_model.Y],
            st[:, car_model.YAW], w.group_start, self.ego, self.ego_view, w.params.length_m,
            w.params.width_m, out,
        )  # fmt: skip
        if self.config.speed_bar:
            draw_speed_bar(out, w.sensors[self.ego, COL["speedX"]])
        return out

    def end_reason(self, env: int, terminated: bool, truncated: bool) -> str:
        """Why group ``env``'s episode ended on the step that returned ``terminated`` /
        ``truncated``: ``off_track``, ``backward``, ``collision``, ``stalled`` (less than
        ``min_progress_m`` in ``no_progress_steps`` steps), ``laps`` (``max_laps`` done),
        ``max_steps``; ``running`` when it did not end. Read before the next reset."""
        if not (terminated or truncated):
            return "running"
        cfg = self.config
        i = int(self.ego[env])
        w = self.world
        row = w.sensors[i]
        v_along = float(row[COL["speedX"]]) / 3.6 * math.cos(float(row[COL["angle"]]))
        if abs(float(row[COL["trackPos"]])) > 1.0 and cfg.terminate_off_track:
            return "off_track"
        if v_along < -cfg.backward_speed_kmh / 3.6:
            return "backward"
        if terminated and cfg.terminate_on_collision and bool(w.collided[i]):
            return "collision"
        if cfg.max_laps is not None and int(w.best_laps[i]) >= cfg.max_laps:
            return "laps"
        if int(self.no_progress[env]) >= cfg.no_progress_steps:
            return "stalled"
        if int(self.steps[env]) >= cfg.max_steps:
            return "max_steps"
        return "truncated"

    def info(self, env: int | None = None) -> dict[str, Any]:
        """Diagnostics per group (arrays over groups, or plain scalars for one group ``env``)."""
        w = self.world
        if env is not None:
            i = int(self.ego[env])
            row = w.sensors[i]
            pos = float(row[COL["trackPos"]])
            return {
                "laps": int(w.best_laps[i]),
                "lap_time_s": float(w.last_lap_time[i]),
                "cur_lap_time_s": float(w.cur_lap_time[i]),
                "dist_raced_m": float(w.dist_raced[i]),
                "dist_from_start_m": float(w.s[i]),
                "track_pos": pos,
                "speed_kmh": float(row[COL["speedX"]]),
                "angle": float(row[COL["angle"]]),
                "off_track": abs(pos) > 1.0,
                "collision": bool(w.collided[i]),
                "collisions": int(self.collisions[env]),
                "damage": float(w.damage[i]),
                "steps": int(self.steps[env]),
            }
        ego = self.ego
        sensors = w.sensors
        track_pos = sensors[ego, COL["trackPos"]]
        return {
            "laps": w.best_laps[ego],
            "lap_time_s": w.last_lap_time[ego],
            "cur_lap_time_s": w.cur_lap_time[ego],
            "dist_raced_m": w.dist_raced[ego],
            "dist_from_start_m": w.s[ego],
            "track_pos": track_pos,
            "speed_kmh": sensors[ego, COL["speedX"]],
            "angle": sensors[ego, COL["angle"]],
            "off_track": np.abs(track_pos) > 1.0,
            "collision": w.collided[ego],
            "collisions": self.collisions.copy(),
            "damage": w.damage[ego],
            "steps": self.steps.copy(),
        }


SPEED_BAR_PX = 6
"""Rows of the speed bar at the bottom of a pixel observation (``speed_bar``). Measured on
20,000 P-controller states of a 64 px view (``benchmarks/speed_bar_rows.py``): a CNN fit to the
demonstrator's pedal reads a 6-row bar (validation error 0.015 against a label variance of
0.158), a 2-row one hardly (0.082)."""
SPEED_BAR_FULL_KMH = 200.0
"""The speed at which the speed bar spans the whole width [km/h]."""


def draw_speed_bar(
    images: np.ndarray,
    speed_kmh: np.ndarray,
    rows: int = SPEED_BAR_PX,
    full_kmh: float = SPEED_BAR_FULL_KMH,
) -> None:
    """Overwrite the bottom ``rows`` rows of ``images`` (B, H, W, 3) uint8: white over the
    first round(W x speed / ``full_kmh``) columns (speed clipped to [0, full]), black over
    the rest."""
    width = images.shape[2]
    speed = np.clip(np.asarray(speed_kmh, dtype=np.float64), 0.0, full_kmh)
    lit = np.rint(speed / full_kmh * width).astype(np.int64)
    mask = np.arange(width)[None, :] < lit[:, None]
    images[:, -rows:] = np.where(mask[:, None, :, None], 255, 0).astype(np.uint8)
