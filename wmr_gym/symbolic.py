"""The robot's model as CasADi Functions, for building your own MPC, observer or analysis.

Every Function here is built from the numeric functions of :mod:`wmr_gym.model` called with ``ops=casadi``, so
the symbolic model and the simulated plant are the same equations, not two copies. The robot's parameters
(:class:`~wmr_gym.model.RobotParams`) and the cost's weights (:class:`~wmr_gym.model.CostWeights`) are baked in
as constants. All Functions are built on ``SX`` and take ``SX``, ``MX``, ``DM`` or numpy arguments; each input and
output has a name (``f.name_in()``, ``f.name_out()``), so they can also be called with keywords.

The Functions (CasADi name in parentheses), inputs -> outputs:

- :func:`dynamics` (``wmr_dynamics``): ``q[3], eta[2], tau[2], varpi[2] -> q_dot[3], eta_dot[2]``, kinematics (1)
  and reduced dynamics (7);
- :func:`dynamics_step` (``wmr_dynamics_step``): the same inputs ``-> q_next[3], eta_next[2]``, one RK4 step;
- :func:`tracking_error` (``wmr_tracking_error``): ``q[3], q_r[3] -> q_e[3]``, the error (2)-(3);
- :func:`error_dynamics` (``wmr_error_dynamics``): ``q_e[3], u[2], u_r[2] -> q_e_dot[3]``, (4)-(5);
- :func:`stage_cost` (``wmr_stage_cost``): ``q_e[3], u[2], u_r[2] -> L[1]``, (26);
- :func:`error_step` (``wmr_error_step``): ``q_e[3], u[2], u_r0[2], u_r1[2] -> q_e_next[3], cost[1]`` (with
  ``residuals=True`` also ``r[16]``, ``cost = ||r||^2``), RK4 of (4)-(5) with (26) integrated alongside.

The vectors, in this order:

- ``q = (x, y, theta)``: the pose of the mass centre ``o`` [m, m, rad]; ``eta = (v, w)`` [m/s, rad/s];
- ``tau = (tau_1, tau_2)``: the generalized force [N] and torque [N m] of (7) (:func:`wmr_gym.model.wheel_torques`
  maps them to wheel torques); ``varpi = (varpi_1, varpi_2)``: the disturbance acceleration of (7)
  [m/s^2, rad/s^2];
- ``q_e = (x_e, y_e, theta_e)``: the tracking error (2)-(3), position in the robot's frame [m], heading [rad]
  (not wrapped);
- ``u``: the command. With ``command="velocity"`` (default) it is ``u_c = (v_c, w_c)`` [m/s, rad/s]; with
  ``command="normalized"`` it is the env's action ``s = (s1, s2)`` in ``[-1, 1]^2``, mapped onto the diamond (25)
  by :func:`wmr_gym.model.diamond_to_velocity` (so box bounds on ``s`` are exactly the input constraint);
- ``u_r = (v_r, w_r)``: the reference velocity [m/s, rad/s].

The error dynamics are the MPC's prediction model: they assume the inner loop makes ``eta = u_c``. The error step
is the baseline MPC's discretization: one RK4 step of ``dt`` with ``u`` held and ``u_r`` linear from ``u_r0`` to
``u_r1`` over the step, the stage cost (26) integrated by the same RK4 as a quadrature (``cost`` = the integral of
``L`` over the step).

Example, a one-step prediction and its Jacobian::

    >>> import casadi as ca
    >>> from wmr_gym import symbolic
    >>> step = symbolic.error_step(dt=0.1)
    >>> q_e_next, cost = step([0.1, -0.2, 0.05], [1.0, 0.2], [1.0, 0.0], [1.0, 0.0])
    >>> jac = step.factory("step_jacobian", ["q_e", "u", "u_r0", "u_r1"], ["jac:q_e_next:q_e", "jac:q_e_next:u"])
"""

from __future__ import annotations

import math
from typing import NamedTuple

import casadi as ca
import numpy as np

from wmr_gym import model
from wmr_gym.model import CostWeights, RobotParams
from wmr_gym.validation import check_choice, check_instance, check_positive

__all__ = [
    "COMMANDS",
    "RK4_WEIGHTS",
    "SymbolicModel",
    "dynamics",
    "dynamics_step",
    "error_dynamics",
    "error_step",
    "stage_cost",
    "symbolic_model",
    "tracking_error",
]

#: What the command input ``u`` of the error Functions is: ``(v_c, w_c)`` or the normalized action ``s``.
COMMANDS = ("velocity", "normalized")


def _robot(robot: RobotParams | None) -> RobotParams:
    return RobotParams() if robot is None else check_instance("robot", robot, RobotParams, "a wmr_gym.RobotParams")


def _weights(weights: CostWeights | None) -> CostWeights:
    return (
        CostWeights() if weights is None else check_instance("weights", weights, CostWeights, "a wmr_gym.CostWeights")
    )


def _command(u: ca.SX, command: str, robot: RobotParams) -> tuple[ca.SX, ca.SX]:
    check_choice("command", command, COMMANDS)
    if command == "normalized":
        return model.diamond_to_velocity(u[0], u[1], robot)
    return u[0], u[1]


def _u_name(command: str) -> str:
    return "s" if command == "normalized" else "u_c"


def dynamics(robot: RobotParams | None = None) -> ca.Function:
    """``wmr_dynamics``: the robot's rate, kinematics (1) and reduced dynamics (7).

    ``(q[3], eta[2], tau[2], varpi[2]) -> (q_dot[3], eta_dot[2])`` with ``q_dot = S(q) eta`` and
    ``eta_dot = M~^-1 tau + varpi``, ``M~ = diag(m, I0 - m d^2)``.
    """
    robot = _robot(robot)
    q, eta, tau, varpi = ca.SX.sym("q", 3), ca.SX.sym("eta", 2), ca.SX.sym("tau", 2), ca.SX.sym("varpi", 2)
    q_dot = model.kinematics(q[2], eta[0], eta[1], robot.d, ca)
    eta_dot = model.velocity_rate(tau[0], tau[1], varpi[0], varpi[1], robot)
    return ca.Function(
        "wmr_dynamics",
        [q, eta, tau, varpi],
        [ca.vertcat(*q_dot), ca.vertcat(*eta_dot)],
        ["q", "eta", "tau", "varpi"],
        ["q_dot", "eta_dot"],
    )


def dynamics_step(dt: float, robot: RobotParams | None = None) -> ca.Function:
    """``wmr_dynamics_step``: one RK4 step of ``dt`` [s] of :func:`dynamics` with ``tau`` and ``varpi`` held.

    ``(q[3], eta[2], tau[2], varpi[2]) -> (q_next[3], eta_next[2])``. (The simulator integrates the same
    equations by forward Euler on ``eta`` and an exact arc on ``q`` at 1 kHz; this is a smooth discretization for
    model-based design, not the simulator's integrator.)
    """
    dt = check_positive("dt", dt, unit="s")
    f = dynamics(robot)
    q, eta, tau, varpi = ca.SX.sym("q", 3), ca.SX.sym("eta", 2), ca.SX.sym("tau", 2), ca.SX.sym("varpi", 2)
    x = ca.vertcat(q, eta)

    def rate(x: ca.SX) -> ca.SX:
        return ca.vertcat(*f(x[:3], x[3:], tau, varpi))

    k1 = rate(x)
    k2 = rate(x + 0.5 * dt * k1)
    k3 = rate(x + 0.5 * dt * k2)
    k4 = rate(x + dt * k3)
    x_next = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(
        "wmr_dynamics_step",
        [q, eta, tau, varpi],
        [x_next[:3], x_next[3:]],
        ["q", "eta", "tau", "varpi"],
        ["q_next", "eta_next"],
    )


def tracking_error() -> ca.Function:
    """``wmr_tracking_error``: ``(q[3], q_r[3]) -> q_e[3]``, the error (2)-(3) of the pose ``q`` against the
    reference ``q_r``: ``xi_e = R(theta) (xi_r - xi)``, ``theta_e = theta_r - theta`` (not wrapped)."""
    q, q_r = ca.SX.sym("q", 3), ca.SX.sym("q_r", 3)
    q_e = model.tracking_error(q[0], q[1], q[2], q_r[0], q_r[1], q_r[2], ca)
    return ca.Function("wmr_tracking_error", [q, q_r], [ca.vertcat(*q_e)], ["q", "q_r"], ["q_e"])


def error_dynamics(robot: RobotParams | None = None, command: str = "velocity") -> ca.Function:
    """``wmr_error_dynamics``: ``(q_e[3], u[2], u_r[2]) -> q_e_dot[3]``, the error dynamics (4)-(5)
    ``xi_e' = [[0, w_c], [-w_c, 0]] xi_e + u_e`` with the heading's ``theta_e' = w_r - w_c``.

    :param command: ``"velocity"`` (``u = (v_c, w_c)``) or ``"normalized"`` (``u = s``, the env's action).
    """
    robot = _robot(robot)
    q_e, u, u_r = ca.SX.sym("q_e", 3), ca.SX.sym(_u_name(command), 2), ca.SX.sym("u_r", 2)
    v_c, w_c = _command(u, command, robot)
    rate = model.error_dynamics(q_e[0], q_e[1], q_e[2], v_c, w_c, u_r[0], u_r[1], robot.d, ca)
    return ca.Function("wmr_error_dynamics", [q_e, u, u_r], [ca.vertcat(*rate)], ["q_e", "u", "u_r"], ["q_e_dot"])


def stage_cost(
    robot: RobotParams | None = None, weights: CostWeights | None = None, command: str = "velocity"
) -> ca.Function:
    """``wmr_stage_cost``: ``(q_e[3], u[2], u_r[2]) -> L[1]``, the stage cost (26)
    ``L = ||xi_e||_P^2 + ||u_e||_R^2`` with ``u_e`` the kinematic error control of (5). The env's reward is minus
    its integral over the control step.

    :param weights: ``P`` and ``R`` (the terminal weight is not used here); the paper's by default.
    """
    robot, weights = _robot(robot), _weights(weights)
    q_e, u, u_r = ca.SX.sym("q_e", 3), ca.SX.sym(_u_name(command), 2), ca.SX.sym("u_r", 2)
    v_c, w_c = _command(u, command, robot)
    u_e1, u_e2 = model.kinematic_error_control(q_e[2], v_c, w_c, u_r[0], u_r[1], robot.d, ca)
    cost = model.stage_cost(q_e[0], q_e[1], u_e1, u_e2, weights.P, weights.R)
    return ca.Function("wmr_stage_cost", [q_e, u, u_r], [cost], ["q_e", "u", "u_r"], ["L"])


#: RK4's quadrature weights (times ``dt``) of its four evaluation points.
RK4_WEIGHTS = (1.0 / 6.0, 2.0 / 6.0, 2.0 / 6.0, 1.0 / 6.0)


def error_step(
    dt: float,
    robot: RobotParams | None = None,
    weights: CostWeights | None = None,
    command: str = "velocity",
    residuals: bool = False,
) -> ca.Function:
    """``wmr_error_step``: ``(q_e[3], u[2], u_r0[2], u_r1[2]) -> (q_e_next[3], cost[1])``, one RK4 step of ``dt``
    [s] of :func:`error_dynamics` with ``u`` held and ``u_r`` linear from ``u_r0`` (start) to ``u_r1`` (end),
    and the integral of :func:`stage_cost` over the step by the same RK4 (a quadrature state).

    This is the baseline MPC's stage (its prediction (30) over one shooting interval), the same arithmetic in the
    same order: an MPC over ``N`` stages chains it ``N`` times with ``u_r`` at the ``N + 1`` nodes.

    :param residuals: add a third output ``r[16]``, the cost's least-squares residuals with ``cost = ||r||^2``:
        at each RK4 point ``i`` (in order), ``sqrt(dt c_i) (sqrt(P1) x_e, sqrt(P2) y_e, sqrt(R1) u_e1, sqrt(R2)
        u_e2)`` with ``c = (1, 2, 2, 1)/6`` (:data:`RK4_WEIGHTS`), for a Gauss-Newton Hessian ``2 J_r^T J_r``.
    """
    dt = check_positive("dt", dt, unit="s")
    robot, weights = _robot(robot), _weights(weights)
    d = robot.d
    xs, u = ca.SX.sym("q_e", 3), ca.SX.sym(_u_name(command), 2)
    ur0, ur1 = ca.SX.sym("u_r0", 2), ca.SX.sym("u_r1", 2)
    v_c, w_c = _command(u, command, robot)

    def rate(x: ca.SX, ur: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        dx = model.error_dynamics(x[0], x[1], x[2], v_c, w_c, ur[0], ur[1], d, ca)
        u_e1, u_e2 = model.kinematic_error_control(x[2], v_c, w_c, ur[0], ur[1], d, ca)
        return (
            ca.vertcat(*dx),
            model.stage_cost(x[0], x[1], u_e1, u_e2, weights.P, weights.R),
            ca.vertcat(x[0], x[1], u_e1, u_e2),
        )

    urm = 0.5 * (ur0 + ur1)
    k1, q1, z1 = rate(xs, ur0)
    k2, q2, z2 = rate(xs + 0.5 * dt * k1, urm)
    k3, q3, z3 = rate(xs + 0.5 * dt * k2, urm)
    k4, q4, z4 = rate(xs + dt * k3, ur1)
    x_next = xs + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    q = dt / 6.0 * (q1 + 2 * q2 + 2 * q3 + q4)
    outputs, names = [x_next, q], ["q_e_next", "cost"]
    if residuals:
        # stage_cost is sum_j W_j z_j^2 with W = (P1, P2, R1, R2): its residual is sqrt(W) z.
        scale = ca.DM(np.sqrt(np.array([*weights.P, *weights.R], dtype=float)))
        outputs.append(ca.vertcat(*[math.sqrt(dt * c) * scale * z for c, z in zip(RK4_WEIGHTS, (z1, z2, z3, z4))]))
        names.append("r")
    return ca.Function("wmr_error_step", [xs, u, ur0, ur1], outputs, ["q_e", "u", "u_r0", "u_r1"], names)


class SymbolicModel(NamedTuple):
    """All the Functions of this module for one robot, cost and step (see :func:`symbolic_model`)."""

    dynamics: ca.Function
    dynamics_step: ca.Function
    tracking_error: ca.Function
    error_dynamics: ca.Function
    stage_cost: ca.Function
    error_step: ca.Function


def symbolic_model(
    dt: float, robot: RobotParams | None = None, weights: CostWeights | None = None, command: str = "velocity"
) -> SymbolicModel:
    """Every Function of this module at once, for ``robot`` (the paper's by default), ``weights`` and a
    discretization step ``dt`` [s] (the MPC's stage length, 0.1 s by default there)."""
    return SymbolicModel(
        dynamics(robot),
        dynamics_step(dt, robot),
        tracking_error(),
        error_dynamics(robot, command),
        stage_cost(robot, weights, command),
        error_step(dt, robot, weights, command),
    )
