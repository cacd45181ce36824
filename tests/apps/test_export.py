"""kerb export: ONNX policies checked against PyTorch with onnxruntime; kerb profile's ONNX
latency."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

import kerb
from kerb.apps.cli import main
from kerb.apps.export import (
    ExportablePolicy,
    ParityError,
    check_parity,
    export_graph,
    export_run,
    policy_signature,
    read_metadata,
    rollout_observations,
)
from kerb.apps.export.graph import EXPORTERS
from kerb.train.evaluate import load_agent

FAST = ["num_envs=2", "eval_every=0", "checkpoint_every_s=0", "env.track=oval",
        "learning_starts=200", "buffer_size=2000", "batch_size=8"]  # fmt: skip
RUNS = {
    "ddac": ("ddac", ["actor_hidden=16,16", "critic_hidden=16,16"]),
    "dqn": ("dqn", ["hidden=16,16"]),
    "drqn": ("drqn", ["hidden=16", "rnn_hidden=8", "seq_len=4"]),
    "ddac_lstm": ("ddac", ["net=lstm", "actor_hidden=16", "critic_hidden=16", "rnn_hidden=8",
                           "seq_len=4"]),
}  # fmt: skip
ENV = "kerb/LaneKeeping-v0"
STEPS = 400


def run(capsys: pytest.CaptureFixture, *argv: object) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("runs")
    dirs = {}
    for name, (algo, extra) in RUNS.items():
        out = root / name
        code = main(["train", "--algo", algo, "--env", ENV, "--steps", str(STEPS), "--out",
                     str(out), "--no-progress", *FAST, *extra])  # fmt: skip
        assert code == 0
        dirs[name] = out
    return dirs


def real_observations(batch: int, steps: int, seed: int = 7) -> list[np.ndarray]:
    """Observations of a seeded random-action rollout on the runs' env."""
    env = kerb.make_vec(ENV, batch, track="oval")
    try:
        env.single_action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        seen = []
        for _ in range(steps):
            seen.append(obs.copy())
            actions = np.stack([env.single_action_space.sample() for _ in range(batch)])
            obs, *_ = env.step(actions)
    finally:
        env.close()
    return seen


@pytest.mark.parametrize("name", list(RUNS))
def test_export_matches_pytorch_and_describes_itself(capsys, runs, tmp_path, name) -> None:
    path = tmp_path / "policy.onnx"
    code, text, err = run(capsys, "export", runs[name], "--onnx", path, "--int8",
                          "--checkpoint", STEPS, "--json")  # fmt: skip
    assert code == 0, err
    report = json.loads(text)
    algo = RUNS[name][0]
    recurrent, discrete = name in ("drqn", "ddac_lstm"), name in ("dqn", "drqn")
    assert report["checkpoint_step"] == STEPS and report["exporter"] == "torchscript"
    assert report["recurrent"] is recurrent and report["discrete"] is discrete
    assert report["parity"]["max_abs_diff"] <= 1e-5 and report["parity"]["steps"] >= 4
    if recurrent:
        assert report["parity"]["episode_starts"] > 0
    # The int8 model: written, smaller or not, and its accuracy cost measured.
    q = report["int8"]
    assert Path(q["onnx"]) == tmp_path / "policy.int8.onnx" and Path(q["onnx"]).is_file()
    assert q["size_bytes"] == Path(q["onnx"]).stat().st_size > 0
    # Measured here (400-step runs, seed 0): continuous max |action diff| 3.7e-4 (ddac) and
    # 1.4e-3 (ddac_lstm), mean 8.5e-5 and 1.9e-4; discrete: no greedy tile changed, max |Q diff|
    # 0.023 (dqn) and 0.0084 (drqn). The bounds are about 3-4x those.
    if discrete:
        assert q["argmax_changed_share"] <= 0.05 and q["max_abs_q_diff"] < 0.1
        # Tiles differ by at most 2 per component, and only where the greedy tile changed.
        assert q["mean_abs_action_diff"] <= 2.0 * q["argmax_changed_share"]
    else:
        assert q["max_abs_action_diff"] < (5e-3 if recurrent else 1.5e-3)
        assert q["mean_abs_action_diff"] < (6e-4 if recurrent else 3e-4)
    assert not list(tmp_path.glob(".*.tmp*"))

    meta = read_metadata(path)
    agent, _ = load_agent(runs[name])
    assert meta["env_id"] == ENV and meta["algo"] == algo
    assert meta["net"] == ("lstm" if recurrent else "mlp")
    assert json.loads(meta["obs_shape"]) == [29] and meta["obs_dtype"] == "float32"
    # DDAC's tuned default drives one pedal axis; the tiled agents keep throttle and brake apart.
    pedal = algo == "ddac"
    assert json.loads(meta["action_low"]) == ([-1.0, -1.0] if pedal else [-1.0, 0.0, 0.0])
    assert json.loads(meta["action_high"]) == ([1.0, 1.0] if pedal else [1.0, 1.0, 1.0])
    assert meta["recurrent"] == str(recurrent).lower()
    policy = agent.policy().eval()
    state_size = policy.net.state_size if recurrent else 0
    assert int(meta["state_size"]) == state_size
    if recurrent:
        assert "zeros" in meta["state_reset"] and "episode" in meta["state_reset"]
    if discrete:
        table = np.asarray(json.loads(meta["tiles"]))
        np.testing.assert_allclose(table, agent.config.tiling.table, atol=1e-6)
        assert json.loads(meta["tile_steer"]) == list(agent.config.tiling.steer)

    # An independent check: onnxruntime against the run's torch policy on real observations,
    # batch 3 (the graph was traced with 2) and 1, the state fed back for 5 steps.
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    expected = (["q_values", "action"] if discrete else ["action"]) + (
        ["next_state"] if recurrent else []
    )
    assert names == expected
    assert [i.name for i in session.get_inputs()] == (["obs", "state"] if recurrent else ["obs"])
    for batch in (3, 1):
        ort_state = np.zeros((batch, state_size), np.float32)
        torch_state = torch.zeros(batch, state_size)
        for obs in real_observations(batch, 5):
            feed = {"obs": obs.astype(np.float32)}
            with torch.no_grad():
                if recurrent:
                    feed["state"] = ort_state
                    want, torch_state = policy(torch.from_numpy(obs), torch_state)
                else:
                    want = policy(torch.from_numpy(obs))
            got = dict(zip(names, session.run(None, feed), strict=True))
            out = got["q_values"] if discrete else got["action"]
            assert np.max(np.abs(out - want.numpy())) <= 1e-5
            if discrete:
                assert got["action"].dtype == np.int64
                np.testing.assert_array_equal(got["action"], want.numpy().argmax(-1))
            if recurrent:
                assert np.max(np.abs(got["next_state"] - torch_state.numpy())) <= 1e-5
                ort_state = got["next_state"]


def test_int8_float_first_keeps_the_observation_layer_in_float(capsys, runs, tmp_path) -> None:
    import onnx
    from onnx import numpy_helper

    path = tmp_path / "p.onnx"
    code, text, err = run(capsys, "export", runs["ddac"], "--onnx", path, "--int8-float-first",
                          "--json")  # fmt: skip
    assert code == 0, err
    q = json.loads(text)["int8"]
    assert q["quantized_ops"] == ["MatMul"] and len(q["float_nodes"]) == 1
    proto = onnx.load(q["onnx"])
    nodes = {n.name: n for n in proto.graph.node}
    first = nodes[q["float_nodes"][0]]
    inits = {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer}
    # The first product still multiplies by float weights of the observation's width (29).
    assert first.op_type == "MatMul" and inits[first.input[1]].dtype == np.float32
    assert inits[first.input[1]].shape[0] == 29
    # The other two (the hidden layer and the head) are quantised.
    assert sum(n.op_type == "MatMulInteger" for n in proto.graph.node) == 2
    assert "kept in float" in read_metadata(q["onnx"])["quantization"]
    # Measured here: max |action diff| 3.6e-4, mean 8.1e-5 (bounds about 4x).
    assert q["max_abs_action_diff"] < 1.5e-3 and q["mean_abs_action_diff"] < 3e-4


def test_human_readable_export_reports_parity(capsys, runs, tmp_path) -> None:
    code, text, err = run(capsys, "export", runs["drqn"], "--onnx", tmp_path / "p.onnx")
    assert code == 0, err
    assert "parity with PyTorch: max abs difference" in text and "next_state" in text
    assert not (tmp_path / "p.int8.onnx").exists()


def test_missing_run_directory_is_a_clear_error(capsys, tmp_path) -> None:
    code, _, err = run(capsys, "export", tmp_path / "nope", "--onnx", tmp_path / "p.onnx")
    assert code == 2 and "not a kerb run directory" in err
    assert not (tmp_path / "p.onnx").exists()


def test_unsupported_net_is_a_clear_error_and_leaves_no_file(
    capsys, runs, tmp_path, monkeypatch
) -> None:
    def unsupported(*args: object) -> None:
        raise RuntimeError("Exporting the operator 'aten::mystery' to ONNX is not supported")

    monkeypatch.setitem(EXPORTERS, "torchscript", unsupported)
    monkeypatch.setitem(EXPORTERS, "dynamo", unsupported)
    path = tmp_path / "policy.onnx"
    path.write_text("old")
    code, _, err = run(capsys, "export", runs["ddac_lstm"], "--onnx", path)
    assert code == 2
    assert "cannot export the policy of --algo ddac net=lstm" in err
    assert "torchscript exporter" in err and "dynamo exporter" in err and "aten::mystery" in err
    assert path.read_text() == "old" and not list(tmp_path.glob(".*.tmp*"))


def test_falls_back_to_the_dynamo_exporter(runs, tmp_path, monkeypatch) -> None:
    def gone(*args: object) -> None:
        raise AttributeError("the TorchScript exporter was removed")

    monkeypatch.setitem(EXPORTERS, "torchscript", gone)
    report = export_run(runs["drqn"], tmp_path / "policy.onnx")
    assert report["exporter"] == "dynamo" and report["parity"]["max_abs_diff"] <= 1e-5
    assert read_metadata(tmp_path / "policy.onnx")["state_size"] == "16"


def test_a_parity_failure_is_loud(runs, tmp_path) -> None:
    path = tmp_path / "policy.onnx"
    export_run(runs["ddac"], path)
    agent, cfg = load_agent(runs["ddac"])
    policy = agent.policy().eval()
    with torch.no_grad():
        policy.action_bias += 1e-3
    sig = policy_signature(policy, (29,), np.float32, discrete=False)
    model = ExportablePolicy(policy, False, False)
    rollout = rollout_observations(model, sig, cfg.env_id, dict(cfg.env_options), steps=2)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    with pytest.raises(ParityError, match=r"more than the tolerance 1e-05 \+ 1e-06 x max"):
        check_parity(model, session, sig, rollout)


def test_parity_tolerance_grows_with_the_outputs_magnitude(runs, tmp_path) -> None:
    """Q-values in the thousands differ by float32 rounding alone by more than 1e-5: the
    tolerance is relative there, and a real difference still fails."""
    agent, cfg = load_agent(runs["dqn"])
    policy = agent.policy().eval()
    last = [m for m in policy.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight *= 3e3
        last.bias += 5e3
    sig = policy_signature(policy, (29,), np.float32, discrete=True)
    model = ExportablePolicy(policy, True, False)
    path = tmp_path / "q.onnx"
    export_graph(policy, path, sig, {})
    table = agent.config.tiling.table
    rollout = rollout_observations(
        model, sig, cfg.env_id, dict(cfg.env_options), table=table, steps=3
    )
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    result = check_parity(model, session, sig, rollout)
    tol = result["tolerance_per_output"]["q_values"]
    assert tol > 1e-5 and result["max_abs_diff"] <= tol
    with torch.no_grad():
        last.bias += 10 * tol
    with pytest.raises(ParityError, match="q_values"):
        check_parity(model, session, sig, rollout)


def _uint8_parity(policy: torch.nn.Module, path: Path, discrete: bool) -> None:
    sig = policy_signature(policy.eval(), (64, 64, 3), np.uint8, discrete)
    export_graph(policy, path, sig, {"obs_dtype": "uint8"})
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert session.get_inputs()[0].type == "tensor(uint8)"
    images = np.random.default_rng(0).integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)
    feed = {"obs": images}
    inputs = [torch.from_numpy(images)]
    if sig.recurrent:
        feed["state"] = np.zeros((3, sig.state_size), np.float32)
        inputs.append(torch.zeros(3, sig.state_size))
    with torch.no_grad():
        want = ExportablePolicy(policy, discrete, sig.recurrent)(*inputs)
    for w, g in zip(want, session.run(None, feed), strict=True):
        assert np.max(np.abs(w.numpy() - g)) <= 1e-5


def test_image_policies_keep_uint8_inputs_glimpse_included(tmp_path) -> None:
    from kerb.nets.compose import (
        NetSpec,
        RecurrentPolicy,
        RecurrentQNetwork,
        build_encoder,
        build_recurrent,
    )
    from kerb.nets.mlp import Actor, ActorHead, QHead

    torch.manual_seed(0)
    enc = build_encoder(NetSpec(name="cnn", hidden=(16,)), (64, 64, 3))
    actor = Actor(enc, ActorHead(enc.out_dim, 3), [-1.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    _uint8_parity(actor, tmp_path / "cnn.onnx", discrete=False)
    # The glimpse retina (grid_sample) with the deterministic location policy.
    enc, core = build_recurrent(NetSpec(name="glimpse", hidden=(16,), rnn_hidden=8), (64, 64, 3))
    core.set_stochastic(False)
    net = RecurrentQNetwork(enc, core, QHead(core.out_dim, 5))
    _uint8_parity(RecurrentPolicy(net), tmp_path / "glimpse.onnx", discrete=True)


@pytest.mark.parametrize("name", ["dqn", "ddac_lstm"])
def test_profile_reports_onnx_latency(capsys, runs, name) -> None:
    code, text, err = run(capsys, "profile", runs[name], "--json")
    assert code == 0, err
    result = json.loads(text)
    for key in ("macs_per_decision", "params", "latency_ms_cpu", "latency_ms_cpu_p90"):
        assert key in result
    assert result["latency_ms_onnx"] > 0
    assert result["latency_ms_onnx_p90"] >= result["latency_ms_onnx"]
    assert "onnx_error" not in result
