"""PNG pictures of tracks (and driven trajectories) with matplotlib's Agg renderer.

The figure is drawn on its own :class:`~matplotlib.figure.Figure` with an Agg canvas, so no
pyplot state or global backend is touched and this works without a display.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

from kerb.fileio import atomic_path
from kerb.sim.track import Track

ROAD_COLOUR = "#9a9a9a"
EDGE_COLOUR = "#303030"
GRASS_COLOUR = "#e8f0e0"


def _nice_length(span: float) -> float:
    """A round scale-bar length [m] (1, 2 or 5 times a power of ten) of about ``span / 5``."""
    target = max(span / 5.0, 1e-3)
    base = 10.0 ** math.floor(math.log10(target))
    for mult in (5.0, 2.0, 1.0):
        if mult * base <= target:
            return mult * base
    return base


def plot_track(
    track: Track,
    out_path: str | Path,
    *,
    trajectory: np.ndarray | None = None,
    speeds: np.ndarray | None = None,
    speed_label: str = "speed [km/h]",
    title: str | None = None,
    size_in: float = 8.0,
    dpi: int = 100,
    step: float = 2.0,
) -> Path:
    """Draw ``track`` to the PNG file ``out_path`` and return its path.

    The road is filled between its edges, the centreline dashed, the start line drawn across the
    road with an arrow giving the driving direction; axes are in metres with equal aspect and a
    scale bar. ``trajectory`` is an optional (M, 2) array of world positions [m], drawn over the
    road, coloured by ``speeds`` (M values, labelled ``speed_label``) when they are given. The
    image is ``size_in * dpi`` pixels square. The file is written atomically, so a reader never
    sees a partial PNG.
    """
    out = Path(out_path)
    left, right = track.edges(step=step)
    centre = track.centreline(step=step)

    fig = Figure(figsize=(size_in, size_in), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.set_facecolor(GRASS_COLOUR)

    # Road: one quad per sample interval, so overlaps (bridges, figure eights) draw correctly.
    nxt = np.roll(np.arange(len(left)), -1)
    quads = np.stack([left, left[nxt], right[nxt], right], axis=1)
    ax.add_collection(
        PolyCollection(
            quads, facecolors=ROAD_COLOUR, edgecolors=ROAD_COLOUR, linewidths=0.4, zorder=1
        )
    )
    for edge in (left, right):
        closed = np.vstack([edge, edge[:1]])
        ax.plot(closed[:, 0], closed[:, 1], color=EDGE_COLOUR, linewidth=0.8, zorder=2)
    closed_c = np.vstack([centre, centre[:1]])
    ax.plot(
        closed_c[:, 0],
        closed_c[:, 1],
        color="white",
        linewidth=0.8,
        linestyle=(0, (4, 4)),
        zorder=3,
    )

    # Start line across the road, and an arrow along the driving direction beside it.
    half = float(track.width_at(0.0)) / 2.0
    xs, ys, _ = track.pose(np.array([0.0, 0.0]), np.array([half, -half]))
    ax.plot(xs, ys, color="black", linewidth=3.0, solid_capstyle="butt", zorder=4)
    ax.plot(xs, ys, color="white", linewidth=3.0, linestyle=(0, (1, 1)), zorder=5)
    xmin, ymin, xmax, ymax = track.bounds(margin=0.0)
    span = max(xmax - xmin, ymax - ymin, 1.0)
    arrow_len = max(0.06 * span, 3.0 * half)
    x0, y0, h0 = (float(v) for v in track.pose(0.0, -1.8 * half))
    ax.annotate(
        "",
        xy=(x0 + arrow_len * math.cos(h0), y0 + arrow_len * math.sin(h0)),
        xytext=(x0, y0),
        arrowprops={"arrowstyle": "-|>", "color": "#c0392b", "linewidth": 2.0},
        zorder=6,
    )

    if trajectory is not None:
        traj = np.asarray(trajectory, dtype=np.float64)
        if traj.ndim != 2 or traj.shape[1] != 2:
            raise ValueError(f"trajectory must be an (M, 2) array, got shape {traj.shape}")
        if speeds is not None and len(traj) >= 2:
            v = np.asarray(speeds, dtype=np.float64).ravel()
            if v.shape[0] != traj.shape[0]:
                raise ValueError(f"speeds has {v.shape[0]} values for {traj.shape[0]} points")
            pieces = np.stack([traj[:-1], traj[1:]], axis=1)
            lc = LineCollection(pieces, cmap="viridis", linewidths=1.8, zorder=7)
            lc.set_array(0.5 * (v[:-1] + v[1:]))
            ax.add_collection(lc)
            fig.colorbar(lc, ax=ax, shrink=0.7, label=speed_label)
        else:
            ax.plot(traj[:, 0], traj[:, 1], color="#1f4e9c", linewidth=1.5, zorder=7)

    cx, cy, reach = 0.5 * (xmin + xmax), 0.5 * (ymin + ymax), 0.55 * span
    ax.set_xlim(cx - reach, cx + reach)
    ax.set_ylim(cy - reach, cy + reach)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    bar = _nice_length(span)
    ax.add_artist(
        AnchoredSizeBar(
            ax.transData,
            bar,
            f"{bar:g} m",
            "lower right",
            pad=0.5,
            borderpad=0.5,
            sep=4,
            frameon=False,
            size_vertical=span / 300.0,
        )
    )
    if title is None:
        title = f"{track.name}: {track.length / 1000.0:.3f} km, width {track.width:g} m"
    ax.set_title(title)
    fig.tight_layout()

    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return out
