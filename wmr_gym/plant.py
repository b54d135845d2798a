"""One control step of the plant: the velocity servo and the robot, integrated at the inner step.

Both envs step with :mod:`wmr_gym.kernel`, which repeats this loop, and only this loop, numba-compiled over the
same equation functions, where it applies (numba installed, built-in servo and disturbance); tests hold the two
to rounding. Elsewhere they call this function: the single env with Python floats and
:data:`~wmr_gym.model.SCALAR_OPS`, the vector env with numpy arrays of shape ``(num_envs,)`` and ``numpy``.

Nominal and true plant. The servo is built and tuned for the nominal robot (the ``robot`` argument): its output
is a generalized force ``tau~`` of the nominal model (7). By default the plant *is* the nominal robot and
``tau~`` acts on it directly. Three options, each off by default, and off exactly (the same arithmetic as
without them, so bit-identical trajectories):

- ``plant``: the true robot's :class:`PlantParams` (``m``, ``I0 - m d^2``, ``d``, ``r``, ``L``; floats, or one array
  per parameter for many robots). The servo's ``tau~`` becomes wheel torques through the nominal ``r``, ``L`` (the
  controller's own conversion), and the true plant feels those wheel torques through its own ``r``, ``L``; its
  mass, inertia and ``d`` set the dynamics (7), the disturbance's map and the kinematics (1).
- ``torque_limit``: ``(left, right)`` wheel torque saturation [N m]. The wheel torques are clipped before they
  act; in an inner step where the limit binds, the servo's ``update`` (ADRC: the ESO) gets the applied, clipped
  torques back in nominal generalized coordinates, so the observer does not wind up (the PI servo's integral has
  no anti-windup); where it does not bind nothing changes, so a limit that never binds is bit-identical to none.
  ``PlantState.saturated`` says whether the limit bound in any inner step of the control step.
- ``servo_noise``: pre-drawn measurement noise added to the ``(v, w)`` the servo sees (encoder noise) in each
  inner step; the plant itself integrates the true velocity. The caller draws it (from the env's generators):
  shape ``(substeps, 2)`` for one robot, ``(num_envs, substeps, 2)`` for many; ``[..., i, 0]`` is inner step
  ``i``'s noise on ``v`` [m/s], ``[..., i, 1]`` on ``w`` [rad/s].

Whatever the options, ``PlantState.tau_l, tau_r`` are the wheel torques applied in the last inner step (with no
option, ``wheel_torques(tau1, tau2, robot)``, computed once per control step).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple, Sequence

import numpy as np

from wmr_gym.disturbances import Disturbance
from wmr_gym.model import (
    RobotParams,
    disturbance_acceleration,
    generalized_forces,
    pose_step,
    velocity_rate,
    wheel_torques,
)
from wmr_gym.servo import Servo


class PlantParams(NamedTuple):
    """The parameters the integrator reads from a robot, as a tuple: floats for one robot, or one float64 array
    of shape ``(num_envs,)`` per field for many (lane ``k`` is robot ``k``'s true plant).

    It duck-types :class:`~wmr_gym.model.RobotParams` for the model's functions (``m``, ``reduced_inertia``,
    ``d``, ``r``, ``L``). Build it with :func:`plant_params` and, per lane, :func:`stack_plant_params`.
    """

    m: Any
    reduced_inertia: Any
    d: Any
    r: Any
    L: Any


def plant_params(robot: RobotParams) -> PlantParams:
    """The :class:`PlantParams` of ``robot`` (floats): ``m``, ``I0 - m d^2``, ``d``, ``r``, ``L``."""
    return PlantParams(float(robot.m), float(robot.reduced_inertia), float(robot.d), float(robot.r), float(robot.L))


def stack_plant_params(robots: Sequence[RobotParams | PlantParams]) -> PlantParams:
    """Per-lane :class:`PlantParams`: field ``f`` is the float64 array of ``robots[k]``'s ``f`` over ``k``."""
    rows = [plant_params(r) if isinstance(r, RobotParams) else r for r in robots]
    return PlantParams(*(np.array([float(getattr(r, f)) for r in rows]) for f in PlantParams._fields))


@dataclass
class PlantState:
    """The robot's state and what the last inner step applied to it (floats, or arrays for many robots).

    ``x, y, theta``: pose of the mass centre ``o``; ``v, w``: true velocities ``eta``; ``tau1, tau2``: the
    generalized forces ``tau~`` of the last inner step in the nominal model's coordinates, as applied (after a
    torque limit; what the servo's ``update`` was given); ``varpi1, varpi2``: the true disturbance acceleration
    of (7) at the last inner step; ``tau_l, tau_r``: the wheel torques applied in the last inner step [N m];
    ``saturated``: whether a torque limit bound in any inner step of the last control step (bool, or a bool
    array).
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
    tau_l: Any = 0.0
    tau_r: Any = 0.0
    saturated: Any = False

    @classmethod
    def zeros(cls, n: int) -> PlantState:
        """A state of ``n`` robots at rest at the origin: float64 arrays of shape ``(n,)`` for every field and a bool
        array for ``saturated`` (what :class:`wmr_gym.kernel.KernelPlant` writes in place)."""
        x, y, theta, v, w, tau1, tau2, varpi1, varpi2, tau_l, tau_r = (np.zeros(n) for _ in range(11))
        return cls(x, y, theta, v, w, tau1, tau2, varpi1, varpi2, tau_l, tau_r, saturated=np.zeros(n, dtype=bool))


def _noise_columns(servo_noise: Any, substeps: int) -> tuple[Any, Any]:
    """Inner step ``i``'s noise on ``v`` and on ``w`` as ``nv[i]``, ``nw[i]`` (floats for one robot, lane
    arrays for many)."""
    noise = np.asarray(servo_noise, dtype=float)
    if noise.ndim == 2 and noise.shape == (substeps, 2):
        return noise[:, 0].tolist(), noise[:, 1].tolist()
    if noise.ndim == 3 and noise.shape[1:] == (substeps, 2):
        return noise[:, :, 0].T, noise[:, :, 1].T
    raise ValueError(
        f"servo_noise must have shape (substeps, 2) = ({substeps}, 2) for one robot or "
        f"(num_envs, {substeps}, 2) for many, got {noise.shape}"
    )


def advance(
    state: PlantState,
    servo: Servo,
    disturbance: Disturbance,
    params: Any,
    v_c: Any,
    w_c: Any,
    t0: Any,
    dt: float,
    substeps: int,
    robot: RobotParams,
    ops: Any,
    plant: PlantParams | None = None,
    torque_limit: tuple[Any, Any] | None = None,
    servo_noise: Any = None,
) -> None:
    """Hold the command ``(v_c, w_c)`` for ``substeps`` inner steps of ``dt`` from time ``t0``, in place.

    Each inner step: the servo's forces from its state (and the measured, possibly noisy, velocity), the
    disturbance at the step's start, forward Euler on the reduced dynamics (7) and the servo's own state, and the
    exact constant-velocity pose step of (1) at the mean of the step's old and new velocity (second order in
    ``dt``).

    :param servo: a :class:`~wmr_gym.servo.Servo`, built for the nominal ``robot``.
    :param robot: the nominal robot (the servo's model; its ``r``, ``L`` convert the servo's forces to wheel
        torques).
    :param plant: the true plant's :class:`PlantParams`, or None when the plant is the nominal robot. Pass None,
        not ``plant_params(robot)``, for the nominal plant: the conversion through the wheels costs rounding.
    :param torque_limit: ``(left, right)`` wheel torque limits [N m] (positive), or None.
    :param servo_noise: the servo's velocity measurement noise, see the module docstring, or None.
    """
    x, y, th, v, w = state.x, state.y, state.theta, state.v, state.w
    true = robot if plant is None else plant
    d = true.d
    force = disturbance.force
    if servo.is_ideal:
        # eta = u_c at once, so the pose moves on one exact arc; the disturbance is reported, not applied.
        state.x, state.y, state.theta = pose_step(x, y, th, v_c, w_c, dt * substeps, d, ops)
        state.v, state.w = v_c * 1.0, w_c * 1.0
        state.tau1 = state.tau2 = state.tau_l = state.tau_r = v_c * 0.0
        state.saturated = np.zeros(np.shape(v_c), bool) if ops is np else False
        t_last = t0 + (substeps - 1) * dt
        g1, g2, g3 = force(t_last, th, v_c, w_c, params, ops)
        state.varpi1, state.varpi2 = disturbance_acceleration(th, g1, g2, g3, true, ops)
        return
    forces, update = servo.forces, servo.update
    tau1 = tau2 = p1 = p2 = 0.0
    if plant is None and torque_limit is None and servo_noise is None:
        # Every option off: the nominal plant feels the servo's forces directly.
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
        state.tau_l, state.tau_r = wheel_torques(tau1, tau2, robot)
        state.saturated = np.zeros(np.shape(x), bool) if ops is np else False
        return

    noisy = servo_noise is not None
    if noisy:
        nv, nw = _noise_columns(servo_noise, substeps)
    limited = torque_limit is not None
    if torque_limit is not None:
        limit_l, limit_r = torque_limit
        low_l, low_r = -limit_l, -limit_r
        clip = ops.clip
    scalar = ops is not np
    convert = limited or plant is not None
    saturated: Any = np.zeros(np.shape(x), bool) if ops is np else False
    tau_l = tau_r = 0.0
    for i in range(substeps):
        t = t0 + i * dt
        if noisy:
            vm, wm = v + nv[i], w + nw[i]
        else:
            vm, wm = v, w
        tau1, tau2 = forces(v_c, w_c, vm, wm)
        f1, f2 = tau1, tau2
        if convert:
            # The controller's conversion to wheel torques (nominal r, L), the motors' limit, the true wheels.
            tau_l, tau_r = wheel_torques(tau1, tau2, robot)
            if limited:
                # model.clip_torque, inlined (this runs 1000 times per simulated second; a test holds them equal).
                clipped_l, clipped_r = clip(tau_l, low_l, limit_l), clip(tau_r, low_r, limit_r)
                # Where the limit bound, the applied forces in the servo's coordinates (what its update gets);
                # elsewhere the servo's own, untouched: a limit that never binds changes nothing.
                if scalar:
                    if clipped_l != tau_l or clipped_r != tau_r:
                        saturated = True
                        tau_l, tau_r = clipped_l, clipped_r
                        tau1, tau2 = f1, f2 = generalized_forces(tau_l, tau_r, robot)
                else:
                    hit = (clipped_l != tau_l) | (clipped_r != tau_r)
                    if hit.any():
                        saturated = saturated | hit
                        applied1, applied2 = generalized_forces(clipped_l, clipped_r, robot)
                        tau1, tau2 = f1, f2 = np.where(hit, applied1, tau1), np.where(hit, applied2, tau2)
                        tau_l, tau_r = clipped_l, clipped_r
            if plant is not None:
                f1, f2 = generalized_forces(tau_l, tau_r, true)
        g1, g2, g3 = force(t, th, v_c, w_c, params, ops)
        p1, p2 = disturbance_acceleration(th, g1, g2, g3, true, ops)
        a1, a2 = velocity_rate(f1, f2, p1, p2, true)
        update(v_c, w_c, vm, wm, tau1, tau2, dt)
        v_next, w_next = v + dt * a1, w + dt * a2
        x, y, th = pose_step(x, y, th, 0.5 * (v + v_next), 0.5 * (w + w_next), dt, d, ops)
        v, w = v_next, w_next
    state.x, state.y, state.theta, state.v, state.w = x, y, th, v, w
    state.tau1, state.tau2, state.varpi1, state.varpi2 = tau1, tau2, p1, p2
    if not convert:
        tau_l, tau_r = wheel_torques(tau1, tau2, robot)
    state.tau_l, state.tau_r, state.saturated = tau_l, tau_r, saturated
