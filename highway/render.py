"""Top-down pictures of the highway like the paper's (Fig. 1 and 4), and GIF animations.

To scale: x and y in metres with equal aspect, lanes lane_width wide, every vehicle its true
length and width.  Colours as in the paper: the ego green, other vehicles by speed from
yellow (v_min = 15 m/s) to red (v_max = 35 m/s), a stopped vehicle (desired speed near 0)
white, a speeding one (desired speed above v_max) purple.  Input is the frame dicts of
highway/trajectory.py, so pictures need no SUMO.  Matplotlib's Agg backend: no display.
`FrameRenderer` draws the same picture as an RGB array for HighwayEnv(render_mode="rgb_array").
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.colors import LinearSegmentedColormap  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from rpf.common.config import EnvConfig  # noqa: E402
from rpf.highway.trajectory import road_layout  # noqa: E402

EGO_COLOUR, STOPPED_COLOUR, SPEEDING_COLOUR = "#2ca02c", "#ffffff", "#8c2bd6"
ROAD_COLOUR, MARKING_COLOUR, SEPARATOR_COLOUR = "#5a5a5a", "#ffffff", "#f2c200"
SPEED_CMAP = LinearSegmentedColormap.from_list("speed", ["#ffe600", "#e00000"])
PANEL_HEIGHT_IN = 0.9
RENDER_VIEW = (-100.0, 250.0)      # m relative to the ego's front bumper: as the test-episode GIF
RENDER_SIZE_PX, RENDER_DPI = (960, 112), 120   # multiples of 16: what video encoders want


def vehicle_colour(row: dict[str, Any], cfg: EnvConfig) -> Any:
    if row["id"] == "ego":
        return EGO_COLOUR
    if row["desired"] < 0.5 * cfg.v_min:
        return STOPPED_COLOUR
    if row["desired"] > cfg.v_max + 1e-6:
        return SPEEDING_COLOUR
    frac = (abs(row["v"]) - cfg.v_min) / (cfg.v_max - cfg.v_min)
    return SPEED_CMAP(min(max(frac, 0.0), 1.0))


def draw_road(ax: Any, road: dict[str, Any], x_lo: float, x_hi: float) -> tuple[float, float]:
    """Road surface and markings over [x_lo, x_hi]; returns the road's (y_lo, y_hi)."""
    lw = road["lane_width"]
    lanes = sorted(road["lanes"], key=lambda lane: lane["y"])
    y_lo, y_hi = lanes[0]["y"] - lw / 2, lanes[-1]["y"] + lw / 2
    ax.add_patch(Rectangle((x_lo, y_lo), x_hi - x_lo, y_hi - y_lo, facecolor=ROAD_COLOUR, edgecolor="none", zorder=0))
    for a, b in zip(lanes, lanes[1:]):
        y = (a["y"] + b["y"]) / 2
        if a["direction"] != b["direction"]:
            ax.plot([x_lo, x_hi], [y, y], color=SEPARATOR_COLOUR, lw=1.0, zorder=1)
        else:
            ax.plot([x_lo, x_hi], [y, y], color=MARKING_COLOUR, lw=0.6, ls=(0, (6, 9)), zorder=1)
    for y in (y_lo, y_hi):
        ax.plot([x_lo, x_hi], [y, y], color=MARKING_COLOUR, lw=1.0, zorder=1)
    return y_lo, y_hi


def draw_frame(ax: Any, frame: dict[str, Any], road: dict[str, Any], cfg: EnvConfig,
               window: tuple[float, float], title: str | None = None) -> None:
    """One state on `ax`; `window` = (x_lo, x_hi) in world metres."""
    x_lo, x_hi = window
    y_lo, y_hi = draw_road(ax, road, x_lo, x_hi)
    for row in frame["vehicles"]:
        rear = row["x"] - row["length"] if row["direction"] > 0 else row["x"]
        if rear > x_hi or rear + row["length"] < x_lo:
            continue
        ax.add_patch(Rectangle((rear, row["y"] - row["width"] / 2), row["length"], row["width"],
                               facecolor=vehicle_colour(row, cfg), edgecolor="black", lw=0.4, zorder=2))
    ax.set_xlim(x_lo, x_hi)
    ax.set_ylim(y_lo - 1.0, y_hi + 1.0)
    ax.set_aspect("equal", adjustable="box")
    ax.set_yticks([])
    ax.tick_params(axis="x", labelsize=6)
    for side in ("left", "right", "top"):
        ax.spines[side].set_visible(False)
    if title:
        ax.set_title(title, fontsize=7, loc="left", pad=2)


def ego_window(frame: dict[str, Any], view: Sequence[float]) -> tuple[float, float]:
    x0 = frame["vehicles"][0]["x"]
    return x0 + view[0], x0 + view[1]


def save_panels(path: Path, panels: list[tuple], road: dict[str, Any], cfg: EnvConfig,
                view: Sequence[float], dpi: int = 200) -> Path:
    """Stacked pictures, one per (frame, title) or (frame, title, (x_lo, x_hi)); a panel
    without its own window shows `view` (m relative to its ego's front bumper)."""
    if not panels:
        raise ValueError(f"no frame to draw into {path}")
    fig, axes = plt.subplots(len(panels), 1, figsize=(10, PANEL_HEIGHT_IN * len(panels)), squeeze=False)
    for ax, (frame, title, *window) in zip(axes[:, 0], panels):
        draw_frame(ax, frame, road, cfg, window[0] if window else ego_window(frame, view), title)
    axes[-1, 0].set_xlabel("x (m)", fontsize=7)
    fig.tight_layout(pad=0.4)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def save_gif(path: Path, frames: list[dict[str, Any]], road: dict[str, Any], cfg: EnvConfig,
             view: Sequence[float], titles: list[str] | None = None, fps: float = 4.0, dpi: int = 80) -> Path:
    """An animation of a whole episode, one frame per simulated second, following the ego."""
    if not frames:
        raise ValueError(f"no frame to animate into {path}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    fig, ax = plt.subplots(figsize=(10, 1.4))

    def update(i: int) -> list:
        ax.clear()
        draw_frame(ax, frames[i], road, cfg, ego_window(frames[i], view),
                   titles[i] if titles and i < len(titles) else f"t = {i} s")
        return []

    anim = FuncAnimation(fig, update, frames=len(frames), blit=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    anim.save(str(path), writer=PillowWriter(fps=fps), dpi=dpi)
    plt.close(fig)
    return path


class FrameRenderer:
    """Frames to RGB arrays (HxWx3 uint8) of one fixed size, as a video needs, on one reused
    figure that is not registered with pyplot (an env left open leaks no global figure)."""

    def __init__(self, cfg: EnvConfig, view: Sequence[float] = RENDER_VIEW):
        w, h = RENDER_SIZE_PX
        self.cfg, self.view = cfg, tuple(view)
        self.fig = Figure(figsize=(w / RENDER_DPI, h / RENDER_DPI), dpi=RENDER_DPI)
        FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_subplot()
        self._roads: dict[str, dict[str, Any]] = {}

    def draw(self, frame: dict[str, Any], network: str, title: str | None = None) -> np.ndarray:
        """The picture of `frame` following its ego (an empty road from x = 0 without one)."""
        road = self._roads.get(network)
        if road is None:
            road = self._roads[network] = road_layout(self.cfg, network)
        window = ego_window(frame, self.view) if frame["vehicles"] else (0.0, self.view[1] - self.view[0])
        self.ax.clear()
        draw_frame(self.ax, frame, road, self.cfg, window, title)
        self.fig.subplots_adjust(left=0.01, right=0.99, bottom=0.2, top=0.86)
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        self.ax.clear()
