"""Figures of episodes: the panels of the paper's Figures 3-6, and several policies overlaid.

matplotlib is imported here only, with the Agg backend unless one is already chosen, so the figures are
written on a machine without a display.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from baselines.rollout import Trajectory


def _pyplot() -> Any:
    import matplotlib

    if "MPLBACKEND" not in __import__("os").environ:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _equal_aspect_if_compact(ax: Any, points: np.ndarray) -> None:
    """Equal axes for a compact path; a long thin one (the double lane change, 100 m by 6 m) keeps free axes,
    as the paper plots it, or its lateral motion would vanish."""
    span = np.ptp(points, axis=0)
    if max(span) <= 4 * max(min(span), 1e-9):
        ax.set_aspect("equal", adjustable="datalim")


def plot_episode(traj: Trajectory, path: str | Path, title: str | None = None) -> Path:
    """One figure with the panels of the paper's Figures 3-6 for one episode; written to ``path``.

    (A) trajectory against the reference, (B) tracking errors ``q_e``, (C) commanded ``u_c`` and real ``eta``
    velocities, (D) wheel torques, (E) the constraint value ``|v_c|/a + |w_c|/b`` of (25), (F) the ESO's
    disturbance estimates against the true ``varpi``.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(3, 2, figsize=(11, 11), constrained_layout=True)
    t, ts = traj.t, traj.t[1:]
    ax = axes[0, 0]
    ax.plot(traj.reference_pose[:, 0], traj.reference_pose[:, 1], "--", color="0.4", label="reference $q_r$")
    ax.plot(traj.pose[:, 0], traj.pose[:, 1], color="tab:blue", label="robot $q$")
    ax.plot(*traj.pose[0, :2], "o", color="tab:blue", ms=5)
    ax.set(xlabel="x [m]", ylabel="y [m]", title="(A) trajectory")
    _equal_aspect_if_compact(ax, np.vstack([traj.pose[:, :2], traj.reference_pose[:, :2]]))
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    for i, (name, unit) in enumerate([("x_e", "m"), ("y_e", "m"), ("\\theta_e", "rad")]):
        ax.plot(t, traj.tracking_error[:, i], label=f"${name}$ [{unit}]")
    ax.set(xlabel="t [s]", title="(B) tracking errors $q_e$")
    ax.axhline(0, color="0.7", lw=0.5)
    ax.legend(fontsize=8)
    ax = axes[1, 0]
    ax.plot(ts, traj.command[:, 0], color="tab:blue", label="$v_c$ [m/s]")
    ax.plot(t, traj.velocity[:, 0], "--", color="tab:cyan", label="$v$ [m/s]")
    ax.plot(ts, traj.command[:, 1], color="tab:red", label="$\\omega_c$ [rad/s]")
    ax.plot(t, traj.velocity[:, 1], "--", color="tab:orange", label="$\\omega$ [rad/s]")
    ax.set(xlabel="t [s]", title="(C) commanded and real velocities")
    ax.legend(fontsize=8, ncol=2)
    ax = axes[1, 1]
    ax.plot(ts, traj.wheel_torques[1:, 0], label="$\\tau_l$")
    ax.plot(ts, traj.wheel_torques[1:, 1], label="$\\tau_r$")
    ax.set(xlabel="t [s]", ylabel="N m", title="(D) wheel torques")
    ax.legend(fontsize=8)
    ax = axes[2, 0]
    ax.plot(ts, traj.constraint_value, color="tab:purple")
    ax.axhline(1.0, color="tab:red", ls=":", label="bound (25)")
    ax.set(xlabel="t [s]", title="(E) constraint $|v_c|/a + |\\omega_c|/b$", ylim=(0, 1.1))
    ax.legend(fontsize=8)
    ax = axes[2, 1]
    ax.plot(t, traj.disturbance[:, 0], color="tab:blue", label="$\\varpi_1$")
    ax.plot(t, traj.disturbance[:, 1], color="tab:red", label="$\\varpi_2$")
    if np.all(np.isfinite(traj.disturbance_estimate)):
        ax.plot(t, traj.disturbance_estimate[:, 0], "--", color="tab:cyan", label="$\\hat\\varpi_1$ (ESO $z_2$)")
        ax.plot(t, traj.disturbance_estimate[:, 1], "--", color="tab:orange", label="$\\hat\\varpi_2$ (ESO $z_2$)")
    ax.set(xlabel="t [s]", title="(F) disturbance and its estimate")
    ax.legend(fontsize=8, ncol=2)
    fig.suptitle(title or f"{traj.policy} on {traj.scenario}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_comparison(trajectories: Sequence[Trajectory], path: str | Path, title: str | None = None) -> Path:
    """Several policies on one scenario: trajectories overlaid, position and heading errors over time."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(16, 5), constrained_layout=True)
    ref = trajectories[0]
    axes[0].plot(ref.reference_pose[:, 0], ref.reference_pose[:, 1], "--", color="0.3", lw=1.5, label="reference")
    for traj in trajectories:
        label = traj.policy
        axes[0].plot(traj.pose[:, 0], traj.pose[:, 1], lw=1.2, label=label)
        axes[1].semilogy(
            traj.t,
            np.maximum(np.hypot(traj.tracking_error[:, 0], traj.tracking_error[:, 1]), 1e-6),
            lw=1.0,
            label=label,
        )
        axes[2].semilogy(traj.t, np.maximum(np.abs(traj.tracking_error[:, 2]), 1e-6), lw=1.0, label=label)
    axes[0].set(xlabel="x [m]", ylabel="y [m]", title="trajectories")
    _equal_aspect_if_compact(axes[0], np.vstack([t.pose[:, :2] for t in trajectories]))
    axes[1].set(xlabel="t [s]", ylabel="m", title="position error $\\|\\xi_e\\|$")
    axes[2].set(xlabel="t [s]", ylabel="rad", title="heading error $|\\theta_e|$")
    for ax in axes:
        ax.legend(fontsize=8)
    fig.suptitle(title or f"{ref.scenario}: policies compared")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
