"""The wheeled mobile robot's equations, written once (paper section 2).

Every function here is pure and works component by component, so the same code serves three callers:

- the single environment, with Python floats and :data:`SCALAR_OPS` (fastest for one robot);
- the vector environment, with numpy arrays of shape ``(num_envs,)`` and ``numpy`` as ``ops``;
- the MPC's prediction model, with CasADi symbols and ``casadi`` as ``ops``.

``ops`` is any namespace with ``cos``, ``sin`` and ``fmax`` (``math``-like floats, ``numpy`` or ``casadi``; the
servos of :mod:`wmr_gym.servo` also need ``sqrt``);
:func:`clip_torque` also needs ``clip`` (numpy's, or :func:`clip_scalar` for floats).

Sign convention (docs/paper-notes.md): equation (6) has :math:`F(\\dot q) + \\tau_d` on its left-hand side, so
multiplying by :math:`S^T` gives :math:`\\varpi = -\\tilde M^{-1} S^T (F + \\tau_d)`. The paper prints
:math:`\\tilde M^{-1} S (F + \\tau_d)`; its ``S`` must be ``S^T`` for the sizes to agree and its sign is the
opposite of (6). We follow (6). The ESO does not care about the sign.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from types import SimpleNamespace
from typing import Any, Protocol

import numpy as np

from wmr_gym.validation import MAX_WEIGHT, check_nonnegative, check_parameter, check_positive, check_weights


def check_positive_number(name: str, value: Any) -> float:
    """``value`` as a float, if it is a finite positive real number (see :func:`wmr_gym.validation.check_positive`).

    :raises ValueError: naming ``name`` otherwise.
    """
    return check_positive(name, value)


def clip_scalar(x: float, low: float, high: float) -> float:
    """``x`` clipped to ``[low, high]`` for floats (``np.clip``'s counterpart in :data:`SCALAR_OPS`); NaN stays NaN."""
    return min(max(x, low), high)


#: Float operations for one robot: ``math`` is several times faster than numpy on scalars.
SCALAR_OPS = SimpleNamespace(cos=math.cos, sin=math.sin, fmax=max, clip=clip_scalar, sqrt=math.sqrt)


#: The fields of :class:`RobotParams` and their units.
_ROBOT_UNITS = {"m": "kg", "L": "m", "r": "m", "d": "m", "I0": "kg m^2", "a": "m/s"}


@dataclass(frozen=True)
class RobotParams:
    """Physical parameters of the robot (paper section 5, borrowed from Huang et al.).

    :param m: mass ``m`` [kg].
    :param L: half the wheelbase ``L`` [m].
    :param r: wheel radius ``r`` [m].
    :param d: distance ``d`` from the wheel axle's centre ``p`` to the mass centre ``o`` [m]; must be positive,
        since the diamond's ``b = a/d``.
    :param I0: moment of inertia ``I_0`` about ``o`` [kg m^2]; must exceed ``m d^2``.
    :param a: maximum linear speed of the driving wheels ``a`` [m/s], the diamond's half-width in ``v``.

    Every parameter is a real number in :data:`wmr_gym.validation.PARAMETER_RANGE` (so every bound derived from
    them is a finite float32); anything else raises a ``ValueError`` naming the field.
    """

    m: float = 4.0
    L: float = 0.3
    r: float = 0.1
    d: float = 0.25
    I0: float = 2.5
    a: float = 3.0

    def __post_init__(self) -> None:
        for name, unit in _ROBOT_UNITS.items():
            check_parameter(f"RobotParams.{name}", getattr(self, name), unit)
        if self.I0 <= self.m * self.d**2:
            raise ValueError(
                f"RobotParams needs I0 > m d^2 so that the reduced inertia I0 - m d^2 is positive; "
                f"got I0={self.I0}, m d^2={self.m * self.d**2}"
            )

    @cached_property
    def b(self) -> float:
        """Maximum angular speed ``b = a / d`` [rad/s], the diamond's half-width in ``w`` (25)."""
        return self.a / self.d

    @cached_property
    def reduced_inertia(self) -> float:
        """``I_0 - m d^2``, the second diagonal entry of ``M~`` in (7)."""
        return self.I0 - self.m * self.d**2

    @cached_property
    def rho(self) -> float:
        """``rho = a b / sqrt(a^2 + b^2)`` of the state constraint (32)."""
        return self.a * self.b / math.hypot(self.a, self.b)


# --- kinematics (1) -----------------------------------------------------------------------------------------


def kinematics(theta: Any, v: Any, w: Any, d: float, ops: Any = np) -> tuple[Any, Any, Any]:
    """Pose rate ``q' = S(q) eta`` of kinematics (1): ``x' = v cos th - d w sin th``, ``y' = v sin th + d w cos th``,
    ``th' = w``.

    :param theta: heading ``theta`` [rad].
    :param v: linear velocity ``v`` [m/s].
    :param w: angular velocity ``omega`` [rad/s].
    :param d: offset ``d`` of the mass centre [m].
    :param ops: namespace with ``cos`` and ``sin``.
    :return: ``(x', y', theta')``.
    """
    c, s = ops.cos(theta), ops.sin(theta)
    return v * c - d * w * s, v * s + d * w * c, w


def sinc(x: Any, ops: Any = np) -> Any:
    """``sin(x) / x`` with its limit 1 at 0, for floats (``SCALAR_OPS``) or numpy arrays (``numpy``).

    Below ``|x| = 0.01`` (every inner step of a robot turning under 20 rad/s at 1 kHz) the Taylor series to
    ``x^4`` is exact to 2e-15 and cheaper than a ``sin``.
    """
    if ops is np:
        return np.sinc(np.asarray(x) / np.pi)
    x2 = x * x
    if x2 < 1e-4:
        return 1.0 - x2 * (1.0 / 6.0 - x2 * (1.0 / 120.0))
    return ops.sin(x) / x


def pose_step(x: Any, y: Any, theta: Any, v: Any, w: Any, dt: float, d: float, ops: Any = np) -> tuple[Any, Any, Any]:
    """Exact step of kinematics (1) over ``dt`` with ``(v, w)`` held constant (zero-order hold).

    Over an arc of constant ``(v, w)`` the displacement of ``o`` points along the mid-step heading and is
    shortened by ``sinc(w dt / 2)``, for both the ``v`` and the ``d w`` terms of (1); so the step is the mid-point
    rule times that factor, and a constant command traces exactly the circle that (1) predicts.

    :return: the pose ``(x, y, theta)`` after ``dt``.
    """
    half_turn = 0.5 * w * dt
    dx, dy, _ = kinematics(theta + half_turn, v, w, d, ops)
    shrink = sinc(half_turn, ops) * dt
    return x + shrink * dx, y + shrink * dy, theta + w * dt


# --- reduced dynamics (7) and the torque map --------------------------------------------------------------


class MassParams(Protocol):
    """What the dynamics read from a robot: a :class:`RobotParams`, or a
    :class:`wmr_gym.plant.PlantParams` (floats, or one array per field for many robots)."""

    @property
    def m(self) -> Any: ...

    @property
    def reduced_inertia(self) -> Any: ...

    @property
    def d(self) -> Any: ...

    @property
    def r(self) -> Any: ...

    @property
    def L(self) -> Any: ...


def velocity_rate(tau1: Any, tau2: Any, varpi1: Any, varpi2: Any, robot: MassParams) -> tuple[Any, Any]:
    """Reduced dynamics (7): ``eta' = M~^-1 tau~ + varpi`` with ``M~ = diag(m, I0 - m d^2)``.

    :param tau1: generalized force ``tau_1`` driving ``v`` [N].
    :param tau2: generalized torque ``tau_2`` driving ``w`` [N m].
    :param varpi1: disturbance acceleration ``varpi_1`` [m/s^2].
    :param varpi2: disturbance acceleration ``varpi_2`` [rad/s^2].
    :return: ``(v', w')``.
    """
    return tau1 / robot.m + varpi1, tau2 / robot.reduced_inertia + varpi2


def generalized_forces(tau_l: Any, tau_r: Any, robot: MassParams) -> tuple[Any, Any]:
    """``tau~ = (1/r) [[1, 1], [L, -L]] tau`` of (7), from the wheel torques ``(tau_l, tau_r)``."""
    return (tau_l + tau_r) / robot.r, robot.L * (tau_l - tau_r) / robot.r


def wheel_torques(tau1: Any, tau2: Any, robot: MassParams) -> tuple[Any, Any]:
    """Inverse of :func:`generalized_forces`: wheel torques ``(tau_l, tau_r)`` that produce ``(tau_1, tau_2)``."""
    return 0.5 * robot.r * (tau1 + tau2 / robot.L), 0.5 * robot.r * (tau1 - tau2 / robot.L)


def clip_torque(tau: Any, limit: Any, ops: Any = np) -> Any:
    """``tau`` clipped to ``[-limit, limit]`` (a wheel's torque saturation); NaN stays NaN.

    ``ops`` needs ``clip``: numpy's, or :func:`clip_scalar` in :data:`SCALAR_OPS` and the kernel's ops.
    """
    return ops.clip(tau, -limit, limit)


def disturbance_acceleration(
    theta: Any, g1: Any, g2: Any, g3: Any, robot: MassParams, ops: Any = np
) -> tuple[Any, Any]:
    """Total disturbance ``varpi = -M~^-1 S(q)^T (F + tau_d)`` entering (7), from the generalized disturbance
    force ``g = F(q') + tau_d`` of (6) (three components, world frame ``x``, ``y`` and ``theta``).

    See the module docstring for the sign and the transpose.
    """
    c, s = ops.cos(theta), ops.sin(theta)
    along = c * g1 + s * g2
    turn = robot.d * (c * g2 - s * g1) + g3
    return -along / robot.m, -turn / robot.reduced_inertia


# --- tracking error (2)-(3) and its dynamics (4)-(5) ----------------------------------------------------------


def wrap_angle(angle: Any) -> Any:
    """Wrap an angle to ``(-pi, pi]`` (floats or numpy arrays)."""
    wrapped = np.remainder(np.asarray(angle, dtype=float) + np.pi, 2.0 * np.pi) - np.pi
    wrapped = np.where(wrapped == -np.pi, np.pi, wrapped)
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def wrap_angle_scalar(angle: float) -> float:
    """:func:`wrap_angle` for one float, without numpy's overhead."""
    wrapped = math.fmod(angle + math.pi, 2.0 * math.pi)
    if wrapped <= 0.0:
        wrapped += 2.0 * math.pi
    return wrapped - math.pi


def tracking_error(x: Any, y: Any, theta: Any, x_r: Any, y_r: Any, theta_r: Any, ops: Any = np) -> tuple[Any, Any, Any]:
    """State-following error (2)-(3) in the robot's frame: ``xi_e = R(theta)(xi_r - xi)``,
    ``theta_e = theta_r - theta`` (not wrapped here: wrap with :func:`wrap_angle` where an angle is reported).

    :return: ``(x_e, y_e, theta_e)``.
    """
    c, s = ops.cos(theta), ops.sin(theta)
    dx, dy = x_r - x, y_r - y
    return c * dx + s * dy, -s * dx + c * dy, theta_r - theta


def kinematic_error_control(
    theta_e: Any, v_c: Any, w_c: Any, v_r: Any, w_r: Any, d: float, ops: Any = np
) -> tuple[Any, Any]:
    """Kinematic error controller ``u_e`` of (5):
    ``u_e1 = -v_c + v_r cos th_e - d w_r sin th_e``, ``u_e2 = -d w_c + v_r sin th_e + d w_r cos th_e``."""
    c, s = ops.cos(theta_e), ops.sin(theta_e)
    return -v_c + v_r * c - d * w_r * s, -d * w_c + v_r * s + d * w_r * c


def error_dynamics(
    x_e: Any, y_e: Any, theta_e: Any, v_c: Any, w_c: Any, v_r: Any, w_r: Any, d: float, ops: Any = np
) -> tuple[Any, Any, Any]:
    """Error dynamics (4)-(5) with the heading error the paper leaves out:
    ``xi_e' = [[0, w_c], [-w_c, 0]] xi_e + u_e``, ``theta_e' = w_r - w_c``.

    This is the MPC's prediction model; it assumes the inner loop makes ``eta = u_c``.
    """
    u_e1, u_e2 = kinematic_error_control(theta_e, v_c, w_c, v_r, w_r, d, ops)
    return w_c * y_e + u_e1, -w_c * x_e + u_e2, w_r - w_c


def stage_cost(x_e: Any, y_e: Any, u_e1: Any, u_e2: Any, p: tuple[float, float], r: tuple[float, float]) -> Any:
    """Stage cost ``L = ||xi_e||_P^2 + ||u_e||_R^2`` of (26) with ``P = diag(p)``, ``R = diag(r)``."""
    return p[0] * x_e * x_e + p[1] * y_e * y_e + r[0] * u_e1 * u_e1 + r[1] * u_e2 * u_e2


# --- the diamond (25) and the normalized action --------------------------------------------------------------


def diamond_to_velocity(s1: Any, s2: Any, robot: RobotParams) -> tuple[Any, Any]:
    """Exact linear map of the normalized square ``[-1, 1]^2`` onto the diamond (25):
    ``v_c = a (s1 + s2) / 2``, ``w_c = b (s1 - s2) / 2``, so ``|v_c|/a + |w_c|/b = max(|s1|, |s2|)``."""
    return 0.5 * robot.a * (s1 + s2), 0.5 * robot.b * (s1 - s2)


def velocity_to_diamond(v_c: Any, w_c: Any, robot: RobotParams) -> tuple[Any, Any]:
    """Inverse of :func:`diamond_to_velocity`: ``s1 = v_c/a + w_c/b``, ``s2 = v_c/a - w_c/b``."""
    return v_c / robot.a + w_c / robot.b, v_c / robot.a - w_c / robot.b


def constraint_value(v_c: Any, w_c: Any, robot: RobotParams) -> Any:
    """``|v_c|/a + |w_c|/b``: at most 1 inside the diamond (25)."""
    return abs(v_c) / robot.a + abs(w_c) / robot.b


def project_onto_diamond(v_c: Any, w_c: Any, robot: RobotParams) -> tuple[Any, Any]:
    """Euclidean projection of commands onto the diamond (25), in physical units (numpy arrays or floats).

    Points inside are returned unchanged. Outside, the nearest point lies on the edge facing the point's
    quadrant (a segment from ``(a, 0)`` to ``(0, b)`` after folding by symmetry) or on one of its ends.
    """
    v = np.asarray(v_c, dtype=float)
    w = np.asarray(w_c, dtype=float)
    a, b = robot.a, robot.b
    av, aw = np.abs(v), np.abs(w)
    inside = av / a + aw / b <= 1.0
    # Project (av, aw) onto the segment from (a, 0) to (0, b), parameter clipped to [0, 1]:
    # lam = ((av - a)(-a) + aw b) / (a^2 + b^2), written with weights below 1 on av/a and aw/b so that a huge
    # finite command (1e308) cannot overflow to inf - inf.
    p, q = a * a / (a * a + b * b), b * b / (a * a + b * b)
    lam = np.clip(p * (1.0 - av / a) + q * (aw / b), 0.0, 1.0)
    pv = np.where(inside, av, a - lam * a)
    pw = np.where(inside, aw, lam * b)
    pv, pw = np.copysign(pv, v), np.copysign(pw, w)
    if np.ndim(pv) == 0:
        return float(pv), float(pw)
    return pv, pw


@dataclass(frozen=True)
class CostWeights:
    """Weights of the paper's cost (26): stage cost ``||xi_e||_P^2 + ||u_e||_R^2`` and terminal penalty
    ``terminal ||xi_e(t+T)||^2`` (``terminal = 1/2`` in the paper).

    :param P: diagonal of ``P`` (section 5: ``diag(0.1, 0.1)``).
    :param R: diagonal of ``R`` (section 5: ``diag(0.2, 0.4)``).
    :param terminal: weight of the terminal penalty ``g``.

    Each weight is a real number in ``[0, MAX_WEIGHT]`` (:mod:`wmr_gym.validation`), ``P`` and ``R`` two of
    them; anything else raises a ``ValueError`` naming the field.
    """

    P: tuple[float, float] = (0.1, 0.1)
    R: tuple[float, float] = (0.2, 0.4)
    terminal: float = 0.5

    def __post_init__(self) -> None:
        check_weights("CostWeights.P", self.P, 2, "(weights of x_e, y_e) >= 0")
        check_weights("CostWeights.R", self.R, 2, "(weights of u_e1, u_e2) >= 0")
        check_nonnegative("CostWeights.terminal", self.terminal, high=MAX_WEIGHT)
