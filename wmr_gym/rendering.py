"""Drawing of the env with matplotlib (imported only when an env renders).

The reference path, the robot's body and heading, its trail, and the tracking error and constraint value as
text. ``rgb_array`` draws offscreen (Agg); ``human`` opens a window and paces it to ``render_fps``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from wmr_gym.model import RobotParams, constraint_value


class Renderer:
    """One figure per env, built on the first frame and updated in place on the next ones."""

    def __init__(self, render_mode: str, robot: RobotParams, size_px: int = 480) -> None:
        import matplotlib

        if render_mode == "rgb_array":
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            self.figure = Figure(figsize=(size_px / 100, size_px / 100), dpi=100)
            FigureCanvasAgg(self.figure)
        else:
            import matplotlib.pyplot as plt

            if matplotlib.get_backend().lower() == "agg":
                raise RuntimeError("render_mode='human' needs a display; use render_mode='rgb_array' here")
            plt.ion()
            self.figure = plt.figure(figsize=(size_px / 100, size_px / 100), dpi=100)
        self.render_mode = render_mode
        self.robot = robot
        self.axes = self.figure.add_subplot(1, 1, 1)
        self._reference_id: int | None = None
        self._artists: dict[str, Any] = {}

    def _setup(self, env: Any) -> None:
        ax = self.axes
        ax.clear()
        ref = env.reference.pose[: env.max_steps + 1]
        (self._artists["reference"],) = ax.plot(ref[:, 0], ref[:, 1], "--", color="0.5", lw=1, label="reference")
        (self._artists["trail"],) = ax.plot([], [], "-", color="tab:blue", lw=1.5, label="robot")
        (self._artists["body"],) = ax.fill([0], [0], color="tab:blue", alpha=0.6)
        (self._artists["target"],) = ax.plot([], [], "o", color="tab:red", ms=5, label="reference now")
        self._artists["text"] = ax.text(0.02, 0.98, "", transform=ax.transAxes, va="top", family="monospace",
                                        fontsize=8)
        xs = np.concatenate([ref[:, 0], [env.state.x]])
        ys = np.concatenate([ref[:, 1], [env.state.y]])
        pad = 1.0
        ax.set_xlim(xs.min() - pad, xs.max() + pad)
        ax.set_ylim(ys.min() - pad, ys.max() + pad)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.legend(loc="lower right", fontsize=7)
        self._reference_id = id(env.reference)

    def draw(self, env: Any) -> np.ndarray | None:
        if self._reference_id != id(env.reference):
            self._setup(env)
        s = env.state
        trail = np.asarray(env._trail)
        self._artists["trail"].set_data(trail[:, 0], trail[:, 1])
        # Body: a triangle 0.4 m long pointing along the heading, centred on the mass centre o.
        c, sn = math.cos(s.theta), math.sin(s.theta)
        shape = np.array([[0.25, 0.0], [-0.15, 0.15], [-0.15, -0.15]])
        body = shape @ np.array([[c, sn], [-sn, c]]) + (s.x, s.y)
        self._artists["body"].set_xy(body)
        x_r, y_r, _ = env._ref_pose[env._step]
        self._artists["target"].set_data([x_r], [y_r])
        x_e, y_e, th_e = env._error
        v_c, w_c = env._command
        value = constraint_value(v_c, w_c, self.robot)
        self._artists["text"].set_text(
            f"t = {env._t:6.2f} s\n|xi_e| = {math.hypot(x_e, y_e):.4f} m\ntheta_e = {th_e:+.4f} rad\n"
            f"|v_c|/a + |w_c|/b = {value:.3f}"
        )
        canvas = self.figure.canvas
        if self.render_mode == "rgb_array":
            canvas.draw()
            return np.asarray(canvas.buffer_rgba())[..., :3].copy()
        import matplotlib.pyplot as plt

        canvas.draw_idle()
        plt.pause(1.0 / env.metadata["render_fps"])
        return None

    def close(self) -> None:
        if self.render_mode == "human":
            import matplotlib.pyplot as plt

            plt.close(self.figure)
