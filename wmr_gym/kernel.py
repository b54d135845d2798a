"""A numba-compiled :func:`wmr_gym.plant.advance` for the vector env's built-in servos and disturbances.

Why it exists: with numpy arrays, one control step of 256 robots in :func:`~wmr_gym.plant.advance` costs about
740 us (about 100 numpy operations per inner step, each a Python call and a pass over 256 floats, times 10 inner
steps), which held the native vector env at 250,000-290,000 env-steps/s against the 500,000 of issue 5. One
compiled loop over robots and inner steps does the same arithmetic in about 230 us. Measured with
``benchmarks/env_throughput.py`` on the 2-core reference machine (ADRC servo, paper disturbance, 256 robots,
medians of several runs): 268,000 env-steps/s on numpy, 624,000 (585,000-640,000) with this kernel.

No equation is written here. The kernel calls the pure functions of :mod:`wmr_gym.model` (the dynamics (7), the
disturbance map, the exact pose step of (1)), :mod:`wmr_gym.servo` (ESO (12)-(13), NLSEF (20), the PI loop) and
:mod:`wmr_gym.disturbances` (the paper's and the random disturbance), compiled from their own source with
:func:`numba.extending.register_jitable` and given :data:`NB_OPS` (``math``'s ``cos`` and ``sin``, ``max``) as
``ops``. Only :func:`~wmr_gym.plant.advance`'s loop is repeated, in the same order: the servo's forces from its
state, the disturbance at the inner step's start, forward Euler on (7) and on the servo, the pose step at the
mean of the old and new velocity. Results match the numpy path to rounding (about 1e-15 relative).

numba is optional (``pip install wmrtrack[fast]``): without it :data:`AVAILABLE` is False and the vector env
steps with :func:`~wmr_gym.plant.advance` on numpy arrays. The kernel is compiled on first use and cached on
disk (``cache=True``); the cache entry is keyed on a hash of the four source files it compiles, so editing an
equation recompiles it (numba alone only watches this file).
"""

from __future__ import annotations

import hashlib
import math
import types
from collections import namedtuple
from pathlib import Path
from typing import Any

import numpy as np

from wmr_gym import disturbances, model, servo
from wmr_gym.model import RobotParams

try:  # optional dependency: the ``fast`` extra
    import numba
    from numba.extending import register_jitable
except ImportError:  # pragma: no cover - exercised only where numba is absent
    numba = None

AVAILABLE = numba is not None

#: ``ops`` for compiled code: a module (numba resolves its attributes at compile time), not a SimpleNamespace.
NB_OPS = types.ModuleType("wmr_nb_ops")
NB_OPS.cos = math.cos
NB_OPS.sin = math.sin
NB_OPS.fmax = max

#: The robot parameters the equations read, as a tuple numba can pass (a frozen dataclass it cannot).
KernelRobot = namedtuple("KernelRobot", ("m", "reduced_inertia", "d"))

SERVO_KINDS = {servo.ADRCServo: 0, servo.PIServo: 1}
DISTURBANCE_KINDS = {disturbances.NoDisturbance: 0, disturbances.PaperDisturbance: 1,
                     disturbances.RandomDisturbance: 2}

#: The pure functions the kernel calls, compiled from their own source.
_EQUATIONS = (
    model.kinematics, model.sinc, model.pose_step, model.velocity_rate, model.disturbance_acceleration,
    servo.eso_step, servo.nlsef_force, servo.pi_force, servo.pi_integral_step,
    disturbances.paper_force, disturbances.random_force_component,
)


def _source_hash() -> str:
    digest = hashlib.sha256()
    for module in (model, servo, disturbances):
        digest.update(Path(module.__file__).read_bytes())
    digest.update(Path(__file__).read_bytes())
    return digest.hexdigest()


def _make_kernel(source_hash: str) -> Any:
    for function in _EQUATIONS:
        register_jitable(function)
    pose_step, velocity_rate = model.pose_step, model.velocity_rate
    disturbance_acceleration = model.disturbance_acceleration
    eso_step, nlsef_force = servo.eso_step, servo.nlsef_force
    pi_force, pi_integral_step = servo.pi_force, servo.pi_integral_step
    paper_force, random_force_component = disturbances.paper_force, disturbances.random_force_component

    @numba.njit(cache=True)
    def advance_kernel(x, y, th, v, w, tau1_out, tau2_out, varpi1_out, varpi2_out, s1, s2, s3, s4,
                       v_c, w_c, t0, params, dt, substeps, robot, servo_kind, gains, disturbance_kind,
                       disturbance_constants):  # pragma: no cover - compiled
        # source_hash is part of numba's cache key (a closure variable): a changed equation recompiles.
        if len(source_hash) == 0:
            return
        d = robot.d
        for k in range(x.shape[0]):
            xk, yk, thk, vk, wk = x[k], y[k], th[k], v[k], w[k]
            a1k, a2k, a3k, a4k = s1[k], s2[k], s3[k], s4[k]  # ADRC: z1, z2 of v and of w; PI: the integrals
            vck, wck = v_c[k], w_c[k]
            tau1 = tau2 = p1 = p2 = 0.0
            for i in range(substeps):
                t = t0[k] + i * dt
                if servo_kind == 0:
                    tau1 = nlsef_force(vck, a1k, a2k, gains[0, 5], gains[0, 6], gains[0, 7], gains[0, 8], NB_OPS)
                    tau2 = nlsef_force(wck, a3k, a4k, gains[1, 5], gains[1, 6], gains[1, 7], gains[1, 8], NB_OPS)
                else:
                    tau1 = pi_force(vck, vk, a1k, gains[0, 0], gains[0, 1])
                    tau2 = pi_force(wck, wk, a2k, gains[1, 0], gains[1, 1])
                if disturbance_kind == 0:
                    g1 = g2 = g3 = t * 0.0
                elif disturbance_kind == 1:
                    g1 = paper_force(t, vck, wck, disturbance_constants[0], disturbance_constants[1], NB_OPS)
                    g2 = g3 = g1
                else:
                    g1 = random_force_component(t, vck, wck, params[0, k], params[1, k], params[2, k], params[3, k],
                                                params[4, k], params[5, k], params[6, k], params[7, k], NB_OPS)
                    g2 = random_force_component(t, vck, wck, params[8, k], params[9, k], params[10, k],
                                                params[11, k], params[12, k], params[13, k], params[14, k],
                                                params[15, k], NB_OPS)
                    g3 = random_force_component(t, vck, wck, params[16, k], params[17, k], params[18, k],
                                                params[19, k], params[20, k], params[21, k], params[22, k],
                                                params[23, k], NB_OPS)
                p1, p2 = disturbance_acceleration(thk, g1, g2, g3, robot, NB_OPS)
                acc1, acc2 = velocity_rate(tau1, tau2, p1, p2, robot)
                if servo_kind == 0:
                    a1k, a2k = eso_step(a1k, a2k, vk, tau1, dt, gains[0, 0], gains[0, 1], gains[0, 2],
                                        gains[0, 3], gains[0, 4], NB_OPS)
                    a3k, a4k = eso_step(a3k, a4k, wk, tau2, dt, gains[1, 0], gains[1, 1], gains[1, 2],
                                        gains[1, 3], gains[1, 4], NB_OPS)
                else:
                    a1k = pi_integral_step(a1k, vck, vk, dt)
                    a2k = pi_integral_step(a2k, wck, wk, dt)
                v_next, w_next = vk + dt * acc1, wk + dt * acc2
                xk, yk, thk = pose_step(xk, yk, thk, 0.5 * (vk + v_next), 0.5 * (wk + w_next), dt, d, NB_OPS)
                vk, wk = v_next, w_next
            x[k], y[k], th[k], v[k], w[k] = xk, yk, thk, vk, wk
            s1[k], s2[k], s3[k], s4[k] = a1k, a2k, a3k, a4k
            tau1_out[k], tau2_out[k], varpi1_out[k], varpi2_out[k] = tau1, tau2, p1, p2

    return advance_kernel


_KERNEL: Any = None


def kernel() -> Any:
    """The compiled kernel (compiled, or loaded from numba's cache, on the first call)."""
    global _KERNEL
    if _KERNEL is None:
        if not AVAILABLE:
            raise RuntimeError("wmr_gym.kernel needs numba: pip install 'wmrtrack[fast]'")
        _KERNEL = _make_kernel(_source_hash())
    return _KERNEL


def supports(servo_object: Any, disturbance: Any) -> bool:
    """Whether the kernel can step this servo and disturbance (built-in classes only, numba installed)."""
    return AVAILABLE and type(servo_object) in SERVO_KINDS and type(disturbance) in DISTURBANCE_KINDS


class KernelPlant:
    """:func:`wmr_gym.plant.advance` for arrays of robots, with a built-in servo and disturbance, in one compiled
    call. The plant state and the servo's state arrays are updated in place."""

    def __init__(self, servo_object: Any, disturbance: Any, robot: RobotParams) -> None:
        if not supports(servo_object, disturbance):
            raise ValueError(f"the kernel steps the servos {[c.__name__ for c in SERVO_KINDS]} and the "
                             f"disturbances {[c.__name__ for c in DISTURBANCE_KINDS]} only")
        self.servo, self.disturbance = servo_object, disturbance
        self.robot = KernelRobot(float(robot.m), float(robot.reduced_inertia), float(robot.d))
        self.servo_kind = SERVO_KINDS[type(servo_object)]
        self.disturbance_kind = DISTURBANCE_KINDS[type(disturbance)]
        gains = np.zeros((2, 9))
        if self.servo_kind == 0:
            for row, (o, f) in enumerate(zip(servo_object.observers, servo_object.feedbacks)):
                gains[row] = (o.beta1, o.beta2, o.b0, o.sigma, o.delta, f.k_tau, f.b0, f.sigma, f.delta)
        else:
            g = servo_object.gains
            gains[:, 0], gains[:, 1] = g.kp, g.ki
        self.gains = gains
        constants = np.zeros(2)
        if self.disturbance_kind == 1:
            constants[:] = disturbance.step_time, disturbance.step_size
        self.constants = constants
        self._kernel = kernel()
        # Compile (or load from the cache) now, on empty arrays, rather than in the first step.
        empty = types.SimpleNamespace(**{k: np.zeros(0) for k in ("x", "y", "theta", "v", "w", "tau1", "tau2",
                                                                  "varpi1", "varpi2")})
        self._call(empty, [np.zeros(0) for _ in range(4)], np.zeros((24 if self.disturbance_kind == 2 else 0, 0)),
                   np.zeros(0), np.zeros(0), np.zeros(0), 1e-3, 1)

    def _servo_arrays(self, n: int) -> list[np.ndarray]:
        s = self.servo
        if self.servo_kind == 0:
            ov, ow = s.observers
            arrays = [ov.z1, ov.z2, ow.z1, ow.z2]
        else:
            arrays = [s.integral[0], s.integral[1], np.zeros(n), np.zeros(n)]
        for a in arrays:  # the kernel writes in place: each must be its own contiguous float array
            if not (isinstance(a, np.ndarray) and a.dtype == np.float64 and a.flags.c_contiguous
                    and a.flags.writeable and a.shape == (n,)):
                raise TypeError("servo state must be writeable float64 arrays of shape (num_envs,)")
        return arrays

    def advance(self, state: Any, params: np.ndarray, v_c: np.ndarray, w_c: np.ndarray, t0: np.ndarray,
                dt: float, substeps: int) -> None:
        """:func:`wmr_gym.plant.advance` with ``ops=numpy``, in place (``params`` is the ``(count, n)`` array)."""
        n = state.x.shape[0]
        if self.disturbance_kind == 2 and params.shape[0] != 24:
            raise ValueError(f"RandomDisturbance needs 24 parameter rows, got {params.shape[0]}")
        self._call(state, self._servo_arrays(n), params, v_c, w_c, t0, dt, substeps)

    def _call(self, state: Any, servo_arrays: list[np.ndarray], params: np.ndarray, v_c: np.ndarray,
              w_c: np.ndarray, t0: np.ndarray, dt: float, substeps: int) -> None:
        for name in ("x", "y", "theta", "v", "w", "tau1", "tau2", "varpi1", "varpi2"):
            a = getattr(state, name)
            if not (isinstance(a, np.ndarray) and a.dtype == np.float64 and a.flags.c_contiguous
                    and a.flags.writeable):
                raise TypeError(f"PlantState.{name} must be a writeable float64 array")
        self._kernel(state.x, state.y, state.theta, state.v, state.w, state.tau1, state.tau2, state.varpi1,
                     state.varpi2, *servo_arrays, np.ascontiguousarray(v_c, dtype=np.float64),
                     np.ascontiguousarray(w_c, dtype=np.float64), np.ascontiguousarray(t0, dtype=np.float64),
                     np.ascontiguousarray(params, dtype=np.float64), float(dt), int(substeps), self.robot,
                     self.servo_kind, self.gains, self.disturbance_kind, self.constants)
