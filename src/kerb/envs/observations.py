"""Observation vectors built from SCR sensors: which sensors, in which order, scaled how."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from kerb.sim.scr_fields import MAX_RANGE_M, SIZES, SLICES

# Scale that brings each sensor to about [-1, 1], and the physical range of the raw value.
SCALES: dict[str, float] = {
    "angle": 1.0 / np.pi,
    "curLapTime": 1.0 / 300.0,
    "damage": 1.0 / 10000.0,
    "distFromStart": 1.0 / 5000.0,
    "distRaced": 1.0 / 20000.0,
    "fuel": 1.0 / 100.0,
    "gear": 1.0 / 6.0,
    "lastLapTime": 1.0 / 300.0,
    "opponents": 1.0 / MAX_RANGE_M,
    "racePos": 1.0 / 10.0,
    "rpm": 1.0 / 10000.0,
    "speedX": 1.0 / 300.0,
    "speedY": 1.0 / 300.0,
    "speedZ": 1.0 / 300.0,
    "track": 1.0 / MAX_RANGE_M,
    "trackPos": 1.0,
    "wheelSpinVel": 1.0 / 300.0,
    "z": 1.0,
    "focus": 1.0 / MAX_RANGE_M,
}
RAW_RANGES: dict[str, tuple[float, float]] = {
    "angle": (-np.pi, np.pi),
    "curLapTime": (0.0, 1e5),
    "damage": (0.0, 1e6),
    "distFromStart": (0.0, 1e5),
    "distRaced": (-1e7, 1e7),
    "fuel": (0.0, 200.0),
    "gear": (-1.0, 6.0),
    "lastLapTime": (0.0, 1e5),
    "opponents": (0.0, MAX_RANGE_M),
    "racePos": (1.0, 1000.0),
    "rpm": (0.0, 20000.0),
    "speedX": (-400.0, 400.0),
    "speedY": (-400.0, 400.0),
    "speedZ": (-400.0, 400.0),
    "track": (-1.0, MAX_RANGE_M),
    "trackPos": (-20.0, 20.0),
    "wheelSpinVel": (-1000.0, 1000.0),
    "z": (-10.0, 10.0),
    "focus": (-1.0, MAX_RANGE_M),
}

PRESETS: dict[str, tuple[str, ...]] = {
    # The 29 values of the TORCS RL literature (DDPG on TORCS, gym_torcs).
    "default": ("angle", "track", "trackPos", "speedX", "speedY", "speedZ", "wheelSpinVel", "rpm"),
    # The paper's own input: trackPos, the track edges and speedX.
    "paper": ("trackPos", "track", "speedX"),
    # Default plus the opponents sensor (the traffic task).
    "traffic": (
        "angle",
        "track",
        "trackPos",
        "speedX",
        "speedY",
        "speedZ",
        "wheelSpinVel",
        "rpm",
        "opponents",
    ),  # fmt: skip
    "full": tuple(SLICES),
}


@dataclass(frozen=True)
class ObservationSpec:
    """Sensor columns and scales of an observation vector."""

    keys: tuple[str, ...]
    columns: np.ndarray
    scale: np.ndarray
    low: np.ndarray
    high: np.ndarray

    @classmethod
    def from_keys(cls, keys: str | Sequence[str]) -> ObservationSpec:
        """From a preset (``default``, ``paper``, ``traffic``, ``full``) or sensor names."""
        if isinstance(keys, str):
            if keys not in PRESETS:
                raise ValueError(
                    f"unknown observation preset {keys!r}; presets: {', '.join(PRESETS)}; "
                    "or pass a list of SCR sensor names"
                )
            keys = PRESETS[keys]
        keys = tuple(keys)
        if not keys:
            raise ValueError("observation keys must name at least one SCR sensor")
        unknown = [k for k in keys if k not in SLICES]
        if unknown:
            raise ValueError(
                f"unknown observation key(s) {', '.join(map(repr, unknown))}; "
                f"SCR sensors: {', '.join(SLICES)}"
            )
        if len(set(keys)) != len(keys):
            raise ValueError(f"observation keys repeat a sensor: {keys}")
        cols, scale, low, high = [], [], [], []
        for k in keys:
            sl = SLICES[k]
            cols.extend(range(sl.start, sl.stop))
            lo, hi = RAW_RANGES[k]
            scale.extend([SCALES[k]] * SIZES[k])
            low.extend([lo * SCALES[k]] * SIZES[k])
            high.extend([hi * SCALES[k]] * SIZES[k])
        return cls(
            keys,
            np.asarray(cols, dtype=np.int64),
            np.asarray(scale, dtype=np.float64),
            np.asarray(low, dtype=np.float32),
            np.asarray(high, dtype=np.float32),
        )

    @property
    def size(self) -> int:
        return int(self.columns.shape[0])

    def build(self, sensors: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Scaled observations (G, size) float32 from sensor rows (G, 79), written into ``out``."""
        np.multiply(sensors[:, self.columns], self.scale, out=out, casting="unsafe")
        np.clip(out, self.low, self.high, out=out)
        return out

    def build_rows(self, sensors: np.ndarray, rows: np.ndarray, out: np.ndarray) -> np.ndarray:
        """:meth:`build` of the sensor rows ``rows`` (G,) of ``sensors`` (N, 79), without
        copying them out first (one compiled pass; the same values)."""
        _gather_scaled(sensors, rows, self.columns, self.scale, self.low, self.high, out)
        return out


@njit(cache=True)
def _gather_scaled(
    sensors: np.ndarray,
    rows: np.ndarray,
    columns: np.ndarray,
    scale: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    out: np.ndarray,
) -> None:
    for g in range(rows.shape[0]):
        row = rows[g]
        for j in range(columns.shape[0]):
            v = np.float32(sensors[row, columns[j]] * scale[j])
            out[g, j] = min(max(v, low[j]), high[j])
