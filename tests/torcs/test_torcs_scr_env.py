"""kerb's own SCR client env (kerb/TorcsSCR-v0) driving real TORCS through the bridge."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import kerb  # noqa: F401  (registers kerb/TorcsSCR-v0)
from kerb.agents.demos import expert_to_env_actions
from kerb.agents.experts import PController, PControllerConfig
from kerb.sim.scr_fields import COL
from kerb.torcs import bridge

pytestmark = pytest.mark.usefixtures("torcs_install", "no_leftover_torcs")


def test_the_expert_laps_g_track_1_in_real_torcs_through_kerbs_client(port_base: int) -> None:
    expert = PController(PControllerConfig(speed_limit_kmh=90.0))
    race = bridge.HeadlessRace("g-track-1", laps=2, port=port_base, races=2, idle_exit_s=30.0)
    with race:
        env = gym.make("kerb/TorcsSCR-v0", port=port_base, connect_timeout_s=30.0,
                       reply_timeout_s=10.0, max_laps=1, max_steps=9000, pedal=True,
                       disable_env_checker=True)  # fmt: skip
        try:
            obs, _ = env.reset(seed=0)
            base = env.unwrapped
            steps, off, speeds = 0, 0, []
            terminated = truncated = False
            info: dict = {}
            while not (terminated or truncated):
                row = base.scr_sensors()
                action = expert_to_env_actions(expert.act(row[None]), pedal=True)[0]
                obs, _, terminated, truncated, info = env.step(action)
                row = base.scr_sensors()
                off += abs(row[COL["trackPos"]]) > 1.0
                speeds.append(row[COL["speedX"]])
                steps += 1
        finally:
            env.close()
    # One lap of 2057.6 m plus the 100 m from the grid to the line, at up to 90 km/h: more
    # than 86 s of simulated time (4300 steps of 0.02 s); never off the road.
    assert info.get("laps", 0) >= 1 and not terminated
    assert steps > 4300 and off == 0
    assert 70.0 < float(np.mean(speeds)) < 95.0
