"""The ``device`` key of every agent: auto / cpu resolve here, cuda without CUDA and unknown
values are clear errors, state dicts hold CPU tensors, and a run trains, checkpoints and
evaluates with ``device=cpu``. The CUDA path has one test, skipped without a GPU."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from kerb.agents import common
from kerb.agents.registry import ALGOS, make_agent, make_config
from kerb.apps.cli import main
from kerb.envs.vector_env import env_spaces
from kerb.errors import ConfigError

CUDA = torch.cuda.is_available()
B = 2
SMALL_OFF_POLICY = {"batch_size": "4", "learning_starts": "8", "train_every": "2",
                    "buffer_size": "200"}  # fmt: skip
SMALL_RECURRENT = {**SMALL_OFF_POLICY, "rnn_hidden": "8", "seq_len": "2"}
CASES: dict[str, tuple[str, dict[str, str]]] = {
    "qlearning": ("qlearning", {}),
    "dqn": ("dqn", {"hidden": "[16]", **SMALL_OFF_POLICY}),
    "dqn-online": ("dqn", {"hidden": "[16]", **SMALL_OFF_POLICY, "replay": "false"}),
    "drqn": ("drqn", {"hidden": "[8]", **SMALL_RECURRENT}),
    "darqn": ("darqn", {"hidden": "[8]", "obs_keys": "default", **SMALL_RECURRENT}),
    "ddac": ("ddac", {"actor_hidden": "[16]", "critic_hidden": "[16]", **SMALL_OFF_POLICY}),
    "ddac-lstm": (
        "ddac",
        {"net": "lstm", "actor_hidden": "[8]", "critic_hidden": "[8]", **SMALL_RECURRENT},
    ),  # fmt: skip
    "ppo": ("ppo", {"hidden": "[8]", "n_steps": "2", "minibatches": "2", "epochs": "1"}),
    "ppo-tiles": (
        "ppo",
        {"hidden": "[8]", "n_steps": "2", "minibatches": "1", "epochs": "1", "actions": "tiles"},
    ),  # fmt: skip
    "dagger": (
        "dagger",
        {"rounds": "2", "round_steps": "8", "regression.hidden": "[8]", "regression.epochs": "2"},
    ),  # fmt: skip
    "bc": (
        "bc",
        {"rounds": "2", "round_steps": "8", "regression.hidden": "[8]", "regression.epochs": "2"},
    ),  # fmt: skip
}
AGENT_ALGOS = sorted(a for a, (_, factory) in ALGOS.items() if factory is not None)


def test_every_algo_has_a_case_and_a_device_key() -> None:
    assert {algo for algo, _ in CASES.values()} == set(AGENT_ALGOS)
    for algo in ALGOS:  # irl too: its DDAC runs and DAgger clone take it
        assert make_config(algo).device == "auto"
        assert make_config(algo, {"device": "cpu"}).device == "cpu"


def test_resolve_device() -> None:
    assert common.resolve_device("cpu") == torch.device("cpu")
    assert common.resolve_device("auto") == torch.device("cuda" if CUDA else "cpu")
    for name in ("auto", "cpu", "cuda", "cuda:0", "cuda:12"):
        common.check_device(name)
    for bad in ("tpu", "CUDA", "cuda:", "cuda:x", "gpu", "", "mps"):
        with pytest.raises(ConfigError, match="device must be one of auto, cpu, cuda, cuda:N"):
            common.resolve_device(bad)


def spaces() -> tuple[Any, Any]:
    return env_spaces("kerb/LaneKeeping-v0")


def build(case: str, device: str) -> Any:
    algo, overrides = CASES[case]
    obs_space, action_space = spaces()
    agent = make_agent(algo, obs_space, action_space, B, {**overrides, "device": device})
    if hasattr(agent, "bind_expert"):
        agent.bind_expert(lambda: np.tile(np.asarray([0.0, 0.5, 0.0], np.float32), (B, 1)))
    return agent


def drive(agent: Any, steps: int, seed: int = 0) -> list[dict[str, float]]:
    """``steps`` vector steps of random observations and rewards; the update metrics."""
    rng = np.random.default_rng(seed)
    shape = (B, *spaces()[0].shape)
    obs = rng.uniform(-1.0, 1.0, shape).astype(np.float32)
    agent.start_episodes(np.ones(B, dtype=np.bool_))
    metrics = []
    for i in range(steps):
        actions = agent.act(obs, explore=True)
        nxt = rng.uniform(-1.0, 1.0, shape).astype(np.float32)
        term = np.zeros(B, dtype=np.bool_)
        trunc = np.full(B, i % 5 == 4)
        agent.observe(obs, actions, rng.standard_normal(B), nxt, term, trunc)
        if m := agent.update():
            metrics.append(m)
        obs = nxt
    return metrics


@pytest.mark.parametrize("device", ["cpu", "auto"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_cpu_and_auto_train_here_with_cpu_state(case: str, device: str) -> None:
    if device == "auto" and CUDA:
        pytest.skip("auto is CUDA on this machine")
    agent = build(case, device)
    for name in ("model", "q_net", "actor"):
        if hasattr(agent, name):
            assert common.module_device(getattr(agent, name)).type == "cpu"
    if CASES[case][0] != "qlearning":
        assert agent.device == torch.device("cpu")
    assert drive(agent, 12), f"{case}: no update ran"
    state = agent.state_dict()
    assert state and all(t.device.type == "cpu" for t in state.values())
    again = build(case, device)
    again.load_state_dict(state)
    probe = np.random.default_rng(5).uniform(-1.0, 1.0, (B, *spaces()[0].shape))
    probe = probe.astype(np.float32)
    again.start_episodes(np.ones(B, dtype=np.bool_))
    agent.start_episodes(np.ones(B, dtype=np.bool_))
    np.testing.assert_array_equal(agent.act(probe, explore=False), again.act(probe, explore=False))


@pytest.mark.skipif(CUDA, reason="CUDA is available here")
@pytest.mark.parametrize("algo", AGENT_ALGOS)
@pytest.mark.parametrize("device", ["cuda", "cuda:1"])
def test_cuda_without_cuda_is_a_clear_error(algo: str, device: str) -> None:
    obs_space, action_space = spaces()
    message = (
        rf"device={device} was asked for, but torch.cuda.is_available\(\) is False "
        r"\(torch .*\); use device=cpu or device=auto"
    )
    with pytest.raises(ConfigError, match=message):
        make_agent(algo, obs_space, action_space, B, {"device": device})


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_an_unknown_device_is_a_config_error_naming_the_choices(algo: str) -> None:
    with pytest.raises(ConfigError, match="device must be one of auto, cpu, cuda, cuda:N"):
        make_config(algo, {"device": "tpu"})


def test_to_device_and_cpu_module_leave_the_cpu_alone() -> None:
    cpu = torch.device("cpu")
    x = np.arange(6, dtype=np.float32).reshape(2, 3)
    t = common.to_device(x, cpu)
    assert t.device == cpu and np.shares_memory(t.numpy(), x)  # no copy, as before
    batch = common.batch_to_device({"obs": x, "r": torch.ones(2)}, cpu)
    assert {k: v.device.type for k, v in batch.items()} == {"obs": "cpu", "r": "cpu"}
    net = torch.nn.Linear(3, 2)
    assert common.cpu_module(net) is net


def cli(capsys: pytest.CaptureFixture, *argv: Any) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


FAST = ["--env", "kerb/LaneKeeping-v0", "--seed", 1, "--json", "num_envs=2", "log_every=200",
        "eval_every=0", "checkpoint_every_s=0", "env.track=oval", "hidden=[16]",
        "batch_size=16", "learning_starts=100", "buffer_size=1000"]  # fmt: skip


def test_cli_train_checkpoint_eval_and_resume_with_device_cpu(
    capsys: pytest.CaptureFixture, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    code, text, err = cli(capsys, "train", "--algo", "dqn", "--steps", 300, "--out", out,
                          *FAST, "device=cpu")  # fmt: skip
    assert code == 0, err
    assert json.loads(text)["steps"] == 300
    assert "device: cpu" in (out / "config.yaml").read_text()
    code, text, err = cli(capsys, "eval", out, "--track", "oval", "--episodes", 1, "--json",
                          "--checkpoint", "latest")  # fmt: skip
    assert code == 0, err
    assert json.loads(text)["checkpoint_step"] == 300
    # A run may change only its device when it resumes (trained on a GPU, resumed on a CPU).
    code, text, err = cli(capsys, "train", "--resume", out, "--steps", 400, "--json",
                          "device=auto")  # fmt: skip
    assert code == 0, err
    assert json.loads(text)["resumed_from"] == 300
    assert "device: auto" in (out / "config.yaml").read_text()
    code, _, err = cli(capsys, "train", "--resume", out, "--steps", 500, "lr=1")
    assert code == 2 and "--resume takes only --steps and device=" in err


@pytest.mark.skipif(CUDA, reason="CUDA is available here")
def test_cli_train_on_cuda_without_cuda_fails_before_making_the_run(
    capsys: pytest.CaptureFixture, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    code, _, err = cli(capsys, "train", "--algo", "dqn", "--steps", 300, "--out", out, *FAST,
                       "device=cuda")  # fmt: skip
    assert code == 2 and "device=cuda was asked for" in err and "use device=cpu" in err
    assert not out.exists()


@pytest.mark.skipif(not CUDA, reason="needs CUDA (benchmarks/cuda_phases.py measures it)")
@pytest.mark.parametrize("case", sorted(CASES))
def test_an_agent_trained_on_cuda_loads_on_the_cpu(case: str) -> None:
    gpu = build(case, "cuda")
    cpu = build(case, "cpu")
    for name in ("model", "q_net", "actor"):
        if hasattr(gpu, name):
            assert common.module_device(getattr(gpu, name)).type == "cuda"
    assert drive(gpu, 12) and drive(cpu, 12)
    # The generators ran on the CPU in both: the same draws, the same states.
    for name in ("rng", "torch_rng"):
        if hasattr(gpu, name):
            a, b = getattr(gpu, name), getattr(cpu, name)
            if isinstance(a, torch.Generator):
                assert torch.equal(a.get_state(), b.get_state()), name
            else:
                assert a.bit_generator.state == b.bit_generator.state, name
    state = gpu.state_dict()
    assert all(t.device.type == "cpu" for t in state.values())
    loaded = build(case, "cpu")
    loaded.load_state_dict(state)
    back = build(case, "cuda")
    back.load_state_dict(loaded.state_dict())
    probe = np.random.default_rng(5).uniform(-1.0, 1.0, (B, *spaces()[0].shape))
    probe = probe.astype(np.float32)
    for agent in (gpu, loaded, back):
        agent.start_episodes(np.ones(B, dtype=np.bool_))
    want = gpu.act(probe, explore=False)
    np.testing.assert_allclose(loaded.act(probe, explore=False), want, atol=1e-4)
    np.testing.assert_allclose(back.act(probe, explore=False), want, atol=1e-4)
    # Training goes on from the loaded state on either device.
    assert drive(loaded, 12, seed=1) and drive(back, 12, seed=1)
