"""kerb profile and kerb render --attention on small trained runs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from kerb.agents.dqn import DQNConfig
from kerb.apps.cli import main
from kerb.viz.attention import AttentionLayout, attention_frame

FAST = ["num_envs=2", "eval_every=0", "checkpoint_every_s=0", "env.track=oval",
        "learning_starts=300", "buffer_size=3000", "batch_size=8"]  # fmt: skip


def run(capsys: pytest.CaptureFixture, *argv: object) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    root = tmp_path_factory.mktemp("runs")
    dirs = {}
    for name, algo, extra in [
        ("darqn", "darqn", ["hidden=16", "rnn_hidden=16", "seq_len=4"]),
        ("dqn", "dqn", ["hidden=16,16"]),
    ]:
        out = root / name
        code = main(["train", "--algo", algo, "--env", "kerb/LaneKeeping-v0", "--steps", "800",
                     "--out", str(out), "--no-progress", *FAST, *extra])  # fmt: skip
        assert code == 0
        dirs[name] = out
    return dirs


def test_profile_counts_the_policy_of_a_run(capsys, runs) -> None:
    code, text, err = run(capsys, "profile", runs["dqn"], "--json")
    assert code == 0, err
    result = json.loads(text)
    # The 29 -> 16 -> 16 -> n-tiles MLP: its multiply-accumulates, and its weights plus biases.
    n = DQNConfig().tiling.n
    assert result["macs_per_decision"] == 29 * 16 + 16 * 16 + 16 * n
    assert result["params"] == (29 * 16 + 16) + (16 * 16 + 16) + (16 * n + n)
    assert result["latency_ms_cpu"] > 0 and not result["recurrent"]
    code, text, err = run(capsys, "profile", runs["darqn"])
    assert code == 0, err
    assert "recurrent" in text and "multiply-accumulates per decision" in text


def test_render_attention_draws_the_sensor_group_weights(capsys, runs, tmp_path) -> None:
    gif = tmp_path / "attention.gif"
    code, _, err = run(capsys, "render", runs["darqn"], "--attention", "--out", gif,
                       "--track", "oval")  # fmt: skip
    assert code == 0, err
    with Image.open(gif) as img:
        assert img.n_frames >= 1
        # The chase view (256 wide) plus the egocentric panel beside it.
        assert img.size[0] > 256


def test_render_window_keeps_the_frames_of_that_part_of_the_drive(capsys, runs, tmp_path):
    """Frames every 4 decisions of 0.02 s: a window of 0-0.2 s keeps those at 0, 0.08 and
    0.16 s; a window after the episode's end is a clear error, and no GIF is written."""
    gif = tmp_path / "window.gif"
    code, _, err = run(capsys, "render", runs["darqn"], "--attention", "--out", gif,
                       "--track", "oval", "--window", "0", "0.2")  # fmt: skip
    assert code == 0, err
    with Image.open(gif) as img:
        assert img.n_frames == 3
    late = tmp_path / "late.gif"
    code, _, err = run(capsys, "render", runs["dqn"], "--out", late, "--track", "oval",
                       "--window", "100000", "100001")  # fmt: skip
    assert code == 2 and "before the window 100000-100001 s" in err
    assert not late.exists()


def test_render_attention_of_a_run_without_attention_is_a_clear_error(capsys, runs, tmp_path):
    code, _, err = run(capsys, "render", runs["dqn"], "--attention", "--out",
                       tmp_path / "a.gif")  # fmt: skip
    assert code == 2 and "--attention needs a run with attention" in err


def test_heat_map_is_brightest_where_the_weight_is() -> None:
    chase = np.zeros((64, 64, 3), np.uint8)
    ego = np.full((16, 16, 3), 100, np.uint8)
    weights = np.zeros(16)
    weights[5] = 1.0  # row 1, column 1 of a 4 x 4 map
    frame = attention_frame(chase, ego, {"attention": weights}, AttentionLayout("map", (4, 4)))
    panel = frame[:, 64:].astype(int)
    red = panel[..., 0] - panel[..., 1]
    r, c = np.unravel_index(np.argmax(red), red.shape)
    # The map cell (1, 1) covers rows/cols 16..32 of the 64-pixel panel.
    assert 16 <= r < 32 and 16 <= c < 32
    assert red[56, 56] == 0


def test_glimpse_squares_are_centred_on_the_location() -> None:
    chase = np.zeros((64, 64, 3), np.uint8)
    ego = np.zeros((16, 16, 3), np.uint8)
    layout = AttentionLayout("glimpse", patch=4, scales=1)
    frame = attention_frame(chase, ego, {"location": np.array([0.5, -0.5])}, layout)
    panel = frame[:, 64:]
    ys, xs = np.nonzero(panel.sum(axis=2))
    # Centre at x = 0.75 * 64 = 48, y = 0.25 * 64 = 16 (panel pixels); square side 16 px.
    assert abs((xs.min() + xs.max()) / 2 - 48) <= 1 and abs((ys.min() + ys.max()) / 2 - 16) <= 1
    assert xs.max() - xs.min() == pytest.approx(16, abs=1)


def test_the_dashboard_rows_are_framed_in_white_at_the_bottom() -> None:
    chase = np.zeros((64, 64, 3), np.uint8)
    ego = np.zeros((16, 16, 3), np.uint8)
    layout = AttentionLayout("glimpse", patch=4, scales=1, dashboard=2)
    frame = attention_frame(chase, ego, {"location": np.array([0.0, -0.5])}, layout)
    white = np.nonzero((frame[:, 64:] == 255).all(axis=2))
    # 16 px at 4x: the frame spans the whole width and the bottom 2 rows (panel y 56..63).
    assert white[0].min() == 56 and white[0].max() == 63
    assert white[1].min() == 0 and white[1].max() == 63


def test_a_soft_attention_dashboard_is_framed_over_the_heat_map() -> None:
    chase = np.zeros((64, 64, 3), np.uint8)
    ego = np.zeros((16, 16, 3), np.uint8)
    layout = AttentionLayout("map", (4, 4), dashboard=3)
    frame = attention_frame(chase, ego, {"attention": np.full(16, 1 / 16)}, layout)
    white = np.nonzero((frame[:, 64:] == 255).all(axis=2))
    assert white[0].min() == 52 and white[0].max() == 63
    assert white[1].min() == 0 and white[1].max() == 63
