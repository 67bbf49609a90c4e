"""Rendering with matplotlib: agents, target, desired circles and trails."""

from __future__ import annotations

from collections import deque
from typing import Deque, Optional

import numpy as np

__all__ = ["FormationRenderer"]


class FormationRenderer:
    """Draws one environment. ``rgb_array`` returns a ``uint8`` array ``(H, W, 3)``;
    ``human`` shows the same picture in a matplotlib window."""

    def __init__(self, radii: np.ndarray, mode: str, trail_length: int = 200, size_px: int = 480):
        self.mode = mode
        self.size_px = size_px
        self.radii = np.asarray(radii)
        self.trails: Deque[np.ndarray] = deque(maxlen=trail_length)
        self.target_trail: Deque[np.ndarray] = deque(maxlen=trail_length)
        self._open_figure()

    def _open_figure(self) -> None:
        import matplotlib

        if self.mode == "rgb_array":
            matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        self.plt = plt
        dpi = 100
        self.figure = plt.figure(figsize=(self.size_px / dpi, self.size_px / dpi), dpi=dpi)
        self.axes = self.figure.add_subplot(1, 1, 1)
        self.colors = plt.get_cmap("tab10")(np.arange(len(self.radii)) % 10)

    # A pickled or copied renderer keeps its trails and draws on a figure of its own:
    # matplotlib's pyplot module and a live figure do not pickle.
    _FIGURE_ATTRIBUTES = ("plt", "figure", "axes", "colors")

    def __getstate__(self) -> dict:
        return {key: value for key, value in self.__dict__.items() if key not in self._FIGURE_ATTRIBUTES}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._open_figure()

    def clear_trails(self) -> None:
        self.trails.clear()
        self.target_trail.clear()

    def record(self, positions: np.ndarray, target_position: np.ndarray) -> None:
        """Remember one frame of world positions ``(N, 2)`` and the target ``(2,)``."""
        self.trails.append(np.array(positions, dtype=np.float64))
        self.target_trail.append(np.array(target_position, dtype=np.float64))

    def draw(self, time: float) -> Optional[np.ndarray]:
        axes = self.axes
        axes.clear()
        if not self.trails:
            return None
        trails = np.stack(self.trails)
        target_trail = np.stack(self.target_trail)
        target = target_trail[-1]
        for radius in np.unique(self.radii):
            axes.add_patch(
                self.plt.Circle(target, radius, fill=False, linestyle="--", color="0.6", linewidth=1)
            )
        axes.plot(target_trail[:, 0], target_trail[:, 1], color="k", linewidth=0.8, alpha=0.5)
        for agent in range(trails.shape[1]):
            axes.plot(trails[:, agent, 0], trails[:, agent, 1], color=self.colors[agent], linewidth=1, alpha=0.7)
        axes.scatter(trails[-1, :, 0], trails[-1, :, 1], c=self.colors, s=40, zorder=3)
        axes.scatter([target[0]], [target[1]], marker="*", c="k", s=120, zorder=4)
        extent = max(2.0 * float(self.radii.max()), float(np.abs(trails[-1] - target).max()) * 1.1)
        axes.set_xlim(target[0] - extent, target[0] + extent)
        axes.set_ylim(target[1] - extent, target[1] + extent)
        axes.set_aspect("equal")
        axes.set_title(f"t = {time:.2f}")
        self.figure.canvas.draw()
        if self.mode == "human":
            self.plt.pause(0.001)
            return None
        buffer = np.asarray(self.figure.canvas.buffer_rgba())
        return np.ascontiguousarray(buffer[..., :3], dtype=np.uint8)

    def close(self) -> None:
        self.plt.close(self.figure)
