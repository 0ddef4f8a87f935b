"""A tiny numpy rasteriser for the planar games, and the on-screen viewer for ``render_mode="human"``.

Drawing straight into a uint8 array keeps the games free of a windowing dependency; the viewer
(matplotlib) is imported only when a human asks to watch.
"""

from __future__ import annotations

import numpy as np

#: the render modes of the env shells (the PettingZoo and Gymnasium ones), and their frame rate
RENDER_MODES = ("human", "rgb_array")
RENDER_FPS = 10


#: One colour per robot (and its target), as used in the paper's figures.
AGENT_COLOURS = np.array(
    [[220, 50, 47], [38, 139, 210], [133, 153, 0], [211, 54, 130], [181, 137, 0], [42, 161, 152], [108, 113, 196],
     [120, 80, 40]],  # the 8th (brown): CoopNav-8's robots all differ; robots 0-6 kept theirs
    dtype=np.uint8,
)


def agent_colour(index: int) -> np.ndarray:
    return AGENT_COLOURS[index % len(AGENT_COLOURS)]


class Canvas:
    """An RGB image over the world rectangle ``[x_min, x_max] x [y_min, y_max]`` (y points up)."""

    def __init__(self, width: int, height: int, x_range: tuple[float, float], y_range: tuple[float, float],
                 background=(245, 245, 245)) -> None:
        self.image = np.empty((height, width, 3), dtype=np.uint8)
        self.image[:] = background
        self.width, self.height = width, height
        self.x_min, self.x_max = x_range
        self.y_min, self.y_max = y_range
        # pixel centres in world coordinates
        self._xs = self.x_min + (np.arange(width) + 0.5) * (self.x_max - self.x_min) / width
        self._ys = self.y_max - (np.arange(height) + 0.5) * (self.y_max - self.y_min) / height

    def rect(self, x0: float, y0: float, x1: float, y1: float, colour) -> None:
        cols = (self._xs >= min(x0, x1)) & (self._xs <= max(x0, x1))
        rows = (self._ys >= min(y0, y1)) & (self._ys <= max(y0, y1))
        self.image[np.ix_(rows, cols)] = colour

    def circle(self, cx: float, cy: float, radius: float, colour) -> None:
        mask = (self._xs[None, :] - cx) ** 2 + (self._ys[:, None] - cy) ** 2 <= radius**2
        self.image[mask] = colour

    def ring(self, cx: float, cy: float, radius: float, thickness: float, colour) -> None:
        d2 = (self._xs[None, :] - cx) ** 2 + (self._ys[:, None] - cy) ** 2
        self.image[(d2 <= radius**2) & (d2 >= (radius - thickness) ** 2)] = colour

    def grid_lines(self, xs, ys, colour=(200, 200, 200), thickness: float = 0.02) -> None:
        for x in xs:
            self.rect(x - thickness / 2, self.y_min, x + thickness / 2, self.y_max, colour)
        for y in ys:
            self.rect(self.x_min, y - thickness / 2, self.x_max, y + thickness / 2, colour)


class HumanViewer:
    """Shows frames in a matplotlib window; harmless on a headless machine (non-interactive backend)."""

    def __init__(self, title: str) -> None:
        self.title = title
        self._figure = None
        self._artist = None

    def show(self, frame: np.ndarray, fps: float) -> None:
        import matplotlib.pyplot as plt

        if self._figure is None or not plt.fignum_exists(self._figure.number):
            self._figure = plt.figure(self.title)
            self._artist = plt.imshow(frame)
            plt.axis("off")
        else:
            self._artist.set_data(frame)
        if plt.isinteractive() or plt.get_backend().lower() not in {"agg", "pdf", "svg", "ps", "cairo", "template"}:
            plt.pause(1.0 / fps)

    def close(self) -> None:
        if self._figure is not None:
            import matplotlib.pyplot as plt

            plt.close(self._figure)
            self._figure = None


class Renderer:
    """What both env shells do on ``render()``: a frame of the model's state in the shell's render
    mode (``"rgb_array"``: returned; ``"human"``: shown, None returned)."""

    def __init__(self, model, render_mode: str | None, title: str, fps: float) -> None:
        self.model, self.render_mode, self.title, self.fps = model, render_mode, title, fps
        self._viewer: HumanViewer | None = None

    def render(self, state: np.ndarray | None):
        if self.render_mode is None:
            import gymnasium

            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        if state is None:
            raise RuntimeError("render() called before reset()")
        frame = self.model.render(state, *self.model.render_size)
        if not (isinstance(frame, np.ndarray) and frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3):
            got = f"{frame.dtype} array of shape {frame.shape}" if isinstance(frame, np.ndarray) else repr(frame)
            raise TypeError(f"{type(self.model).__name__}.render(state, width, height) must return a "
                            f"(height, width, 3) uint8 array, got {got}")
        if self.render_mode == "rgb_array":
            return frame
        if self._viewer is None:
            self._viewer = HumanViewer(self.title)
        self._viewer.show(frame, self.fps)
        return None

    def close(self) -> None:
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None
