"""Velocity servos: the inner loop that turns the command ``u_c = (v_c, w_c)`` into generalized forces ``tau~``.

``ADRCServo`` is the paper's inner loop (section 3): per channel an extended state observer (12)-(13) and a
nonlinear state error feedback (20). ``PIServo`` is a plain PI loop of similar small-signal bandwidth with no
disturbance estimate, to show what the ESO buys. ``IdealServo`` makes ``eta = u_c`` at once: the purely
kinematic robot.

Every servo works on Python floats (one robot) and on numpy arrays of shape ``(num_envs,)`` (many robots) with
the same code; ``ops`` supplies ``fmax`` (``SCALAR_OPS`` or ``numpy``). Every servo follows the :class:`Servo`
Protocol: the plant, the vector env and the numba kernel use only its methods and class attributes, never a
servo's internals or its class.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from wmr_gym.model import SCALAR_OPS, RobotParams, check_positive_number


def fal_gain(e: Any, sigma: float, delta: float, ops: Any = np) -> Any:
    """``max(|e|, delta)^(sigma - 1)``, the gain ``fal(e, sigma, delta) / e`` (see :func:`fal`).

    At the default ``sigma = 0.5`` it is ``1 / sqrt(max(|e|, delta))``: five times cheaper than a ``pow`` in the
    compiled kernel, where the four per inner step were most of its time, and the same to one rounding (``ops``
    needs ``sqrt`` and ``fmax``). The branch is on the parameter, not on ``e``.
    """
    m = ops.fmax(abs(e), delta)
    return 1.0 / ops.sqrt(m) if sigma == 0.5 else m ** (sigma - 1.0)


def fal(e: Any, sigma: float, delta: float, ops: Any = np) -> Any:
    """Han's ``fal(e, sigma, delta)`` of the paper's notation section: ``e / delta^(1-sigma)`` for
    ``|e| <= delta`` and ``|e|^sigma sign(e)`` beyond.

    Both branches are ``e * max(|e|, delta)^(sigma - 1)``, which is how it is computed (:func:`fal_gain`): one
    expression for floats, arrays and CasADi symbols, and no branch on ``e``.
    """
    return e * fal_gain(e, sigma, delta, ops)


# --- one channel's servo equations as pure functions: the classes below and the numba kernel of
# :mod:`wmr_gym.kernel` both call these (floats, numpy arrays, or compiled by numba with a module as ``ops``). ---


def eso_step(
    z1: Any,
    z2: Any,
    x1: Any,
    tau: Any,
    dt: float,
    beta1: float,
    beta2: float,
    b0: float,
    sigma: float,
    delta: float,
    ops: Any = np,
) -> tuple[Any, Any]:
    """One forward-Euler step of ``dt`` of the ESO (12)-(13): ``e1 = z1 - x1``,
    ``z1 += dt (z2 - beta1 e1 + b0 tau)``, ``z2 -= dt beta2 fal(e1, sigma, delta)``.

    ``test_model`` checks it against :func:`fal`.

    :return: the new ``(z1, z2)``.
    """
    e1 = z1 - x1
    return z1 + dt * (z2 - beta1 * e1 + b0 * tau), z2 - dt * beta2 * e1 * fal_gain(e1, sigma, delta, ops)


def nlsef_force(
    command: Any, z1: Any, z2: Any, k_tau: float, b0: float, sigma: float, delta: float, ops: Any = np
) -> Any:
    """NLSEF (20): ``tau = k_tau fal(u_c - z1, sigma, delta) - z2 / b0``."""
    e = command - z1
    return k_tau * e * fal_gain(e, sigma, delta, ops) - z2 / b0


def pi_force(command: Any, measured: Any, integral: Any, kp: float, ki: float) -> Any:
    """PI servo force of one channel: ``tau = kp (u_c - eta) + ki int (u_c - eta)``."""
    return kp * (command - measured) + ki * integral


def pi_integral_step(integral: Any, command: Any, measured: Any, dt: float) -> Any:
    """Forward-Euler step of the PI servo's integral of one channel: ``int += dt (u_c - eta)``."""
    return integral + dt * (command - measured)


@runtime_checkable
class Servo(Protocol):
    """The interface of a velocity servo: the inner loop between the command ``u_c = (v_c, w_c)`` and the
    generalized forces ``tau~ = (tau_1, tau_2)`` of (7), with its state explicit.

    Values are Python floats for one robot or float64 arrays of shape ``(num_envs,)`` for many, as the servo was
    built (``ops``). One inner step of :func:`wmr_gym.plant.advance` calls ``forces`` then ``update``.

    Class attributes:

    - ``name``: the ``inner_loop`` name (``"adrc"``, ``"pi"``, ``"ideal"``).
    - ``is_ideal``: True if the servo makes ``eta = u_c`` at once (no forces: the plant moves the pose on the
      command's arc and never calls ``forces`` or ``update``).
    - ``has_estimate``: True if :meth:`disturbance_estimate` returns ``(varpi_1, varpi_2)`` estimates (else None).
    - ``state_names``: the names of :meth:`get_state`'s entries, in its order.
    """

    name: ClassVar[str]
    is_ideal: ClassVar[bool]
    has_estimate: ClassVar[bool]
    state_names: ClassVar[tuple[str, ...]]

    def reset(self, v: Any, w: Any) -> None:
        """Start the servo's state at the measured velocity ``(v, w)``."""

    def forces(self, v_c: Any, w_c: Any, v: Any, w: Any) -> tuple[Any, Any]:
        """The generalized forces ``(tau_1, tau_2)`` for the command ``(v_c, w_c)`` at the measured ``(v, w)``."""

    def update(self, v_c: Any, w_c: Any, v: Any, w: Any, tau1: Any, tau2: Any, dt: float) -> None:
        """Advance the state by ``dt`` after ``(tau1, tau2)`` acted (the applied forces, which differ from
        :meth:`forces`' when a torque limit clipped them) at the measured ``(v, w)``."""

    def disturbance_estimate(self) -> tuple[Any, Any] | None:
        """The servo's estimate of ``varpi``, or None if it has none."""

    def get_state(self) -> tuple[Any, ...]:
        """The state's values in the order of ``state_names``. For array servos these are the live arrays the
        servo holds now, so writing into them writes the servo's state, e.g. resetting some lanes from a fresh
        servo: ``for a, b in zip(servo.get_state(), fresh.get_state()): a[lanes] = b``. ``update`` on numpy
        arrays rebinds them to new arrays: call ``get_state`` again after a step rather than keeping the tuple."""

    def set_state(self, state: tuple[Any, ...]) -> None:
        """Replace the state by ``state`` (the order of ``state_names``), stored as given, without a copy."""


def _check_state(servo: Any, state: Any) -> tuple[Any, ...]:
    names = type(servo).state_names
    if not isinstance(state, (tuple, list)) or len(state) != len(names):
        raise ValueError(f"{type(servo).__name__}.set_state needs {len(names)} values {names}, got {state!r}")
    return tuple(state)


@dataclass(frozen=True)
class ADRCGains:
    """Gains of the ADRC inner loop (section 5) and the ``fal`` shape the paper leaves open.

    :param beta1: ESO gains ``beta_13 = diag(beta_1, beta_3)`` of (12), for ``v`` and ``w``.
    :param beta2: ESO gains ``beta_24 = diag(beta_2, beta_4)`` of (13), for ``v`` and ``w``.
    :param k_tau: NLSEF gains ``k_tau = diag(k_tau1, k_tau2)`` of (20), for ``v`` and ``w``.
    :param sigma: exponent ``sigma`` of ``fal`` (not in the paper; 0.5 is the usual ADRC choice).
    :param delta: linear zone ``delta`` of ``fal`` (not in the paper; 0.01 fits the inner loop at 1 kHz).
    """

    beta1: tuple[float, float] = (30.0, 30.0)
    beta2: tuple[float, float] = (255.0, 255.0)
    k_tau: tuple[float, float] = (20.0, 50.0)
    sigma: float = 0.5
    delta: float = 0.01

    def __post_init__(self) -> None:
        for name in ("beta1", "beta2", "k_tau"):
            _check_pair(f"ADRCGains.{name}", getattr(self, name))
        check_positive_number("ADRCGains.delta", self.delta)
        if not 0 < check_positive_number("ADRCGains.sigma", self.sigma) <= 1:
            raise ValueError(f"ADRCGains.sigma must be in (0, 1] (fal's exponent), got {self.sigma!r}")


def _check_pair(name: str, value: Any) -> None:
    if not (isinstance(value, (tuple, list)) and len(value) == 2):
        raise ValueError(f"{name} must be two gains (v channel, w channel), got {value!r}")
    for i, gain in enumerate(value):
        check_positive_number(f"{name}[{i}]", gain)


def _ops_state(obj: Any) -> dict[str, Any]:
    """``vars(obj)`` with a module ``ops`` (numpy) replaced by its name, so servos pickle."""
    state = dict(vars(obj))
    if isinstance(state.get("ops"), type(np)):
        state["ops"] = ("module", state["ops"].__name__)
    return state


def _restore_ops(obj: Any, state: dict[str, Any]) -> None:
    ops = state.get("ops")
    if isinstance(ops, tuple) and len(ops) == 2 and ops[0] == "module":
        import importlib

        state = {**state, "ops": importlib.import_module(ops[1])}
    vars(obj).update(state)


class ExtendedStateObserver:
    """Second-order nonlinear ESO (12)-(13) of one channel ``x1' = b0 tau + x2``, ``x2' = epsilon``:
    ``z1' = z2 - beta1 e1 + b0 tau``, ``z2' = -beta2 fal(e1, sigma, delta)``, ``e1 = z1 - x1``.

    ``z1`` estimates the measured velocity ``x1`` and ``z2`` the total disturbance ``x2 = varpi``. Integrated
    by forward Euler at the servo's step.
    """

    def __init__(self, beta1: float, beta2: float, b0: float, sigma: float, delta: float, ops: Any) -> None:
        self.beta1, self.beta2, self.b0 = beta1, beta2, b0
        self.sigma, self.delta, self.ops = sigma, delta, ops
        self.z1: Any = 0.0
        self.z2: Any = 0.0

    def reset(self, x1: Any) -> None:
        """Start at ``z1 = x1`` (the measured velocity) and ``z2 = 0``: no start-up transient from a wrong ``z1``."""
        self.z1 = x1 * 1.0
        self.z2 = x1 * 0.0

    def update(self, x1: Any, tau: Any, dt: float) -> None:
        """Advance the observer by ``dt`` given the measurement ``x1`` and the applied input ``tau``."""
        self.z1, self.z2 = eso_step(
            self.z1, self.z2, x1, tau, dt, self.beta1, self.beta2, self.b0, self.sigma, self.delta, self.ops
        )

    __getstate__ = _ops_state
    __setstate__ = _restore_ops


class NonlinearStateErrorFeedback:
    """NLSEF (20) of one channel: ``tau = k_tau fal(u_c - z1, sigma, delta) - z2 / b0``; the second term cancels
    the disturbance the ESO estimates."""

    def __init__(self, k_tau: float, b0: float, sigma: float, delta: float, ops: Any) -> None:
        self.k_tau, self.b0, self.sigma, self.delta, self.ops = k_tau, b0, sigma, delta, ops

    def __call__(self, command: Any, z1: Any, z2: Any) -> Any:
        """``tau`` for the command ``u_c`` given the ESO's ``z1`` and ``z2``."""
        return nlsef_force(command, z1, z2, self.k_tau, self.b0, self.sigma, self.delta, self.ops)

    __getstate__ = _ops_state
    __setstate__ = _restore_ops


class ADRCServo:
    """The paper's inner loop (section 3): ESO (12)-(13) plus NLSEF (20) on ``v`` (``b0 = 1/m``) and on ``w``
    (``b0 = 1/(I0 - m d^2)``), with ``m``, ``I0``, ``d`` of the robot it is built for (the nominal model).

    State (:meth:`get_state`): ``(z1_v, z2_v, z1_w, z2_w)``, the ESO's velocity and disturbance estimates of each
    channel. ``gains`` and ``b0`` are public, read by :mod:`wmr_gym.kernel`.
    """

    name: ClassVar[str] = "adrc"
    is_ideal: ClassVar[bool] = False
    has_estimate: ClassVar[bool] = True
    state_names: ClassVar[tuple[str, ...]] = ("z1_v", "z2_v", "z1_w", "z2_w")

    def __init__(self, robot: RobotParams, gains: ADRCGains | None = None, ops: Any = SCALAR_OPS) -> None:
        g = gains or ADRCGains()
        b0 = (1.0 / robot.m, 1.0 / robot.reduced_inertia)
        #: The gains, and ``b0 = (1/m, 1/(I0 - m d^2))`` of the nominal robot, per channel ``(v, w)``.
        self.gains, self.b0 = g, b0
        self.observers = tuple(
            ExtendedStateObserver(g.beta1[i], g.beta2[i], b0[i], g.sigma, g.delta, ops) for i in range(2)
        )
        self.feedbacks = tuple(NonlinearStateErrorFeedback(g.k_tau[i], b0[i], g.sigma, g.delta, ops) for i in range(2))

    def reset(self, v: Any, w: Any) -> None:
        self.observers[0].reset(v)
        self.observers[1].reset(w)

    def forces(self, v_c: Any, w_c: Any, v: Any, w: Any) -> tuple[Any, Any]:
        """Generalized forces ``(tau_1, tau_2)`` for the command; the measurement enters through the ESO."""
        # The pure functions called directly, not through the objects' methods: one Python call fewer per channel
        # and inner step (this runs 2000 times per simulated second in the single env).
        (ov, ow), (fv, fw) = self.observers, self.feedbacks
        return (
            nlsef_force(v_c, ov.z1, ov.z2, fv.k_tau, fv.b0, fv.sigma, fv.delta, fv.ops),
            nlsef_force(w_c, ow.z1, ow.z2, fw.k_tau, fw.b0, fw.sigma, fw.delta, fw.ops),
        )

    def update(self, v_c: Any, w_c: Any, v: Any, w: Any, tau1: Any, tau2: Any, dt: float) -> None:
        """Advance the servo's state by ``dt`` after applying ``(tau1, tau2)`` at the measured ``(v, w)``."""
        ov, ow = self.observers
        ov.z1, ov.z2 = eso_step(ov.z1, ov.z2, v, tau1, dt, ov.beta1, ov.beta2, ov.b0, ov.sigma, ov.delta, ov.ops)
        ow.z1, ow.z2 = eso_step(ow.z1, ow.z2, w, tau2, dt, ow.beta1, ow.beta2, ow.b0, ow.sigma, ow.delta, ow.ops)

    def disturbance_estimate(self) -> tuple[Any, Any]:
        """The ESO's ``z2``: the estimate of ``varpi``."""
        return self.observers[0].z2, self.observers[1].z2

    def get_state(self) -> tuple[Any, Any, Any, Any]:
        """``(z1_v, z2_v, z1_w, z2_w)``; see :meth:`Servo.get_state`."""
        ov, ow = self.observers
        return ov.z1, ov.z2, ow.z1, ow.z2

    def set_state(self, state: tuple[Any, ...]) -> None:
        """Set ``(z1_v, z2_v, z1_w, z2_w)``; see :meth:`Servo.set_state`."""
        ov, ow = self.observers
        ov.z1, ov.z2, ow.z1, ow.z2 = _check_state(self, state)


@dataclass(frozen=True)
class PIGains:
    """Gains of the PI servo ``tau = kp (u_c - eta) + ki int (u_c - eta)``, per channel ``(v, w)``.

    ``fal`` makes the NLSEF's gain depend on the error: ``10 k_tau`` inside ``delta``, ``k_tau`` at a unit
    error. The defaults match its describing gain at a 4 cm/s (4 crad/s) error, ``k_tau / sqrt(0.04) = 5 k_tau``,
    the size of the inner-loop errors under the paper's outer loop; the integral zero sits a quarter of the
    resulting crossover (``kp b0``) below it.
    """

    kp: tuple[float, float] = (100.0, 250.0)
    ki: tuple[float, float] = (625.0, 6944.0)

    def __post_init__(self) -> None:
        _check_pair("PIGains.kp", self.kp)
        _check_pair("PIGains.ki", self.ki)


class PIServo:
    """A plain PI velocity loop on each channel: no model, no disturbance estimate, no anti-windup (under a
    torque limit its integral keeps integrating the error).

    State (:meth:`get_state`): ``(integral_v, integral_w)``, the integrals of the velocity errors.
    """

    name: ClassVar[str] = "pi"
    is_ideal: ClassVar[bool] = False
    has_estimate: ClassVar[bool] = False
    state_names: ClassVar[tuple[str, ...]] = ("integral_v", "integral_w")

    def __init__(self, robot: RobotParams, gains: PIGains | None = None, ops: Any = SCALAR_OPS) -> None:
        self.gains = gains or PIGains()
        self.integral: list[Any] = [0.0, 0.0]

    def reset(self, v: Any, w: Any) -> None:
        self.integral = [v * 0.0, w * 0.0]

    def forces(self, v_c: Any, w_c: Any, v: Any, w: Any) -> tuple[Any, Any]:
        kp, ki = self.gains.kp, self.gains.ki
        return pi_force(v_c, v, self.integral[0], kp[0], ki[0]), pi_force(w_c, w, self.integral[1], kp[1], ki[1])

    def update(self, v_c: Any, w_c: Any, v: Any, w: Any, tau1: Any, tau2: Any, dt: float) -> None:
        self.integral[0] = pi_integral_step(self.integral[0], v_c, v, dt)
        self.integral[1] = pi_integral_step(self.integral[1], w_c, w, dt)

    def disturbance_estimate(self) -> None:
        return None

    def get_state(self) -> tuple[Any, Any]:
        """``(integral_v, integral_w)``; see :meth:`Servo.get_state`."""
        return self.integral[0], self.integral[1]

    def set_state(self, state: tuple[Any, ...]) -> None:
        """Set ``(integral_v, integral_w)``; see :meth:`Servo.set_state`."""
        self.integral = list(_check_state(self, state))


class IdealServo:
    """``eta = u_c`` at once: the kinematic robot. No forces; the disturbance does not act on it. No state."""

    name: ClassVar[str] = "ideal"
    is_ideal: ClassVar[bool] = True
    has_estimate: ClassVar[bool] = False
    state_names: ClassVar[tuple[str, ...]] = ()

    def __init__(self, robot: RobotParams, ops: Any = SCALAR_OPS) -> None:
        pass

    def reset(self, v: Any, w: Any) -> None:
        pass

    def forces(self, v_c: Any, w_c: Any, v: Any, w: Any) -> tuple[Any, Any]:
        """No forces: the ideal servo sets the velocity, it does not drive it (the plant never calls this)."""
        zero = v_c * 0.0
        return zero, zero

    def update(self, v_c: Any, w_c: Any, v: Any, w: Any, tau1: Any, tau2: Any, dt: float) -> None:
        pass

    def disturbance_estimate(self) -> None:
        return None

    def get_state(self) -> tuple[()]:
        return ()

    def set_state(self, state: tuple[Any, ...]) -> None:
        _check_state(self, state)


#: The built-in servos by ``inner_loop`` name.
SERVOS: dict[str, type] = {"adrc": ADRCServo, "pi": PIServo, "ideal": IdealServo}
