"""Regenerate the README's pictures: a GIF of the expert's drive and the built-in track gallery.

Run: ``.venv/bin/python docs/make_figures.py`` (about 20 s).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from kerb.agents.experts import PController
from kerb.envs.driving_env import DrivingEnv
from kerb.fileio import atomic_path
from kerb.sim import layouts
from kerb.sim.render import write_gif

OUT = Path(__file__).parent / "img"


def drive_gif(path: Path, track: str = "hairpins", seconds: float = 24.0) -> None:
    """Chase-camera GIF of the P-controller expert."""
    env = DrivingEnv(render_mode="rgb_array", track=track, start="start_line", max_laps=1)
    env.reset(seed=0)
    expert = PController()
    frames = []
    for step in range(int(seconds * 50)):
        env.step(expert.act(env.scr_sensors()))
        if step % 4 == 0:
            frames.append(env.render())
    write_gif(frames, path, fps=12, max_side_px=256)


def gallery(path: Path) -> None:
    """All built-in layouts side by side, to scale within each panel."""
    names = layouts.builtin_names()
    cols = 4
    rows = int(np.ceil(len(names) / cols))
    fig = Figure(figsize=(3.2 * cols, 3.2 * rows))
    FigureCanvasAgg(fig)
    for i, name in enumerate(names):
        ax = fig.add_subplot(rows, cols, i + 1)
        track = layouts.resolve_track(name)
        left, right = track.edges(step=2.0)
        ax.fill(
            np.concatenate([left[:, 0], right[::-1, 0]]),
            np.concatenate([left[:, 1], right[::-1, 1]]),
            color="0.45",
        )
        centre = track.centreline(step=5.0)
        ax.plot(centre[:, 0], centre[:, 1], color="white", lw=0.6, ls="--")
        ax.plot(*centre[0], marker="o", color="red")
        ax.set_title(f"{name} ({track.length / 1000:.2f} km)", fontsize=10)
        ax.set_aspect("equal")
        ax.axis("off")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=80)


if __name__ == "__main__":
    OUT.mkdir(parents=True, exist_ok=True)
    drive_gif(OUT / "expert_drive.gif")
    gallery(OUT / "tracks.png")
    print(f"wrote {OUT / 'expert_drive.gif'} and {OUT / 'tracks.png'}")
