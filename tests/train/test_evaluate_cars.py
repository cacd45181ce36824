"""evaluate() of a many-car env: one policy at the wheel of every learnt car at once."""

import numpy as np

from kerb.train.evaluate import evaluate


class Straight:
    """Steers straight ahead at a fixed pedal: on the oval it reaches the first bend and
    leaves the road there."""

    discrete = False
    obs_shape = (65,)

    def __init__(self, pedal: float) -> None:
        self.pedal = pedal

    def act(self, obs: np.ndarray, *, explore: bool) -> np.ndarray:
        out = np.zeros((obs.shape[0], 2), dtype=np.float32)
        out[:, 1] = self.pedal
        return out


KW = {"track": "oval", "pedal": True}


def test_every_car_is_driven_and_reported() -> None:
    res = evaluate(Straight(0.5), "kerb/MultiCar-v0", "oval", env_kwargs=KW, max_steps=3000)
    assert res["cars"] == 8 and len(res["per_car"]) == 8
    assert [r["car"] for r in res["per_car"]] == [f"car_{i}" for i in range(8)]
    assert res["off_track_rate"] == 1.0 and res["cars_lapping"] == 0  # all miss the bend
    assert all(r["terminated"] and r["distance_m"] > 100.0 for r in res["per_car"])
    assert res["mean_speed_kmh"] > 30.0


def test_standing_cars_make_no_progress_and_count_no_contacts_per_km() -> None:
    res = evaluate(Straight(-1.0), "kerb/MultiCar-v0", "oval", env_kwargs=KW, max_steps=3000)
    assert res["laps_mean"] == 0.0 and res["off_track_rate"] == 0.0
    assert all(r["truncated"] for r in res["per_car"])  # ended for lack of progress
    assert res["distance_km"] == 0.0 and res["collision_events_per_km"] is None
