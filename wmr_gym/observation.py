"""The observation's layout: named fields of the flat float32 vector, so no code hard-codes an index.

``[x_e, y_e, sin theta_e, cos theta_e, v, w, v_r, w_r, v_r(t + dt_p), w_r(t + dt_p), ..., v_r(t + N dt_p),
w_r(t + N dt_p)]`` with ``N = preview_steps`` and ``dt_p = preview_dt``: the tracking error (2)-(3), the measured
velocities, the reference velocities now and over the preview. A model-based policy plans from it alone. With the
env's ``command_history = k > 0`` (off by default) the last ``k`` commands given follow, oldest first, each as its
normalized action ``(s1, s2)``; with ``observe_torque_limit`` (off by default) the last entry is the wheels' torque
limit as ``1 / tau_max`` [1/(N m)] (the smaller wheel's; 0 without a limit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ObservationLayout:
    """Field slices of the observation of an env with ``preview_steps`` preview points ``preview_dt`` apart, and
    ``command_history`` past commands after them, and with ``torque_limit_entries = 1`` the inverse torque limit
    last.

    Every slice indexes the last axis, so they apply to one observation or to a batch alike.
    """

    preview_steps: int
    preview_dt: float
    command_history: int = 0
    torque_limit_entries: int = 0

    def __post_init__(self) -> None:
        if self.torque_limit_entries not in (0, 1):
            raise ValueError(f"torque_limit_entries must be 0 or 1, got {self.torque_limit_entries!r}")

    tracking_error = slice(0, 2)  # x_e, y_e [m], robot frame (2)
    heading_error = slice(2, 4)  # sin theta_e, cos theta_e (3)
    velocity = slice(4, 6)  # measured v [m/s], w [rad/s]
    reference_velocity = slice(6, 8)  # v_r, w_r now

    @property
    def preview(self) -> slice:
        """``v_r, w_r`` at ``t + k preview_dt``, ``k = 1..preview_steps``, interleaved; reshape to ``(N, 2)``."""
        return slice(8, 8 + 2 * self.preview_steps)

    @property
    def commands(self) -> slice:
        """The last ``command_history`` commands given, oldest first, as normalized actions ``(s1, s2)``,
        interleaved; reshape to ``(k, 2)``. Empty when the option is off."""
        start = 8 + 2 * self.preview_steps
        return slice(start, start + 2 * self.command_history)

    @property
    def inverse_torque_limit(self) -> slice:
        """``1 / tau_max`` [1/(N m)] of the smaller wheel's torque limit, 0 without one: the data sheet's value, the
        same every step. Empty when the option is off."""
        return slice(self.size - self.torque_limit_entries, self.size)

    @property
    def size(self) -> int:
        return 8 + 2 * self.preview_steps + 2 * self.command_history + self.torque_limit_entries

    @property
    def horizon(self) -> float:
        """Time the preview covers [s]."""
        return self.preview_steps * self.preview_dt

    def field_names(self) -> list[str]:
        """One name per entry, in order (for tables and plots)."""
        names = ["x_e", "y_e", "sin_theta_e", "cos_theta_e", "v", "w", "v_r", "w_r"]
        for k in range(1, self.preview_steps + 1):
            names += [f"v_r[+{k}]", f"w_r[+{k}]"]
        for k in range(self.command_history, 0, -1):
            names += [f"s1[-{k}]", f"s2[-{k}]"]
        if self.torque_limit_entries:
            names.append("1/tau_max")
        return names

    def unpack(self, observation: np.ndarray) -> dict[str, np.ndarray]:
        """Split an observation (or a batch, on the last axis) into named fields.

        ``theta_e`` is recovered with ``arctan2``; ``preview`` has shape ``(..., N, 2)`` with columns
        ``(v_r, w_r)``.
        """
        obs = np.asarray(observation)
        if obs.shape[-1] != self.size:
            raise ValueError(
                f"observation has {obs.shape[-1]} entries on its last axis; this layout needs "
                f"{self.size} (8 + 2 x preview_steps={self.preview_steps} + 2 x command_history="
                f"{self.command_history} + torque_limit_entries={self.torque_limit_entries})"
            )
        heading = obs[..., self.heading_error]
        fields = {
            "tracking_error": obs[..., self.tracking_error],
            "theta_e": np.arctan2(heading[..., 0], heading[..., 1]),
            "velocity": obs[..., self.velocity],
            "reference_velocity": obs[..., self.reference_velocity],
            "preview": obs[..., self.preview].reshape(obs.shape[:-1] + (self.preview_steps, 2)),
        }
        if self.command_history:
            fields["commands"] = obs[..., self.commands].reshape(obs.shape[:-1] + (self.command_history, 2))
        if self.torque_limit_entries:
            fields["inverse_torque_limit"] = obs[..., self.inverse_torque_limit][..., 0]
        return fields
