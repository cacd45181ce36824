"""The main job end to end with a tiny budget: train, evaluate held out, plot, render, report."""

import json

from kerb.apps.cli import main


def test_demo_writes_its_report(tmp_path, capsys) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--steps", "2000"]) == 0
    printed = capsys.readouterr().out
    assert "report.md" in printed
    report = json.loads((out / "report.json").read_text())
    assert report["steps"] == 2000
    assert "test" in report["held_out"]
    assert set(report["held_out"]["test"]) >= {"laps_mean", "off_track_rate", "mean_speed_kmh"}
    assert report["expert"]["test"]["laps"] == 3
    for name in ("report.md", "learning_curve.png", "drive.gif"):
        assert (out / name).stat().st_size > 0
    assert "| test |" in (out / "report.md").read_text()
    # Started again on the same directory, the demo resumes instead of refusing or retraining.
    assert main(["demo", "--out", str(out), "--steps", "2000"]) == 0
