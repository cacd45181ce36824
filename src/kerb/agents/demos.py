"""Demonstrations on disk: what the P-controller did, step by step, for imitation and IRL.

Format (``"kerb-demos"``, version 1): a directory holding two files.

``meta.json``
    ``{"format": "kerb-demos", "version": 1, "env_id", "env_kwargs", "obs_shape",
    "obs_dtype", "action_shape", "num_steps", "num_episodes", "has_sensors", "source",
    "data_sha256"}``. ``env_kwargs`` are the keywords given to ``gymnasium.make`` on top of
    the id's registered ones; ``source`` says who drove (``{"name": "pcontroller", "config":
    {...}, ...}``); ``data_sha256`` is the SHA-256 of ``data.npz``, so a torn pair of files
    (new data, old meta) is detected.

``data.npz`` (no pickled objects), one row per env step t, T = ``num_steps``:
    ``obs`` (T, *obs_shape) ``obs_dtype``: the observation the env returned before step t;
    ``actions`` (T, *action_shape) float32: the action taken, in the env's action space;
    ``rewards`` (T,) float32: the reward of step t;
    ``episode_starts`` (T,) bool: step t is the first of an episode;
    ``terminated`` / ``truncated`` (T,) bool: step t ended its episode that way;
    ``sensors`` (T, 79) float64, only when ``has_sensors``: the raw SCR sensor row the expert
    acted on at step t.

``data.npz`` is written first and ``meta.json`` last, each atomically.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from kerb.agents.experts import PController, PControllerConfig
from kerb.errors import KerbError
from kerb.fileio import atomic_path, atomic_write_text
from kerb.sim.scr_fields import N_SENSORS

FORMAT = "kerb-demos"
VERSION = 1
META_FILE = "meta.json"
DATA_FILE = "data.npz"
DEFAULT_SPEED_LIMIT_KMH = 90.0
"""Expert speed limit when neither the caller nor the env sets one [km/h]."""

_STEP_ARRAYS = ("obs", "actions", "rewards", "episode_starts", "terminated", "truncated")
_FLAG_ARRAYS = ("episode_starts", "terminated", "truncated")
_META_KEYS = (
    "format",
    "version",
    "env_id",
    "env_kwargs",
    "obs_shape",
    "obs_dtype",
    "action_shape",
    "num_steps",
    "num_episodes",
    "has_sensors",
    "source",
    "data_sha256",
)


class DemoError(KerbError, ValueError):
    """A demonstration directory or dataset that is missing, malformed or not the one expected."""


def expert_to_env_actions(expert_actions: np.ndarray, *, pedal: bool) -> np.ndarray:
    """The expert's [steer, accel, brake] rows (G, 3) in an env's action space, float32.

    ``pedal=False``: unchanged. ``pedal=True``: (G, 2) [steer, accel - brake], which the env
    maps back to throttle = max(pedal, 0) and brake = max(-pedal, 0); exact for the
    P-controller, which never throttles and brakes at once.
    """
    a = np.asarray(expert_actions, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(
            f"expert actions must have shape (G, 3) [steer, accel, brake], got {a.shape}"
        )
    if not pedal:
        return a.astype(np.float32)
    return np.stack([a[:, 0], np.clip(a[:, 1] - a[:, 2], -1.0, 1.0)], axis=1).astype(np.float32)


def _jsonable(value: Any, what: str) -> Any:
    """``value`` after a JSON round trip (tuples become lists), or a DemoError."""
    try:
        return json.loads(json.dumps(value, allow_nan=False))
    except (TypeError, ValueError) as err:
        raise DemoError(f"{what} must be JSON-serialisable: {err}") from None


def _check_steps(arrays: dict[str, np.ndarray], where: str) -> int:
    """The common length T of the per-step arrays; DemoError on a mismatch or a broken episode
    structure (a first step that starts no episode, a step after an episode end that starts
    none)."""
    lengths = {name: (arr.shape[0] if arr.ndim else -1) for name, arr in arrays.items()}
    n = lengths["obs"]
    for name, length in lengths.items():
        if length != n:
            raise DemoError(
                f"{where}: array length mismatch: {name} has {length} steps, obs has {n}"
            )
    for name in ("rewards", *_FLAG_ARRAYS):
        if arrays[name].ndim != 1:
            raise DemoError(f"{where}: {name} must have shape (T,), got {arrays[name].shape}")
    starts = arrays["episode_starts"]
    if n and not starts[0]:
        raise DemoError(f"{where}: the first step must begin an episode (episode_starts[0])")
    ended = (arrays["terminated"] | arrays["truncated"])[:-1]
    orphan = np.flatnonzero(ended & ~starts[1:])
    if orphan.size:
        raise DemoError(
            f"{where}: step {int(orphan[0]) + 1} follows an episode end but does not begin an "
            "episode"
        )
    return int(n)


@dataclass
class DemoDataset:
    """Demonstrated steps (T of them) of one env, with who drove them.

    Arrays are coerced on construction (actions and rewards to float32, flags to bool) and
    checked for equal lengths and a consistent episode structure (:class:`DemoError`).
    """

    obs: np.ndarray
    """Observations (T, *obs_shape) as the env returned them (before each step)."""
    actions: np.ndarray
    """Actions (T, *action_shape) float32 in the env's action space."""
    rewards: np.ndarray
    """Rewards (T,) float32."""
    episode_starts: np.ndarray
    """(T,) bool: the step begins an episode."""
    terminated: np.ndarray
    """(T,) bool: the step ended its episode by termination."""
    truncated: np.ndarray
    """(T,) bool: the step ended its episode by truncation (a time or step limit)."""
    env_id: str
    """Gymnasium id of the env, e.g. ``"kerb/LaneKeeping-v0"``."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Keywords given to ``gymnasium.make`` on top of the id's (JSON values)."""
    source: dict[str, Any] = field(default_factory=dict)
    """Who drove, e.g. ``{"name": "pcontroller", "config": {...}}`` (JSON values)."""
    sensors: np.ndarray | None = None
    """Raw SCR sensor rows (T, 79) float64 the expert acted on, or None."""

    def __post_init__(self) -> None:
        self.obs = np.asarray(self.obs)
        self.actions = np.asarray(self.actions, dtype=np.float32)
        self.rewards = np.asarray(self.rewards, dtype=np.float32)
        for name in _FLAG_ARRAYS:
            setattr(self, name, np.asarray(getattr(self, name), dtype=bool))
        if self.obs.dtype.kind not in "biuf":
            raise DemoError(f"obs must be a numeric or boolean array, got dtype {self.obs.dtype}")
        if self.obs.ndim < 1 or self.actions.ndim < 2:
            raise DemoError(
                f"obs must be (T, ...) and actions (T, A), got {self.obs.shape} and "
                f"{self.actions.shape}"
            )
        arrays = {name: getattr(self, name) for name in _STEP_ARRAYS}
        if self.sensors is not None:
            self.sensors = np.asarray(self.sensors, dtype=np.float64)
            if self.sensors.ndim != 2 or self.sensors.shape[1] != N_SENSORS:
                raise DemoError(f"sensors must be (T, {N_SENSORS}), got {self.sensors.shape}")
            arrays["sensors"] = self.sensors
        _check_steps(arrays, "demo dataset")
        if not isinstance(self.env_id, str) or not self.env_id:
            raise DemoError(f"env_id must be a non-empty string, got {self.env_id!r}")
        self.env_kwargs = _jsonable(dict(self.env_kwargs), "env_kwargs")
        self.source = _jsonable(dict(self.source), "source")

    # --- shape -----------------------------------------------------------------------------

    @property
    def num_steps(self) -> int:
        return int(self.obs.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(np.count_nonzero(self.episode_starts))

    @property
    def obs_shape(self) -> tuple[int, ...]:
        return tuple(int(d) for d in self.obs.shape[1:])

    @property
    def action_shape(self) -> tuple[int, ...]:
        return tuple(int(d) for d in self.actions.shape[1:])

    def __len__(self) -> int:
        return self.num_steps

    # --- episodes --------------------------------------------------------------------------

    def episode_slices(self) -> list[slice]:
        """The steps of each episode, in order, as slices into the arrays."""
        starts = np.flatnonzero(self.episode_starts).tolist()
        return [slice(a, b) for a, b in zip(starts, [*starts[1:], self.num_steps], strict=True)]

    def episode_index(self) -> np.ndarray:
        """Episode number (T,) int64 of every step, 0-based."""
        return np.cumsum(self.episode_starts, dtype=np.int64) - 1

    def select(self, steps: slice) -> DemoDataset:
        """The dataset of a contiguous run of steps that begins an episode (views, no copy)."""
        return DemoDataset(
            obs=self.obs[steps],
            actions=self.actions[steps],
            rewards=self.rewards[steps],
            episode_starts=self.episode_starts[steps],
            terminated=self.terminated[steps],
            truncated=self.truncated[steps],
            env_id=self.env_id,
            env_kwargs=self.env_kwargs,
            source=self.source,
            sensors=None if self.sensors is None else self.sensors[steps],
        )

    def episode(self, i: int) -> DemoDataset:
        """Episode ``i`` (0-based; negative counts from the end) as its own dataset."""
        slices = self.episode_slices()
        if not -len(slices) <= i < len(slices):
            raise IndexError(f"episode {i} out of range: the dataset has {len(slices)}")
        return self.select(slices[i])

    def episodes(self) -> Iterator[DemoDataset]:
        """Every episode, in order, as its own dataset."""
        for s in self.episode_slices():
            yield self.select(s)

    # --- disk ------------------------------------------------------------------------------

    def meta(self, data_sha256: str = "") -> dict[str, Any]:
        """The ``meta.json`` object of this dataset."""
        return {
            "format": FORMAT,
            "version": VERSION,
            "env_id": self.env_id,
            "env_kwargs": self.env_kwargs,
            "obs_shape": list(self.obs_shape),
            "obs_dtype": self.obs.dtype.name,
            "action_shape": list(self.action_shape),
            "num_steps": self.num_steps,
            "num_episodes": self.num_episodes,
            "has_sensors": self.sensors is not None,
            "source": self.source,
            "data_sha256": data_sha256,
        }

    def save(self, path: str | Path) -> Path:
        """Write the dataset to the directory ``path`` (created if needed): ``data.npz`` then
        ``meta.json``, each atomically. Returns the directory."""
        root = Path(path)
        root.mkdir(parents=True, exist_ok=True)
        arrays = {name: getattr(self, name) for name in _STEP_ARRAYS}
        if self.sensors is not None:
            arrays["sensors"] = self.sensors
        with atomic_path(root / DATA_FILE) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **arrays)
            digest = _sha256(tmp)
        atomic_write_text(root / META_FILE, json.dumps(self.meta(digest), indent=2) + "\n")
        return root

    @classmethod
    def load(
        cls,
        path: str | Path,
        *,
        env_id: str | None = None,
        obs_shape: Sequence[int] | None = None,
    ) -> DemoDataset:
        """Read a dataset written by :meth:`save`; :class:`DemoError` names what is wrong
        (missing files, format or version, arrays that disagree with each other or with
        ``meta.json``, or an env id / observation shape other than the expected ones)."""
        root = Path(path)
        meta = _read_meta(root)
        if env_id is not None and meta["env_id"] != env_id:
            raise DemoError(f"{root}: demonstrations of {meta['env_id']!r}, expected {env_id!r}")
        want_obs = [int(d) for d in meta["obs_shape"]]
        if obs_shape is not None and tuple(want_obs) != tuple(int(d) for d in obs_shape):
            raise DemoError(
                f"{root}: observations of shape {tuple(want_obs)}, expected {tuple(obs_shape)}"
            )
        data_path = root / DATA_FILE
        if not data_path.is_file():
            raise DemoError(f"{root}: missing {DATA_FILE}")
        if meta["data_sha256"] and _sha256(data_path) != meta["data_sha256"]:
            raise DemoError(f"{data_path} does not match {META_FILE} (SHA-256 differs)")
        arrays = _read_arrays(data_path, bool(meta["has_sensors"]))
        where = str(data_path)
        expect = {
            "obs": (tuple(want_obs), np.dtype(meta["obs_dtype"])),
            "actions": (tuple(int(d) for d in meta["action_shape"]), np.dtype(np.float32)),
            "rewards": ((), np.dtype(np.float32)),
            "sensors": ((N_SENSORS,), np.dtype(np.float64)),
            **{name: ((), np.dtype(bool)) for name in _FLAG_ARRAYS},
        }
        for name, arr in arrays.items():
            shape, dtype = expect[name]
            if arr.shape[1:] != shape:
                raise DemoError(
                    f"{where}: {name} rows have shape {arr.shape[1:]}, {META_FILE} says {shape}"
                )
            if arr.dtype != dtype:
                raise DemoError(f"{where}: {name} has dtype {arr.dtype}, expected {dtype}")
        n = _check_steps(arrays, where)
        if n != meta["num_steps"]:
            raise DemoError(
                f"{where}: array length mismatch: {n} steps, {META_FILE} says {meta['num_steps']}"
            )
        episodes = int(np.count_nonzero(arrays["episode_starts"]))
        if episodes != meta["num_episodes"]:
            raise DemoError(
                f"{where}: {episodes} episode starts, {META_FILE} says {meta['num_episodes']}"
            )
        return cls(
            **{name: arrays[name] for name in _STEP_ARRAYS},
            env_id=meta["env_id"],
            env_kwargs=meta["env_kwargs"],
            source=meta["source"],
            sensors=arrays.get("sensors"),
        )


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_meta(root: Path) -> dict[str, Any]:
    meta_path = root / META_FILE
    if not root.is_dir():
        raise DemoError(f"{root}: no such demonstrations directory")
    if not meta_path.is_file():
        raise DemoError(f"{root}: missing {META_FILE}")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DemoError(f"{meta_path}: not readable JSON: {err}") from None
    if not isinstance(meta, dict):
        raise DemoError(f"{meta_path}: must hold a JSON object")
    if meta.get("format") != FORMAT:
        raise DemoError(f"{meta_path}: format is {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise DemoError(
            f"{meta_path}: version {meta.get('version')!r} is not supported (this kerb reads "
            f"version {VERSION})"
        )
    missing = [k for k in _META_KEYS if k not in meta]
    if missing:
        raise DemoError(f"{meta_path}: missing key(s) {', '.join(missing)}")
    try:
        np.dtype(meta["obs_dtype"])
        [int(d) for d in meta["obs_shape"]]
        [int(d) for d in meta["action_shape"]]
    except (TypeError, ValueError) as err:
        raise DemoError(
            f"{meta_path}: malformed obs_dtype, obs_shape or action_shape: {err}"
        ) from None
    return meta


def _read_arrays(data_path: Path, has_sensors: bool) -> dict[str, np.ndarray]:
    names = (*_STEP_ARRAYS, "sensors") if has_sensors else _STEP_ARRAYS
    try:
        with np.load(data_path, allow_pickle=False) as npz:
            found = set(npz.files)
            missing = [name for name in names if name not in found]
            if missing:
                raise DemoError(f"{data_path}: missing array(s) {', '.join(missing)}")
            extra = sorted(found - set(names))
            if extra:
                raise DemoError(f"{data_path}: unexpected array(s) {', '.join(extra)}")
            return {name: npz[name] for name in names}
    except DemoError:
        raise
    except (OSError, ValueError, EOFError) as err:
        raise DemoError(f"{data_path}: not a readable npz without pickles: {err}") from None


def concatenate(datasets: Sequence[DemoDataset]) -> DemoDataset:
    """One dataset of the steps of ``datasets`` in order. They must share the env id and
    keywords, observation shape and dtype, action shape, and all or none carry sensors; the
    source is kept when all agree, else ``{"name": "concatenated", "parts": [...]}``."""
    if not datasets:
        raise DemoError("concatenate needs at least one dataset")
    first = datasets[0]
    for i, d in enumerate(datasets[1:], start=1):
        checks = (
            ("env_id", d.env_id, first.env_id),
            ("env_kwargs", d.env_kwargs, first.env_kwargs),
            ("obs_shape", d.obs_shape, first.obs_shape),
            ("obs_dtype", d.obs.dtype, first.obs.dtype),
            ("action_shape", d.action_shape, first.action_shape),
            ("sensors", d.sensors is not None, first.sensors is not None),
        )
        for name, got, want in checks:
            if got != want:
                raise DemoError(f"dataset {i} has {name} {got!r}, dataset 0 has {want!r}")
    sources = [d.source for d in datasets]
    source = first.source
    if any(s != first.source for s in sources):
        source = {"name": "concatenated", "parts": sources}
    sensors = None
    if first.sensors is not None:
        sensors = np.concatenate([np.asarray(d.sensors) for d in datasets])
    return DemoDataset(
        **{name: np.concatenate([getattr(d, name) for d in datasets]) for name in _STEP_ARRAYS},
        env_id=first.env_id,
        env_kwargs=first.env_kwargs,
        source=source,
        sensors=sensors,
    )


def record_expert(
    env_id: str,
    episodes: int,
    seed: int,
    env_kwargs: dict[str, Any] | None = None,
    max_steps: int | None = None,
    speed_limit_kmh: float | None = None,
) -> DemoDataset:
    """Drive the P-controller for ``episodes`` episodes of ``gymnasium.make(env_id,
    **env_kwargs)`` and record them.

    Episode k starts from ``reset(seed=seed + k)``. Each step stores the observation the env
    returned, the expert's action on the raw SCR sensors converted to the env's action space
    (:func:`expert_to_env_actions`), the reward, the episode flags and the sensor row. An
    episode ends when the env ends it or after ``max_steps`` steps (then marked truncated).
    The expert's speed limit [km/h] is ``speed_limit_kmh``, else the env's
    ``speed_limit_kmh`` when set, else 90.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1 or None, got {max_steps}")
    kwargs = _jsonable(dict(env_kwargs or {}), "env_kwargs")
    env = gym.make(env_id, **kwargs)
    try:
        base = env.unwrapped
        if not hasattr(base, "scr_sensors") or not hasattr(base, "config"):
            raise ValueError(f"{env_id!r} is not a kerb driving env (no SCR sensors)")
        cfg = base.config
        if cfg.gear == "manual":
            raise ValueError("the P-controller drives the automatic gearbox: use gear='auto'")
        if speed_limit_kmh is None:
            env_limit = cfg.speed_limit_kmh
            ok = env_limit is not None and math.isfinite(env_limit)
            speed_limit_kmh = float(env_limit) if ok else DEFAULT_SPEED_LIMIT_KMH
        expert_cfg = PControllerConfig(speed_limit_kmh=float(speed_limit_kmh))
        expert = PController(expert_cfg, track_angles_deg=cfg.track_angles_deg)
        cols: dict[str, list[Any]] = {name: [] for name in (*_STEP_ARRAYS, "sensors")}
        for k in range(episodes):
            obs, _ = env.reset(seed=int(seed) + k)
            t = 0
            while True:
                sensors = base.scr_sensors()
                action = expert_to_env_actions(expert.act(sensors[None, :]), pedal=cfg.pedal)[0]
                next_obs, reward, terminated, truncated, _ = env.step(action)
                t += 1
                cut = max_steps is not None and t >= max_steps
                cols["obs"].append(obs)
                cols["actions"].append(action)
                cols["rewards"].append(reward)
                cols["episode_starts"].append(t == 1)
                cols["terminated"].append(bool(terminated))
                cols["truncated"].append(bool(truncated) or (cut and not terminated))
                cols["sensors"].append(sensors)
                obs = next_obs
                if terminated or truncated or cut:
                    break
    finally:
        env.close()
    source = {
        "name": "pcontroller",
        "config": dataclasses.asdict(expert_cfg),
        "seed": int(seed),
        "episodes": int(episodes),
        "max_steps": max_steps,
    }
    return DemoDataset(
        obs=np.stack(cols["obs"]),
        actions=np.stack(cols["actions"]),
        rewards=np.asarray(cols["rewards"], dtype=np.float32),
        episode_starts=np.asarray(cols["episode_starts"]),
        terminated=np.asarray(cols["terminated"]),
        truncated=np.asarray(cols["truncated"]),
        env_id=env_id,
        env_kwargs=kwargs,
        source=source,
        sensors=np.stack(cols["sensors"]),
    )
