"""Tracking metrics of a :class:`~baselines.rollout.Trajectory`, the paper's SSE among them.

Every metric is a plain function of the trajectory; :func:`episode_metrics` collects them into one flat row
for tables and CSV files. The error metrics (SSE, RMSE, IAE, max error) use every recorded sample of ``q_e``,
the reset's at ``t = 0`` included (``n + 1`` samples); the step metrics (effort, constraint, compute time) the
``n`` control steps.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from baselines.rollout import Trajectory

#: The paper's double-lane-change SSE (section 5.2): this paper, and its predecessor (Yang et al.).
PAPER_LANE_CHANGE_SSE = (0.0026, 0.0051, 0.0019)
PREDECESSOR_LANE_CHANGE_SSE = (0.0142, 0.0312, 0.0024)

ERROR_NAMES = ("x_e", "y_e", "theta_e")


def sum_squared_error(traj: Trajectory) -> np.ndarray:
    """The paper's SSE: for each component of ``q_e = (x_e, y_e, theta_e)``, the sum over the control steps
    (the reset's sample included) of its square."""
    sse: np.ndarray = np.sum(traj.tracking_error**2, axis=0)
    return sse


def root_mean_squared_error(traj: Trajectory) -> np.ndarray:
    """RMSE of each component of ``q_e`` over the control steps."""
    rmse: np.ndarray = np.sqrt(np.mean(traj.tracking_error**2, axis=0))
    return rmse


def integral_absolute_error(traj: Trajectory) -> np.ndarray:
    """``int |q_e| dt`` of each component: ``dt`` times the sum over the same samples as the SSE."""
    iae: np.ndarray = np.sum(np.abs(traj.tracking_error), axis=0) * traj.control_dt
    return iae


def max_error_after(traj: Trajectory, settling_time: float) -> tuple[float, float]:
    """Largest position error ``||xi_e||`` and heading error ``|theta_e|`` from ``settling_time`` on."""
    late = traj.t >= settling_time
    if not np.any(late):
        return math.nan, math.nan
    err = traj.tracking_error[late]
    return float(np.max(np.hypot(err[:, 0], err[:, 1]))), float(np.max(np.abs(err[:, 2])))


def control_effort(traj: Trajectory) -> float:
    """``int ||tau||^2 dt`` of the wheel torques [N^2 m^2 s]."""
    return float(np.sum(traj.wheel_torques[1:] ** 2) * traj.control_dt)


def compute_time_percentiles(traj: Trajectory) -> dict[str, float]:
    """Median, p95, p99 and max of the policy's wall time per control step [ms]."""
    ms = traj.compute_time * 1e3
    if ms.size == 0:
        return {"median": math.nan, "p95": math.nan, "p99": math.nan, "max": math.nan}
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    return {"median": float(p50), "p95": float(p95), "p99": float(p99), "max": float(ms.max())}


def episode_metrics(traj: Trajectory, settling_time: float = 10.0) -> dict[str, Any]:
    """Every metric of one episode as a flat dict (one table row).

    :param traj: the episode.
    :param settling_time: start of the window of the ``max_*_after`` metrics [s].
    """
    sse, rmse, iae = sum_squared_error(traj), root_mean_squared_error(traj), integral_absolute_error(traj)
    max_pos, max_head = max_error_after(traj, settling_time)
    times = compute_time_percentiles(traj)
    row: dict[str, Any] = {
        "policy": traj.policy,
        "scenario": traj.scenario,
        "seed": traj.seed,
        "return": traj.episode_return,
        "steps": traj.steps,
        "terminated": traj.terminated,
    }
    for i, name in enumerate(ERROR_NAMES):
        row[f"sse_{name}"] = float(sse[i])
    for i, name in enumerate(ERROR_NAMES):
        row[f"rmse_{name}"] = float(rmse[i])
    for i, name in enumerate(ERROR_NAMES):
        row[f"iae_{name}"] = float(iae[i])
    row.update(
        {
            "settling_time": settling_time,
            "max_position_error_after": max_pos,
            "max_heading_error_after": max_head,
            "final_position_error": float(np.hypot(*traj.tracking_error[-1, :2])),
            "control_effort": control_effort(traj),
            "max_constraint_value": float(np.max(traj.constraint_value)) if traj.steps else math.nan,
            "fallbacks": int(np.sum(traj.fallback)),
            "compute_ms_median": times["median"],
            "compute_ms_p95": times["p95"],
            "compute_ms_p99": times["p99"],
            "compute_ms_max": times["max"],
        }
    )
    return row


def summarize(rows: list[dict[str, Any]], by: tuple[str, ...] = ("policy", "scenario")) -> list[dict[str, Any]]:
    """Mean and standard deviation over seeds of every numeric column, grouped by ``by``.

    Columns come out as ``<name>_mean`` and ``<name>_std``, plus ``episodes``.
    """
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(tuple(row[k] for k in by), []).append(row)
    out = []
    for key, members in groups.items():
        summary: dict[str, Any] = dict(zip(by, key))
        summary["episodes"] = len(members)
        for column, value in members[0].items():
            if column in by or column == "seed" or isinstance(value, (str, bool)) or value is None:
                continue
            values = np.array([m[column] for m in members], dtype=float)
            summary[f"{column}_mean"] = float(np.mean(values))
            summary[f"{column}_std"] = float(np.std(values))
        out.append(summary)
    return out
