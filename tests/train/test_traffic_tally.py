"""TrafficTally against hand-placed cars: passes and being passed across the lap's seam,
and the time headway to the car ahead in the lane."""

from types import SimpleNamespace

import numpy as np

from kerb.sim import car
from kerb.sim.traffic import TrafficConfig
from kerb.train.traffic_tally import TrafficTally

LENGTH = 1000.0


def _task(s: list[float], t: list[float], v_ego: float) -> SimpleNamespace:
    state = np.zeros((len(s), car.N_STATE))
    state[0, car.VX] = v_ego
    world = SimpleNamespace(s=np.array(s), t=np.array(t), state=state)
    return SimpleNamespace(
        world=world,
        cars_per_group=len(s),
        track=SimpleNamespace(length=LENGTH),
        traffic_config=TrafficConfig(),
    )


def test_passing_and_being_passed_are_counted_across_the_seam() -> None:
    task = _task([990.0, 5.0, 500.0], [0.0, 3.0, 0.0], 20.0)
    tally = TrafficTally(task)
    tally.update()  # car 1 is 15 m ahead (across the start line), car 2 half a lap away
    task.world.s[:] = [8.0, 6.0, 501.0]  # the ego car moved past car 1
    tally.update()
    assert (tally.overtakes, tally.overtaken) == (1, 0)
    task.world.s[:] = [9.0, 12.0, 502.0]  # and car 1 past it again
    tally.update()
    assert (tally.overtakes, tally.overtaken, tally.positions_gained) == (1, 1, 0)
    task.world.s[:] = [9.0, 12.0, 9.5 + LENGTH / 2]  # car 2 flips sign half a lap away: no pass
    tally.update()
    task.world.s[2] = 8.5 + LENGTH / 2
    tally.update()
    assert (tally.overtakes, tally.overtaken) == (1, 1)


def test_headway_counts_only_a_car_ahead_in_the_lane() -> None:
    length = TrafficConfig().car_length
    # 20 m/s; a car 10 m + a car length ahead in the lane: 0.5 s of headway.
    task = _task([100.0, 110.0 + length], [0.0, 1.0], 20.0)
    tally = TrafficTally(task)
    tally.update()
    assert tally.close_steps == 1 and tally.moving_steps == 1
    task.world.t[1] = 3.0  # beside the ego car's lane (more than a car width away)
    tally.update()
    task.world.t[1] = 0.0
    task.world.s[1] = 130.0 + length  # 30 m: 1.5 s
    tally.update()
    assert tally.close_steps == 1 and tally.moving_steps == 3
    assert tally.close_share == 1 / 3
    task.world.state[0, car.VX] = 0.5  # standing: headway undefined, the step not counted
    tally.update()
    assert tally.moving_steps == 3
