"""kerb/TorcsSCR-v0 against kerb's own SCR server: the embedded env's numbers, over UDP."""

import socket
import time

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import kerb  # noqa: F401  (registers the ids)
from kerb.agents.experts import PController, PControllerConfig
from kerb.envs.driving_env import DrivingEnv
from kerb.envs.scr_env import TorcsSCREnv
from kerb.scr.client import SCRConnectionError
from kerb.scr.server import SCRServer
from kerb.sim.scr_fields import GYM_TORCS_TRACK_ANGLES_DEG

TRACK = "oval"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def expert_actions(embedded: DrivingEnv, steps: int) -> list[np.ndarray]:
    """A P-controller's actions on the embedded env, rounded to the 3 decimals SCR sends."""
    expert = PController(PControllerConfig(speed_limit_kmh=80), embedded.config.track_angles_deg)
    embedded.reset(seed=0)
    out = []
    for _ in range(steps):
        a = np.round(expert.act(embedded.scr_sensors()), 3)
        out.append(a)
        embedded.step(a)
    return out


@pytest.mark.parametrize(
    "options",
    [{}, {"obs_keys": "full", "track_angles_deg": GYM_TORCS_TRACK_ANGLES_DEG, "max_steps": 250}],
)
def test_same_numbers_as_the_embedded_env(options: dict) -> None:
    embedded = DrivingEnv(track=TRACK, start="start_line", **options)
    actions = expert_actions(embedded, 300)
    with SCRServer(port=0, track=TRACK, auto_gear=True, countdown_steps=0, grid_m=0.0) as srv:
        env = TorcsSCREnv(port=srv.ports[0], connect_timeout_s=5.0, **options)
        try:
            for _episode in range(2):  # the second reset restarts with meta 1
                obs_e, info_e = embedded.reset(seed=0)
                obs_s, info_s = env.reset(seed=0)
                np.testing.assert_allclose(obs_s, obs_e, rtol=1e-6, atol=1e-7)
                assert info_s["laps"] == info_e["laps"] == 0
                ended = False
                for t, a in enumerate(actions):
                    obs_e, r_e, term_e, trunc_e, info_e = embedded.step(a)
                    obs_s, r_s, term_s, trunc_s, info_s = env.step(a)
                    np.testing.assert_allclose(obs_s, obs_e, rtol=1e-6, atol=1e-7, err_msg=f"{t}")
                    np.testing.assert_allclose(
                        env.scr_sensors(), embedded.scr_sensors(), rtol=1e-6, atol=1e-9
                    )
                    assert r_s == pytest.approx(r_e, rel=1e-5, abs=1e-6)
                    assert (term_s, trunc_s) == (term_e, trunc_e)
                    for k in ("laps", "steps", "off_track", "collision"):
                        assert info_s[k] == info_e[k]
                    for k, v in info_e["reward_terms"].items():
                        assert info_s["reward_terms"][k] == pytest.approx(v, rel=1e-5, abs=1e-6)
                    if term_e or trunc_e:
                        ended = True
                        break
                assert ended == ("max_steps" in options)
                assert info_s["dist_raced_m"] > 50.0
            assert srv.stats["restarts"] == 1
        finally:
            env.close()


def test_gymnasium_env_checker_and_make() -> None:
    with SCRServer(port=0, track=TRACK, auto_gear=True) as srv:
        env = gym.make("kerb/TorcsSCR-v0", port=srv.ports[0], connect_timeout_s=5.0)
        try:
            check_env(env.unwrapped, skip_render_check=True)
            obs, _ = env.reset(seed=1)
            assert obs.shape == (29,) and obs.dtype == np.float32
            assert env.observation_space.contains(obs)
        finally:
            env.close()


def test_dead_server_is_a_clear_bounded_error() -> None:
    port = free_udp_port()
    env = TorcsSCREnv(port=port, connect_timeout_s=0.6, init_retry_s=0.2)
    start = time.monotonic()
    with pytest.raises(SCRConnectionError, match=f"127.0.0.1:{port} within 0.6 s"):
        env.reset()
    assert time.monotonic() - start < 3.0
    env.close()


def test_shutdown_truncates_and_reset_reconnects() -> None:
    with SCRServer(port=0, track=TRACK, max_steps=20, countdown_steps=0, grid_m=0.0) as srv:
        env = TorcsSCREnv(port=srv.ports[0], connect_timeout_s=5.0)
        try:
            for _race in range(2):
                env.reset()
                steps = 0
                while True:
                    obs, reward, term, trunc, info = env.step(np.array([0.0, 0.5, 0.0]))
                    steps += 1
                    if term or trunc:
                        break
                assert steps == 20 and trunc and not term
                assert info["scr_event"] == "shutdown" and reward == 0.0
                with pytest.raises(RuntimeError, match="reset"):
                    env.step(np.array([0.0, 0.5, 0.0]))
            deadline = time.monotonic() + 5.0
            while srv.races < 2 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert srv.races == 2
        finally:
            env.close()


def test_options_and_actions_are_checked() -> None:
    with pytest.raises(TypeError, match="track.*SCR server's to set"):
        TorcsSCREnv(track="oval")
    with pytest.raises(TypeError, match="unknown kerb/TorcsSCR-v0 option"):
        TorcsSCREnv(trak="oval")
    env = TorcsSCREnv(pedal=True, gear="manual")
    assert env.action_space.shape == (3,)
    assert env.action_names == ["steer", "pedal", "gear"]
    with pytest.raises(ValueError, match="steer = 2.0 is out of range"):
        env._check_action(np.array([2.0, 0.0, 1.0]))
    env.close()
