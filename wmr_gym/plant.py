"""One control step of the plant: the velocity servo and the robot, integrated at the inner step.

The single env calls it with Python floats and :data:`~wmr_gym.model.SCALAR_OPS`; the vector env with numpy
arrays of shape ``(num_envs,)`` and ``numpy`` when numba is absent. :mod:`wmr_gym.kernel` repeats this loop, and
only this loop, numba-compiled over the same equation functions; a test holds the two to rounding.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from wmr_gym.model import RobotParams, disturbance_acceleration, pose_step, velocity_rate
from wmr_gym.servo import IdealServo


@dataclass
class PlantState:
    """The robot's state and what the last inner step applied to it (floats, or arrays for many robots).

    ``x, y, theta``: pose of the mass centre ``o``; ``v, w``: measured velocities ``eta``; ``tau1, tau2``: the
    generalized forces ``tau~`` of the last inner step; ``varpi1, varpi2``: the true disturbance acceleration
    of (7) at the last inner step.
    """

    x: Any = 0.0
    y: Any = 0.0
    theta: Any = 0.0
    v: Any = 0.0
    w: Any = 0.0
    tau1: Any = 0.0
    tau2: Any = 0.0
    varpi1: Any = 0.0
    varpi2: Any = 0.0


def advance(
    state: PlantState, servo: Any, disturbance: Any, params: Any, v_c: Any, w_c: Any, t0: Any, dt: float,
    substeps: int, robot: RobotParams, ops: Any,
) -> None:
    """Hold the command ``(v_c, w_c)`` for ``substeps`` inner steps of ``dt`` from time ``t0``, in place.

    Each inner step: the servo's forces from its state, the disturbance at the step's start, forward Euler on
    the reduced dynamics (7) and the servo's own state, and the exact constant-velocity pose step of (1) at
    the mean of the step's old and new velocity (second order in ``dt``).
    """
    x, y, th, v, w = state.x, state.y, state.theta, state.v, state.w
    d = robot.d
    force = disturbance.force
    if isinstance(servo, IdealServo):
        # eta = u_c at once, so the pose moves on one exact arc; the disturbance is reported, not applied.
        state.x, state.y, state.theta = pose_step(x, y, th, v_c, w_c, dt * substeps, d, ops)
        state.v, state.w = v_c * 1.0, w_c * 1.0
        state.tau1 = state.tau2 = v_c * 0.0
        t_last = t0 + (substeps - 1) * dt
        g1, g2, g3 = force(t_last, th, v_c, w_c, params, ops)
        state.varpi1, state.varpi2 = disturbance_acceleration(th, g1, g2, g3, robot, ops)
        return
    forces, update = servo.forces, servo.update
    tau1 = tau2 = p1 = p2 = 0.0
    for i in range(substeps):
        t = t0 + i * dt
        tau1, tau2 = forces(v_c, w_c, v, w)
        g1, g2, g3 = force(t, th, v_c, w_c, params, ops)
        p1, p2 = disturbance_acceleration(th, g1, g2, g3, robot, ops)
        a1, a2 = velocity_rate(tau1, tau2, p1, p2, robot)
        update(v_c, w_c, v, w, tau1, tau2, dt)
        v_next, w_next = v + dt * a1, w + dt * a2
        x, y, th = pose_step(x, y, th, 0.5 * (v + v_next), 0.5 * (w + w_next), dt, d, ops)
        v, w = v_next, w_next
    state.x, state.y, state.theta, state.v, state.w = x, y, th, v, w
    state.tau1, state.tau2, state.varpi1, state.varpi2 = tau1, tau2, p1, p2
