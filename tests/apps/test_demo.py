"""The main job end to end with a tiny budget: train, evaluate held out, plot, render, report."""

import json

from kerb.apps.cli import main


def test_demo_writes_its_report(tmp_path, capsys) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--steps", "300000"]) == 0
    printed = capsys.readouterr().out
    assert "report.md" in printed
    report = json.loads((out / "report.json").read_text())
    assert report["algo"] == "ppo"
    assert [r["seed"] for r in report["seeds"]] == [0, 1, 2]
    for run in report["seeds"]:
        assert run["steps"] == 303_104  # 74 vector steps of the 4,096 cars reach 300,000
        assert set(run["held_out"]["test"]) >= {"laps_mean", "off_track_rate", "mean_speed_kmh"}
        assert (out / "run" / f"seed{run['seed']}" / "config.yaml").is_file()
    assert report["seeds_driving"] == sum(r["drives"] for r in report["seeds"])
    assert report["expert"]["test"]["laps"] == 3
    # 74 vector steps: the untrained cars stand until the no-progress limit (250 steps), so no
    # episode has ended and there is no curve to draw, which the report says.
    assert report["learning_curve"] is None
    assert "no learning curve" in (out / "report.md").read_text()
    for name in ("report.md", "drive.gif"):
        assert (out / name).stat().st_size > 0
    assert "| test |" in (out / "report.md").read_text()
    # Started again on the same directory, the demo resumes instead of refusing or retraining.
    assert main(["demo", "--out", str(out), "--steps", "300000"]) == 0
