"""Drawing of the env with matplotlib (imported only when an env renders).

The reference path, the robot's body and heading, its trail, and the tracking error and constraint value as
text. ``rgb_array`` draws offscreen (Agg); ``human`` opens a window and paces it to ``render_fps``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from wmr_gym.model import RobotParams, constraint_value


@dataclass(frozen=True)
class RenderFrame:
    """What one frame shows: everything the renderer draws, handed over explicitly by the env (single or one
    lane of the vector env), so the renderer reads no env's internals.

    :param t: time [s].
    :param pose: the robot's pose ``(x, y, theta)``.
    :param trail: the robot's positions ``(x, y)`` since the episode started.
    :param reference_path: the reference's poses over the episode, ``(n, 3)``; a new array means a new episode.
    :param reference_now: the reference's position ``(x_r, y_r)`` now.
    :param tracking_error: ``(x_e, y_e, theta_e)``.
    :param command: the command ``(v_c, w_c)`` applied last.
    :param render_fps: frames a second in ``human`` mode.
    """

    t: float
    pose: tuple[float, float, float]
    trail: Any
    reference_path: np.ndarray
    reference_now: tuple[float, float]
    tracking_error: tuple[float, float, float]
    command: tuple[float, float]
    render_fps: float


class Renderer:
    """One figure per env, built on the first frame and updated in place on the next ones."""

    def __init__(self, render_mode: str, robot: RobotParams, size_px: int = 480) -> None:
        import matplotlib

        # Without a display (matplotlib's Agg backend) 'human' cannot open a window: it warns once and draws
        # nothing, so code written for a desktop (and Gymnasium's check_env, which tries every mode) still runs
        # on a server.
        self.window = render_mode == "human" and matplotlib.get_backend().lower() != "agg"
        if render_mode == "human" and not self.window:
            from gymnasium import logger

            logger.warn(
                "render_mode='human' needs a display and matplotlib has none (backend Agg): nothing is "
                "drawn; use render_mode='rgb_array' to get the frames as arrays"
            )
        if not self.window:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            self.figure = Figure(figsize=(size_px / 100, size_px / 100), dpi=100)
            FigureCanvasAgg(self.figure)
        else:
            import matplotlib.pyplot as plt

            plt.ion()
            self.figure = plt.figure(figsize=(size_px / 100, size_px / 100), dpi=100)
        self.render_mode = render_mode
        self.robot = robot
        self.axes = self.figure.add_subplot(1, 1, 1)
        self._reference: np.ndarray | None = None
        self._background: Any = None
        self._artists: dict[str, Any] = {}

    def _setup(self, frame: RenderFrame) -> None:
        ax = self.axes
        ax.clear()
        ref = frame.reference_path
        (self._artists["reference"],) = ax.plot(ref[:, 0], ref[:, 1], "--", color="0.5", lw=1, label="reference")
        (self._artists["trail"],) = ax.plot([], [], "-", color="tab:blue", lw=1.5, label="robot")
        (self._artists["body"],) = ax.fill([0], [0], color="tab:blue", alpha=0.6)
        (self._artists["target"],) = ax.plot([], [], "o", color="tab:red", ms=5, label="reference now")
        self._artists["text"] = ax.text(
            0.02, 0.98, "", transform=ax.transAxes, va="top", family="monospace", fontsize=8
        )
        # The reference and the robot's start (not its pose now): the same limits whenever the episode's first
        # frame is drawn.
        start = frame.trail[0] if len(frame.trail) else frame.pose[:2]
        xs = np.concatenate([ref[:, 0], [start[0]]])
        ys = np.concatenate([ref[:, 1], [start[1]]])
        # Square limits on the square figure: equal scales without matplotlib re-fitting them on every frame.
        half = 0.5 * max(xs.max() - xs.min(), ys.max() - ys.min()) + 1.0
        cx, cy = 0.5 * (xs.max() + xs.min()), 0.5 * (ys.max() + ys.min())
        ax.set_xlim(cx - half, cx + half)
        ax.set_ylim(cy - half, cy + half)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.legend(loc="lower right", fontsize=7)
        self._reference = frame.reference_path
        # Blitting: the axes, the reference and the legend are drawn once per episode; a frame restores them and
        # draws only the moving artists (about ten times faster than redrawing the figure).
        for name in ("trail", "body", "target", "text"):
            self._artists[name].set_animated(True)
        # The backend's canvas (Agg's, or the window's): blitting is its own, not FigureCanvasBase's.
        canvas: Any = self.figure.canvas
        canvas.draw()
        self._background = canvas.copy_from_bbox(self.figure.bbox)

    def draw(self, frame: RenderFrame) -> np.ndarray | None:
        """Draw ``frame``: an ``(H, W, 3)`` uint8 image in ``rgb_array`` mode, None in ``human`` mode."""
        if self.render_mode == "human" and not self.window:
            return None
        if self._reference is not frame.reference_path:
            self._setup(frame)
        x, y, theta = frame.pose
        trail = np.asarray(frame.trail)
        self._artists["trail"].set_data(trail[:, 0], trail[:, 1])
        # Body: a triangle 0.4 m long pointing along the heading, centred on the mass centre o.
        c, sn = math.cos(theta), math.sin(theta)
        shape = np.array([[0.25, 0.0], [-0.15, 0.15], [-0.15, -0.15]])
        body = shape @ np.array([[c, sn], [-sn, c]]) + (x, y)
        self._artists["body"].set_xy(body)
        self._artists["target"].set_data([frame.reference_now[0]], [frame.reference_now[1]])
        x_e, y_e, th_e = frame.tracking_error
        v_c, w_c = frame.command
        value = constraint_value(v_c, w_c, self.robot)
        self._artists["text"].set_text(
            f"t = {frame.t:6.2f} s\n|xi_e| = {math.hypot(x_e, y_e):.4f} m\ntheta_e = {th_e:+.4f} rad\n"
            f"|v_c|/a + |w_c|/b = {value:.3f}"
        )
        canvas: Any = self.figure.canvas
        canvas.restore_region(self._background)
        for name in ("trail", "body", "target", "text"):
            self.axes.draw_artist(self._artists[name])
        if not self.window:
            return np.asarray(canvas.buffer_rgba())[..., :3].copy() if self.render_mode == "rgb_array" else None
        import matplotlib.pyplot as plt

        canvas.blit(self.figure.bbox)
        plt.pause(1.0 / frame.render_fps)
        return None

    def close(self) -> None:
        if self.window:
            import matplotlib.pyplot as plt

            plt.close(self.figure)
