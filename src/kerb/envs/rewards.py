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
    "stalled": "-1 on the step an episode ends for lack of progress (terminate_on_stall)",
}

DEFAULT_WEIGHTS: dict[str, float] = {
    "speed_along": 1.0,
    "lateral_speed": 1.0,
    "off_centre": 1.0,
    "off_track": 10.0,
    "backward": 10.0,
    "collision": 5.0,
}

RACING_WEIGHTS: dict[str, float] = {
    "speed_along": 1.0,
    "off_track": 10.0,
    "backward": 10.0,
    "collision": 5.0,
}
"""Racing: progress per unit time (the speed along the axis, summed over fixed steps, is the
distance gained) with penalties for leaving the road, driving backwards and touching another
car (damage); no pull towards the centre line or against sliding, so the whole width of the
road is the racer's."""

BASE_WEIGHTS: dict[str, dict[str, float]] = {
    "lane_keeping": DEFAULT_WEIGHTS,
    "racing": RACING_WEIGHTS,
}
"""The reward weight sets an env starts from (``TaskConfig.reward``), before its overrides."""


@dataclass(frozen=True)
class RewardSpec:
    """Weights of the named reward terms (terms with weight 0 are still reported)."""

    weights: tuple[tuple[str, float], ...]

    @classmethod
    def from_weights(
        cls, weights: Mapping[str, float] | None = None, base: str = "lane_keeping"
    ) -> RewardSpec:
        """The ``base`` set of :data:`BASE_WEIGHTS` updated with ``weights``; unknown term
        names are an error."""
        if base not in BASE_WEIGHTS:
            raise ValueError(f"unknown reward {base!r}; choose one of {', '.join(BASE_WEIGHTS)}")
        merged = dict(BASE_WEIGHTS[base])
        for name, w in (weights or {}).items():
            if name not in TERMS:
                raise ValueError(f"unknown reward term {name!r}; terms: {', '.join(TERMS)}")
            w = float(w)
            if not np.isfinite(w):
                raise ValueError(f"reward weight of {name!r} must be finite, got {w}")
            merged[name] = w
        return cls(tuple(merged.items()))

    @property
    def vector(self) -> np.ndarray:
        """Weights in the order of :data:`TERMS` (float64), for the step kernel."""
        w = dict(self.weights)
        return np.asarray([w.get(name, 0.0) for name in TERMS], dtype=np.float64)


TERM_INDEX: dict[str, int] = {name: i for i, name in enumerate(TERMS)}
"""Column of each term in the (G, len(TERMS)) array the step kernel fills."""
