"""Frames that show what an attention agent looked at (``kerb render DIR --attention``).

Each frame puts the chase view beside the egocentric image the agent reads (the pixel
observation, or the ego view rendered for a sensor-vector agent) with, drawn over it:

- soft attention over a CNN feature map: the weights, upsampled to the image, as a red heat map
  (brightest = most weight), and a white frame round the bottom rows it reads whole at every
  step (``attention_dashboard``);
- soft attention over sensor groups: one bar per group (rangefinders, car state, ...);
- glimpses: the squares of every glimpse scale at the location the agent glimpsed, and a white
  frame round the bottom rows a glimpse core reads whole at every step (``glimpse_dashboard``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

from kerb.errors import ConfigError

SCALE = 4
"""Upscaling of the egocentric image in the frame (nearest neighbour)."""


@dataclass(frozen=True)
class AttentionLayout:
    """How to draw one agent's attention: ``kind`` is ``map`` (positions of a (rows, cols)
    feature map), ``groups`` (named sensor groups) or ``glimpse`` (patch side [px], scales)."""

    kind: str
    map_shape: tuple[int, int] = (0, 0)
    names: tuple[str, ...] = ()
    patch: int = 0
    scales: int = 0
    dashboard: int = 0
    """Bottom rows the agent reads whole at every step (a glimpse core's or a soft attention
    map's dashboard)."""


def attention_layout(agent: object) -> AttentionLayout:
    """The layout of a DRQN/DARQN or DAgger agent's attention, or ValueError when its net has
    none."""
    cfg = getattr(agent, "config", None)
    net = getattr(cfg, "net", "mlp")
    if net == "glimpse":
        return AttentionLayout(
            "glimpse",
            patch=cfg.glimpse_patch,
            scales=cfg.glimpse_scales,
            dashboard=getattr(cfg, "glimpse_dashboard", 0),
        )
    network = getattr(agent, "q_net", None) or getattr(agent, "model", None)
    if net != "soft_attention" or network is None:
        raise ConfigError(
            f"--attention needs a run with attention (--algo darqn or dagger, "
            f"net=soft_attention or net=glimpse); this run's net is {net!r}"
        )
    mapper = network.encoder.encoder
    if hasattr(mapper, "fusion"):
        return AttentionLayout("groups", names=tuple(mapper.fusion.branch_names))
    _, rows, cols = mapper.cnn.map_shape
    return AttentionLayout(
        "map", map_shape=(rows, cols), dashboard=getattr(mapper, "dashboard_rows", 0)
    )


def _upscaled(ego: np.ndarray) -> np.ndarray:
    return np.repeat(np.repeat(ego, SCALE, axis=0), SCALE, axis=1)


def _heat(ego: np.ndarray, weights: np.ndarray, map_shape: tuple[int, int]) -> np.ndarray:
    """The image with the map weights (rows * cols,) as a red overlay, upscaled."""
    h, w = ego.shape[:2]
    grid = weights.reshape(map_shape).astype(np.float64)
    grid = grid / max(float(grid.max()), 1e-12)
    mask = Image.fromarray((grid * 255).astype(np.uint8)).resize(
        (w * SCALE, h * SCALE), Image.Resampling.BILINEAR
    )
    alpha = 0.65 * np.asarray(mask, dtype=np.float64)[..., None] / 255.0
    red = np.array([255.0, 30.0, 30.0])
    out = _upscaled(ego).astype(np.float64) * (1.0 - alpha) + red * alpha
    return out.clip(0, 255).astype(np.uint8)


def _frame_dashboard(img: Image.Image, dashboard: int) -> None:
    """A white frame round the bottom ``dashboard`` rows of the upscaled image ``img``."""
    if dashboard:
        draw = ImageDraw.Draw(img)
        top = img.height - dashboard * SCALE
        draw.rectangle((0, top, img.width - 1, img.height - 1), outline=(255, 255, 255), width=2)


def _glimpses(
    ego: np.ndarray, loc: np.ndarray, patch: int, scales: int, dashboard: int = 0
) -> np.ndarray:
    """The image with a square per glimpse scale centred at ``loc`` (x, y in [-1, 1]) and a
    frame round its bottom ``dashboard`` rows."""
    h, w = ego.shape[:2]
    img = Image.fromarray(_upscaled(ego))
    _frame_dashboard(img, dashboard)
    draw = ImageDraw.Draw(img)
    cx = (float(loc[0]) + 1.0) / 2.0 * w * SCALE
    cy = (float(loc[1]) + 1.0) / 2.0 * h * SCALE
    colours = [(255, 40, 40), (255, 170, 0), (255, 255, 80), (80, 200, 255)]
    for k in range(scales):
        half = patch * 2**k * SCALE / 2.0
        box = (cx - half, cy - half, cx + half, cy + half)
        draw.rectangle(box, outline=colours[k % len(colours)], width=2)
    return np.asarray(img)


def _bars(ego: np.ndarray, weights: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """The image with one bar per sensor group below it (its attention weight)."""
    top = _upscaled(ego)
    width = top.shape[1]
    row_h = 22
    panel = Image.new("RGB", (width, row_h * len(names) + 6), (20, 20, 20))
    draw = ImageDraw.Draw(panel)
    for i, (name, wgt) in enumerate(zip(names, weights, strict=True)):
        y = 3 + i * row_h
        draw.rectangle(
            (90, y + 3, 90 + (width - 100) * float(wgt), y + row_h - 4), fill=(255, 60, 60)
        )
        draw.text((4, y + 4), f"{name} {float(wgt):.2f}", fill=(230, 230, 230))
    return np.concatenate([top, np.asarray(panel)], axis=0)


def attention_frame(
    chase: np.ndarray, ego: np.ndarray, attention: dict[str, np.ndarray], layout: AttentionLayout
) -> np.ndarray:
    """One frame (H, W, 3) uint8: ``chase`` beside ``ego`` (H', W', 3) with the attention of
    one step (``attention["attention"]`` (N,) weights or ``attention["location"]`` (2,))."""
    if layout.kind == "glimpse":
        right = _glimpses(ego, attention["location"], layout.patch, layout.scales, layout.dashboard)
    elif layout.kind == "map":
        heat = Image.fromarray(_heat(ego, attention["attention"], layout.map_shape))
        _frame_dashboard(heat, layout.dashboard)
        right = np.asarray(heat)
    else:
        right = _bars(ego, attention["attention"], layout.names)
    height = chase.shape[0]
    scale = height / right.shape[0]
    resized = Image.fromarray(right).resize(
        (max(1, round(right.shape[1] * scale)), height), Image.Resampling.NEAREST
    )
    return np.concatenate([chase, np.asarray(resized)], axis=1)
