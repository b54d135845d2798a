"""Velocity servos: the inner loop that turns the command ``u_c = (v_c, w_c)`` into generalized forces ``tau~``.

``ADRCServo`` is the paper's inner loop (section 3): per channel an extended state observer (12)-(13) and a
nonlinear state error feedback (20). ``PIServo`` is a plain PI loop of similar small-signal bandwidth with no
disturbance estimate, to show what the ESO buys. ``IdealServo`` makes ``eta = u_c`` at once: the purely
kinematic robot.

Every servo works on Python floats (one robot) and on numpy arrays of shape ``(num_envs,)`` (many robots) with
the same code; ``ops`` supplies ``fmax`` (``SCALAR_OPS`` or ``numpy``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from wmr_gym.model import SCALAR_OPS, RobotParams, check_positive_number


def fal(e: Any, sigma: float, delta: float, ops: Any = np) -> Any:
    """Han's ``fal(e, sigma, delta)`` of the paper's notation section: ``e / delta^(1-sigma)`` for
    ``|e| <= delta`` and ``|e|^sigma sign(e)`` beyond.

    Both branches are ``e * max(|e|, delta)^(sigma - 1)``, which is how it is computed: one expression for
    floats, arrays and CasADi symbols, and no branch.
    """
    return e * ops.fmax(abs(e), delta) ** (sigma - 1.0)


# --- one channel's servo equations as pure functions: the classes below and the numba kernel of
# :mod:`wmr_gym.kernel` both call these (floats, numpy arrays, or compiled by numba with a module as ``ops``). ---


def eso_step(z1: Any, z2: Any, x1: Any, tau: Any, dt: float, beta1: float, beta2: float, b0: float, sigma: float,
             delta: float, ops: Any = np) -> tuple[Any, Any]:
    """One forward-Euler step of ``dt`` of the ESO (12)-(13): ``e1 = z1 - x1``,
    ``z1 += dt (z2 - beta1 e1 + b0 tau)``, ``z2 -= dt beta2 fal(e1, sigma, delta)``.

    ``fal`` is inlined (this runs 2000 times per simulated second); ``test_model`` checks it against :func:`fal`.

    :return: the new ``(z1, z2)``.
    """
    e1 = z1 - x1
    return z1 + dt * (z2 - beta1 * e1 + b0 * tau), z2 - dt * beta2 * e1 * ops.fmax(abs(e1), delta) ** (sigma - 1.0)


def nlsef_force(command: Any, z1: Any, z2: Any, k_tau: float, b0: float, sigma: float, delta: float,
                ops: Any = np) -> Any:
    """NLSEF (20): ``tau = k_tau fal(u_c - z1, sigma, delta) - z2 / b0`` (``fal`` inlined, as in the ESO)."""
    e = command - z1
    return k_tau * e * ops.fmax(abs(e), delta) ** (sigma - 1.0) - z2 / b0


def pi_force(command: Any, measured: Any, integral: Any, kp: float, ki: float) -> Any:
    """PI servo force of one channel: ``tau = kp (u_c - eta) + ki int (u_c - eta)``."""
    return kp * (command - measured) + ki * integral


def pi_integral_step(integral: Any, command: Any, measured: Any, dt: float) -> Any:
    """Forward-Euler step of the PI servo's integral of one channel: ``int += dt (u_c - eta)``."""
    return integral + dt * (command - measured)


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
        self.z1, self.z2 = eso_step(self.z1, self.z2, x1, tau, dt, self.beta1, self.beta2, self.b0, self.sigma,
                                    self.delta, self.ops)


class NonlinearStateErrorFeedback:
    """NLSEF (20) of one channel: ``tau = k_tau fal(u_c - z1, sigma, delta) - z2 / b0``; the second term cancels
    the disturbance the ESO estimates."""

    def __init__(self, k_tau: float, b0: float, sigma: float, delta: float, ops: Any) -> None:
        self.k_tau, self.b0, self.sigma, self.delta, self.ops = k_tau, b0, sigma, delta, ops

    def __call__(self, command: Any, z1: Any, z2: Any) -> Any:
        """``tau`` for the command ``u_c`` given the ESO's ``z1`` and ``z2``."""
        return nlsef_force(command, z1, z2, self.k_tau, self.b0, self.sigma, self.delta, self.ops)


class ADRCServo:
    """The paper's inner loop (section 3): ESO (12)-(13) plus NLSEF (20) on ``v`` (``b0 = 1/m``) and on ``w``
    (``b0 = 1/(I0 - m d^2)``)."""

    name = "adrc"

    def __init__(self, robot: RobotParams, gains: ADRCGains | None = None, ops: Any = SCALAR_OPS) -> None:
        g = gains or ADRCGains()
        b0 = (1.0 / robot.m, 1.0 / robot.reduced_inertia)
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
        return (nlsef_force(v_c, ov.z1, ov.z2, fv.k_tau, fv.b0, fv.sigma, fv.delta, fv.ops),
                nlsef_force(w_c, ow.z1, ow.z2, fw.k_tau, fw.b0, fw.sigma, fw.delta, fw.ops))

    def update(self, v_c: Any, w_c: Any, v: Any, w: Any, tau1: Any, tau2: Any, dt: float) -> None:
        """Advance the servo's state by ``dt`` after applying ``(tau1, tau2)`` at the measured ``(v, w)``."""
        ov, ow = self.observers
        ov.z1, ov.z2 = eso_step(ov.z1, ov.z2, v, tau1, dt, ov.beta1, ov.beta2, ov.b0, ov.sigma, ov.delta, ov.ops)
        ow.z1, ow.z2 = eso_step(ow.z1, ow.z2, w, tau2, dt, ow.beta1, ow.beta2, ow.b0, ow.sigma, ow.delta, ow.ops)

    def disturbance_estimate(self) -> tuple[Any, Any]:
        """The ESO's ``z2``: the estimate of ``varpi``."""
        return self.observers[0].z2, self.observers[1].z2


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
    """A plain PI velocity loop on each channel: no model, no disturbance estimate."""

    name = "pi"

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


class IdealServo:
    """``eta = u_c`` at once: the kinematic robot. No forces; the disturbance does not act on it."""

    name = "ideal"

    def __init__(self, robot: RobotParams, ops: Any = SCALAR_OPS) -> None:
        pass

    def reset(self, v: Any, w: Any) -> None:
        pass

    def disturbance_estimate(self) -> None:
        return None


SERVOS = {"adrc": ADRCServo, "pi": PIServo, "ideal": IdealServo}
