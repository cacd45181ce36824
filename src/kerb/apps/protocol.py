"""The track protocol of every kerb experiment: what a policy trains on, what picks its
checkpoint, and what judges it. The demo, ``kerb reproduce paper`` and the benchmarks read it
from here.

- training: procedural circuits (``track="random"``), a new one every few thousand steps;
- validation: the built-in ``training`` layout, whose evaluations pick the best checkpoint;
- held out: the built-in ``test`` layout and, where TORCS's track data is installed, TORCS's
  g-track-1; never trained or validated on, they only judge the picked policy.
"""

from __future__ import annotations

from typing import Any

from kerb.apps import defaults
from kerb.sim import torcs_xml
from kerb.sim.layouts import HELD_OUT_TRACK

__all__ = ["HELD_OUT_TRACK", "TRAINING_ENV", "VALIDATION_TRACK", "held_out_tracks"]

TRAINING_ENV: dict[str, Any] = defaults.tuned("ddac", "kerb/LaneKeeping-v0").env  # type: ignore[union-attr]
"""The lane-keeping training env of the tuned DDAC default (:mod:`kerb.apps.defaults`): a new
procedural circuit every 2000 vector steps (never a held-out track), one pedal axis, and the
default reward plus a penalty for exceeding 90 km/h. The experiments vary it from here."""
VALIDATION_TRACK = "training"
"""Track of the evaluations during training, which pick the best checkpoint (never a held-out
track: those only judge the picked policy)."""


def held_out_tracks() -> list[str]:
    """The built-in held-out layout, and g-track-1 when TORCS's track data is installed."""
    tracks = [HELD_OUT_TRACK]
    if torcs_xml.find_torcs_track("g-track-1") is not None:
        tracks.append("g-track-1")
    return tracks
