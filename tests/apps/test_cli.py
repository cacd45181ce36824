"""The kerb command end to end (in-process, through kerb.apps.cli.main)."""

import json

import pytest

from kerb.apps.cli import main


def run(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_tracks_list_json(capsys: pytest.CaptureFixture) -> None:
    code, out, _ = run(capsys, "tracks", "list", "--json")
    assert code == 0
    rows = json.loads(out)["tracks"]
    builtin = [r for r in rows if r["source"] == "builtin"]
    assert len(builtin) >= 5
    assert all(r["length_m"] > 500 for r in builtin)


def test_tracks_show_writes_png(capsys: pytest.CaptureFixture, tmp_path) -> None:
    out_png = tmp_path / "t.png"
    code, _, _ = run(capsys, "tracks", "show", "oval", "--out", str(out_png))
    assert code == 0
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_tracks_show_unknown_is_a_clear_error(capsys: pytest.CaptureFixture, tmp_path) -> None:
    code, _, err = run(capsys, "tracks", "show", "atlantis", "--out", str(tmp_path / "x.png"))
    assert code == 2
    assert "atlantis" in err


def test_drive_expert_json(capsys: pytest.CaptureFixture, tmp_path) -> None:
    gif = tmp_path / "d.gif"
    code, out, _ = run(
        capsys,
        "drive",
        "--expert",
        "--track",
        "oval",
        "--laps",
        "1",
        "--render",
        str(gif),
        "--json",
    )
    assert code == 0
    data = json.loads(out)
    for key in ("laps", "lap_time_s", "off_track", "mean_speed_kmh", "speed_limit_kmh",
                "mean_abs_track_pos"):  # fmt: skip
        assert key in data
    assert data["laps"] == 1 and data["off_track"] is False
    assert gif.read_bytes()[:6] in (b"GIF89a", b"GIF87a")


def test_drive_traffic_expert_json(capsys: pytest.CaptureFixture) -> None:
    code, out, _ = run(capsys, "drive", "--expert", "traffic", "--env", "kerb/Traffic-v0",
                       "--track", "oval", "--laps", "1", "--json")  # fmt: skip
    assert code == 0
    data = json.loads(out)
    assert data["expert"] == "traffic" and data["env"] == "kerb/Traffic-v0"
    assert data["laps"] == 1 and data["off_track"] is False
    assert data["collision_events"] == 0 and data["collision_events_per_km"] == 0.0
    assert data["overtakes"] >= 1 and data["positions_gained"] <= data["overtakes"]
    assert 0.0 <= data["headway_below_1s_share"] <= 1.0


def test_bench_sim_json(capsys: pytest.CaptureFixture) -> None:
    code, out, _ = run(capsys, "bench", "sim", "--seconds", "0.2", "--num-envs", "64", "--json")
    assert code == 0
    data = json.loads(out)
    assert data["single_env_steps_per_s"] > 0
    assert data["batched_car_steps_per_s"] > 0
    assert data["num_envs"] == 64


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["drive", "--expert", "--laps", "0"], "argument --laps: must be >= 1, got 0"),
        (["drive", "--expert", "--speed-limit", "-5"], "argument --speed-limit: must be a finite"),
        (["bench", "sim", "--num-envs", "0"], "argument --num-envs: must be >= 1"),
        (["bench", "sim", "--seconds", "nan"], "argument --seconds: must be a finite number"),
        (["demos", "record", "--expert", "--out", "d", "--episodes", "0"], "--episodes: must be"),
        (["drive", "--expert", "--track", "nosuch"], "unknown track 'nosuch'"),
        (["drive", "--expert", "traffic", "--env", "kerb/NoSuch-v0"], "unknown env id"),
        (["drive", "--expert", "--opponent-speed", "80", "60"], "needs LOW <= HIGH"),
        (["drive", "--expert", "robot"], "argument --expert: invalid choice: 'robot'"),
        (["eval", "no/such/run"], "is not a kerb run directory"),
        (["train", "--env", "kerb/NoSuch-v0", "--out", "x"], "unknown env id 'kerb/NoSuch-v0'"),
        (
            ["train", "--algo", "dqn", "--env", "kerb/LaneKeeping-v0", "--out", "x", "lr=abc"],
            "lr='abc': Input should be a valid number",
        ),
        (
            ["train", "--algo", "dqn", "--env", "kerb/LaneKeeping-v0", "--out", "x", "num_envs=0"],
            "out of range: num_envs=0",
        ),
        (
            [
                "train",
                "--algo",
                "dqn",
                "--env",
                "kerb/LaneKeeping-v0",
                "--out",
                "x",
                "lr=1",
                "lr=2",
            ],
            "'lr' is given twice",
        ),
    ],
)
def test_bad_input_is_one_line_and_exit_2(capsys, argv: list[str], message: str) -> None:
    """Every user error: exit 2 and one line naming the problem, never a traceback."""
    try:
        code = main(argv)
    except SystemExit as exit_:  # argparse's usage errors
        code = exit_.code
    captured = capsys.readouterr()
    assert code == 2 and "Traceback" not in captured.err
    error_lines = [line for line in captured.err.splitlines() if "error" in line]
    assert len(error_lines) == 1 and message in error_lines[0], captured.err


def test_a_bug_keeps_its_traceback(monkeypatch) -> None:
    """Only user errors (KerbError) become one line: anything else is a bug and propagates."""
    import kerb.apps.bench

    def broken(**_kwargs: object) -> None:
        raise ValueError("a bug, not the user's input")

    monkeypatch.setattr(kerb.apps.bench, "bench_sim", broken)
    with pytest.raises(ValueError, match="a bug"):
        main(["bench", "sim", "--seconds", "0.1"])


def test_overrides_may_follow_options(capsys, tmp_path) -> None:
    """key=value overrides after an option reach the run's config; a stray option is an error."""
    out = tmp_path / "run"
    argv = ["train", "--algo", "ppo", "--env", "kerb/LaneKeeping-v0", "--out", str(out),
            "num_envs=8", "--steps", "64", "hidden=[8,8]", "--no-progress"]  # fmt: skip
    code, _, _ = run(capsys, *argv)
    assert code == 0
    config = (out / "config.yaml").read_text()
    assert "num_envs: 8" in config and "hidden:\n  - 8\n  - 8\n" in config
    with pytest.raises(SystemExit) as exit_:
        main(["train", "--env", "kerb/LaneKeeping-v0", "--out", str(tmp_path / "b"), "--bogus"])
    assert exit_.value.code == 2
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err
