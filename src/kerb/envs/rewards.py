"""Rewards as weighted sums of named terms; every term is also reported in ``info``."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

V_REF_MPS = 100.0 / 3.6
"""Speed that scales the speed terms [m/s]: 100 km/h along the track is worth 1 per step."""

TERMS: dict[str, str] = {
    "speed_along": "speed along the track axis, v cos(angle) / 100 km/h",
    "lateral_speed": "minus the speed across the track axis, -|v sin(angle)| / 100 km/h",
    "off_centre": "minus speed times distance from the axis, -v |trackPos| / 100 km/h",
    "off_track": "-1 on the step the car leaves the road",
    "backward": "-1 on the step the car is found driving backwards",
    "collision": "-1 on each step the car touches another car",
    "speed_limit": "minus the excess over the speed limit, -max(0, v - limit) / 100 km/h",
    "steer_change": "minus the absolute change of the steering command since the last step",
    "alive": "+1 on every step",
}

DEFAULT_WEIGHTS: dict[str, float] = {
    "speed_along": 1.0,
    "lateral_speed": 1.0,
    "off_centre": 1.0,
    "off_track": 10.0,
    "backward": 10.0,
    "collision": 5.0,
}


@dataclass(frozen=True)
class RewardSpec:
    """Weights of the named reward terms (terms with weight 0 are still reported)."""

    weights: tuple[tuple[str, float], ...]

    @classmethod
    def from_weights(cls, weights: Mapping[str, float] | None = None) -> RewardSpec:
        """Default weights updated with ``weights``; unknown term names are an error."""
        merged = dict(DEFAULT_WEIGHTS)
        for name, w in (weights or {}).items():
            if name not in TERMS:
                raise ValueError(f"unknown reward term {name!r}; terms: {', '.join(TERMS)}")
            w = float(w)
            if not np.isfinite(w):
                raise ValueError(f"reward weight of {name!r} must be finite, got {w}")
            merged[name] = w
        return cls(tuple(merged.items()))

    def compute(
        self,
        speed_mps: np.ndarray,
        angle: np.ndarray,
        track_pos: np.ndarray,
        off_track: np.ndarray,
        backward: np.ndarray,
        collided: np.ndarray,
        steer_change: np.ndarray,
        speed_limit_mps: float | None,
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(total reward (G,), {term: value (G,)}) before weighting for each term in use."""
        terms: dict[str, np.ndarray] = {}
        total = np.zeros(speed_mps.shape, dtype=np.float64)
        for name, w in self.weights:
            if name == "speed_along":
                v = speed_mps * np.cos(angle) / V_REF_MPS
            elif name == "lateral_speed":
                v = -np.abs(speed_mps * np.sin(angle)) / V_REF_MPS
            elif name == "off_centre":
                v = -np.abs(speed_mps) * np.abs(track_pos) / V_REF_MPS
            elif name == "off_track":
                v = -off_track.astype(np.float64)
            elif name == "backward":
                v = -backward.astype(np.float64)
            elif name == "collision":
                v = -collided.astype(np.float64)
            elif name == "speed_limit":
                limit = np.inf if speed_limit_mps is None else speed_limit_mps
                v = -np.maximum(0.0, speed_mps - limit) / V_REF_MPS
            elif name == "steer_change":
                v = -np.abs(steer_change)
            else:
                v = np.ones_like(total)
            terms[name] = v
            if w != 0.0:
                total += w * v
        return total, terms
