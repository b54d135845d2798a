"""External disturbances: the generalized force ``g = F(q') + tau_d`` on the left of (6).

A disturbance is any object with two methods (``PaperDisturbance`` is the smallest example):

- ``sample_parameters(np_random) -> np.ndarray``: the episode's random draws as a flat float array (empty when
  there are none). Called on every ``reset`` with the env's ``np_random``, so a seed fixes them.
- ``force(t, theta, v_c, w_c, params, ops) -> (g1, g2, g3)``: the three components of ``F + tau_d`` (world
  ``x``, ``y`` and ``theta`` rows of (6)) at time ``t``, heading ``theta`` and command ``(v_c, w_c)``.
  ``params`` indexes like the sampled array (``params[i]`` is a float for one robot or an array for many);
  ``ops`` has ``cos`` and ``sin``.

The env maps ``g`` to the disturbance acceleration ``varpi`` of (7) with
:func:`wmr_gym.model.disturbance_acceleration`.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from wmr_gym.validation import check_choice, check_nonnegative

_EMPTY = np.zeros(0)


# --- the built-in disturbances' equations as pure functions: the classes below and the numba kernel of
# :mod:`wmr_gym.kernel` both call these. ---


def paper_force(t: Any, v_c: Any, w_c: Any, step_time: float, step_size: float, ops: Any) -> Any:
    """Each of the three equal components of section 5's ``F + tau_d``:
    ``v_c + w_c + 0.2 + sin t + cos t + step_size [t >= step_time]``."""
    return v_c + w_c + 0.2 + ops.sin(t) + ops.cos(t) + step_size * (t >= step_time)


def random_force_component(
    t: Any,
    v_c: Any,
    w_c: Any,
    c_v: Any,
    c_w: Any,
    c_0: Any,
    amp: Any,
    omega: Any,
    phi: Any,
    step: Any,
    t_s: Any,
    ops: Any,
) -> Any:
    """One component of :class:`RandomDisturbance`:
    ``c_v v_c + c_w w_c + c_0 + A sin(omega t + phi) + S [t >= t_s]``."""
    return c_v * v_c + c_w * w_c + c_0 + amp * ops.sin(omega * t + phi) + step * (t >= t_s)


@runtime_checkable
class Disturbance(Protocol):
    """The interface every disturbance follows; see the module docstring."""

    def sample_parameters(self, np_random: np.random.Generator) -> np.ndarray: ...

    def force(self, t: Any, theta: Any, v_c: Any, w_c: Any, params: Any, ops: Any) -> tuple[Any, Any, Any]: ...


class NoDisturbance:
    """``F = tau_d = 0``: the nominal robot."""

    def __repr__(self) -> str:
        return "NoDisturbance()"

    def sample_parameters(self, np_random: np.random.Generator) -> np.ndarray:
        return _EMPTY

    def force(self, t: Any, theta: Any, v_c: Any, w_c: Any, params: Any, ops: Any) -> tuple[Any, Any, Any]:
        zero = t * 0.0
        return zero, zero, zero


class PaperDisturbance:
    """Section 5's disturbance: ``f1 = f2 = f3 = v_c + w_c + 0.2`` (the commanded velocities, as printed) and
    ``tau_d1 = tau_d2 = tau_d3 = sin t + cos t``, plus 3 from ``t = 10 s`` on."""

    step_time = 10.0
    step_size = 3.0

    def __repr__(self) -> str:
        return "PaperDisturbance()"

    def sample_parameters(self, np_random: np.random.Generator) -> np.ndarray:
        return _EMPTY

    def force(self, t: Any, theta: Any, v_c: Any, w_c: Any, params: Any, ops: Any) -> tuple[Any, Any, Any]:
        g = paper_force(t, v_c, w_c, self.step_time, self.step_size, ops)
        return g, g, g


class RandomDisturbance:
    """A new disturbance every episode, for training robust agents. Per component ``i = 1, 2, 3``:

    ``f_i = c_v,i v_c + c_w,i w_c + c_0,i`` and ``tau_d,i = A_i sin(omega_i t + phi_i) + S_i [t >= t_s,i]``,

    each parameter drawn uniformly from the ranges below (the paper's disturbance has ``c_v = c_w = 1``,
    ``c_0 = 0.2``, amplitude ``sqrt(2)`` at 1 rad/s and a step of 3 at 10 s, inside them).

    ============  ======================  =====================================
    parameter     default range           meaning
    ============  ======================  =====================================
    ``c_v``       [0, 1.5]                friction per commanded m/s
    ``c_w``       [0, 1.5]                friction per commanded rad/s
    ``c_0``       [-0.5, 0.5]             constant friction
    ``A``         [0, 2]                  sinusoid amplitude
    ``omega``     [0.2, 3] rad/s          sinusoid frequency
    ``phi``       [0, 2 pi)               sinusoid phase
    ``S``         [-3, 3]                 step size
    ``t_s``       [0, 30] s               step time
    ============  ======================  =====================================

    :param scale: multiplies every amplitude (``c_v``, ``c_w``, ``c_0``, ``A``, ``S``); 0 gives no disturbance.
    """

    #: (low, high) of each parameter, in the order they are stored per component.
    RANGES: dict[str, tuple[float, float]] = {
        "c_v": (0.0, 1.5),
        "c_w": (0.0, 1.5),
        "c_0": (-0.5, 0.5),
        "A": (0.0, 2.0),
        "omega": (0.2, 3.0),
        "phi": (0.0, 2.0 * np.pi),
        "S": (-3.0, 3.0),
        "t_s": (0.0, 30.0),
    }
    _SCALED = ("c_v", "c_w", "c_0", "A", "S")

    def __init__(self, scale: float = 1.0) -> None:
        self.scale = check_nonnegative("RandomDisturbance scale", scale)
        low = np.array([lo for lo, _ in self.RANGES.values()])
        high = np.array([hi for _, hi in self.RANGES.values()])
        gain = np.array([self.scale if k in self._SCALED else 1.0 for k in self.RANGES])
        self._low, self._high, self._gain = low, high, gain

    def __repr__(self) -> str:
        return f"RandomDisturbance(scale={self.scale!r})"

    def sample_parameters(self, np_random: np.random.Generator) -> np.ndarray:
        draws: np.ndarray = np_random.uniform(self._low, self._high, size=(3, len(self.RANGES))) * self._gain
        return draws.ravel()

    def force(self, t: Any, theta: Any, v_c: Any, w_c: Any, params: Any, ops: Any) -> tuple[Any, Any, Any]:
        n = len(self.RANGES)
        out = []
        for i in range(3):
            c_v, c_w, c_0, amp, omega, phi, step, t_s = (params[i * n + j] for j in range(n))
            out.append(random_force_component(t, v_c, w_c, c_v, c_w, c_0, amp, omega, phi, step, t_s, ops))
        return out[0], out[1], out[2]


DISTURBANCES = {"paper": PaperDisturbance, "none": NoDisturbance, "random": RandomDisturbance}


_USER_OBJECT = "or an object with sample_parameters(np_random) and force(t, theta, v_c, w_c, params, ops)"


def make_disturbance(spec: Any) -> Any:
    """A disturbance from a name in :data:`DISTURBANCES` or a user object with the :class:`Disturbance` methods.

    :raises ValueError: naming ``disturbance`` for anything else (unknown names, lists, numbers, bools...).
    """
    if isinstance(spec, str):
        return DISTURBANCES[check_choice("disturbance", spec, sorted(DISTURBANCES), _USER_OBJECT)]()
    if isinstance(spec, Disturbance) and not isinstance(spec, type):
        return spec
    raise ValueError(f"disturbance must be one of {sorted(DISTURBANCES)} {_USER_OBJECT}; got {spec!r:.80}")
