"""A numba-compiled :func:`wmr_gym.plant.advance` for the built-in servos and disturbances, in both envs.

Why it exists: with numpy arrays, one control step of 256 robots in :func:`~wmr_gym.plant.advance` is about 100
numpy operations per inner step, each a Python call and a pass over 256 floats, times 10 inner steps. One compiled
loop over robots and inner steps does the same arithmetic in about a third of the time, and the native vector env
(ADRC servo, paper disturbance, 256 robots) steps about 2.3x as fast as on numpy (``benchmarks/env_throughput.py``
measures both paths; the Speed page, ``docs/speed.md``, gives the compiled path's rates as ratios to a reference
workload, written by ``make bench``).

The plant's options (:mod:`wmr_gym.plant`: per-lane true plant parameters, wheel torque limits, servo noise) are
the kernel's too, with the same arithmetic in the same order; off, the kernel does exactly what it did without
them. :class:`LaneNoise` draws the options' Gaussian noise from each lane's own generator, compiled.

No equation is written here. The kernel calls the pure functions of :mod:`wmr_gym.model` (the dynamics (7), the
disturbance map, the exact pose step of (1)), :mod:`wmr_gym.servo` (ESO (12)-(13), NLSEF (20), the PI loop) and
:mod:`wmr_gym.disturbances` (the paper's and the random disturbance), compiled from their own source with
:func:`numba.extending.register_jitable` and given :data:`NB_OPS` (``math``'s ``cos`` and ``sin``, ``max``) as
``ops``. Only :func:`~wmr_gym.plant.advance`'s loop is repeated, in the same order: the servo's forces from its
state, the disturbance at the inner step's start, forward Euler on (7) and on the servo, the pose step at the
mean of the old and new velocity. Results match the numpy path to rounding (about 1e-15 relative).

The single env runs the same kernel for its one robot (:class:`OneRobotPlant`): interpreted, its inner loop is
about three fifths of a control step's time (the Python calls of about 60 small functions, not their arithmetic);
the compiled call takes under a quarter of that, so the env steps 2.5-3x as fast as on Python floats
(``benchmarks/env_throughput.py``).

numba is optional (``pip install wmrtrack[fast]``): without it :data:`AVAILABLE` is False and the vector env
steps with :func:`~wmr_gym.plant.advance` on numpy arrays, the single env on floats. The kernel is compiled on first
use and cached on disk (``cache=True``); the cache entry is keyed on a hash of the four source files it compiles, so
editing an equation recompiles it (numba alone only watches this file).
"""

from __future__ import annotations

import hashlib
import math
import os
import types
from collections import namedtuple
from pathlib import Path
from typing import Any, cast

import numpy as np

from wmr_gym import disturbances, model, servo
from wmr_gym.model import RobotParams
from wmr_gym.plant import PlantParams, PlantState

try:  # optional dependency: the ``fast`` extra
    import numba
    from numba.extending import register_jitable
except ImportError:  # pragma: no cover - exercised only where numba is absent
    numba = None  # type: ignore[assignment]

AVAILABLE = numba is not None

#: ``ops`` for compiled code: a module (numba resolves its attributes at compile time), not a SimpleNamespace.
NB_OPS = types.ModuleType("wmr_nb_ops")
vars(NB_OPS).update(cos=math.cos, sin=math.sin, fmax=max, sqrt=math.sqrt, clip=model.clip_scalar)

#: The robot parameters the equations read, as a tuple numba can pass (a frozen dataclass it cannot); the same
#: fields as :class:`wmr_gym.plant.PlantParams`.
KernelRobot = namedtuple("KernelRobot", ("m", "reduced_inertia", "d", "r", "L"))

#: The built-in servos the kernel compiles, by their ``name`` (the :class:`~wmr_gym.servo.Servo` Protocol's).
SERVO_KINDS = {"adrc": 0, "pi": 1}
DISTURBANCE_KINDS = {disturbances.NoDisturbance: 0, disturbances.PaperDisturbance: 1, disturbances.RandomDisturbance: 2}

#: The pure functions the kernel calls, compiled from their own source.
_EQUATIONS = (
    model.kinematics,
    model.sinc,
    model.pose_step,
    model.velocity_rate,
    model.disturbance_acceleration,
    model.wheel_torques,
    model.generalized_forces,
    model.clip_scalar,
    model.clip_torque,
    servo.fal_gain,
    servo.eso_step,
    servo.nlsef_force,
    servo.pi_force,
    servo.pi_integral_step,
    disturbances.paper_force,
    disturbances.random_force_component,
)


def _source_hash() -> str:
    digest = hashlib.sha256()
    for module in (model, servo, disturbances):
        digest.update(Path(str(module.__file__)).read_bytes())
    digest.update(Path(__file__).read_bytes())
    return digest.hexdigest()


def _make_kernel(source_hash: str) -> Any:
    for function in _EQUATIONS:
        register_jitable(function)
    pose_step, velocity_rate = model.pose_step, model.velocity_rate
    disturbance_acceleration = model.disturbance_acceleration
    wheel_torques, generalized_forces, clip_torque = model.wheel_torques, model.generalized_forces, model.clip_torque
    eso_step, nlsef_force = servo.eso_step, servo.nlsef_force
    pi_force, pi_integral_step = servo.pi_force, servo.pi_integral_step
    paper_force, random_force_component = disturbances.paper_force, disturbances.random_force_component

    @numba.njit(cache=True)
    def advance_kernel(
        x,
        y,
        th,
        v,
        w,
        tau1_out,
        tau2_out,
        varpi1_out,
        varpi2_out,
        tau_l_out,
        tau_r_out,
        saturated_out,
        z1,
        z2,
        z3,
        z4,
        v_c,
        w_c,
        t0,
        params,
        dt,
        substeps,
        robot,
        servo_kind,
        gains,
        disturbance_kind,
        disturbance_constants,
        has_plant,
        plant_m,
        plant_inertia,
        plant_d,
        plant_r,
        plant_L,
        limited,
        limit_l,
        limit_r,
        noisy,
        noise,
        phase,
    ):  # pragma: no cover - compiled
        # source_hash is part of numba's cache key (a closure variable): a changed equation recompiles.
        if len(source_hash) == 0:
            return
        convert = has_plant or limited
        for k in range(x.shape[0]):
            xk, yk, thk, vk, wk = x[k], y[k], th[k], v[k], w[k]
            # The servo's state: ADRC's z1, z2 of v and of w; PI's two integrals (z3, z4 unused).
            z1k, z2k, z3k, z4k = z1[k], z2[k], z3[k], z4[k]
            vck, wck = v_c[k], w_c[k]
            true = robot
            if has_plant:
                true = KernelRobot(plant_m[k], plant_inertia[k], plant_d[k], plant_r[k], plant_L[k])
            d = true.d
            tau1 = tau2 = p1 = p2 = tau_l = tau_r = 0.0
            saturated = False
            row = phase[k] if noisy else 0
            for i in range(substeps):
                t = t0[k] + i * dt
                vm, wm = vk, wk
                if noisy:
                    vm, wm = vk + noise[k, row, i, 0], wk + noise[k, row, i, 1]
                if servo_kind == 0:
                    tau1 = nlsef_force(vck, z1k, z2k, gains[0, 5], gains[0, 6], gains[0, 7], gains[0, 8], NB_OPS)
                    tau2 = nlsef_force(wck, z3k, z4k, gains[1, 5], gains[1, 6], gains[1, 7], gains[1, 8], NB_OPS)
                else:
                    tau1 = pi_force(vck, vm, z1k, gains[0, 0], gains[0, 1])
                    tau2 = pi_force(wck, wm, z2k, gains[1, 0], gains[1, 1])
                f1, f2 = tau1, tau2
                if convert:
                    tau_l, tau_r = wheel_torques(tau1, tau2, robot)
                    if limited:
                        clipped_l = clip_torque(tau_l, limit_l, NB_OPS)
                        clipped_r = clip_torque(tau_r, limit_r, NB_OPS)
                        if clipped_l != tau_l or clipped_r != tau_r:
                            saturated = True
                            tau_l, tau_r = clipped_l, clipped_r
                            tau1, tau2 = generalized_forces(tau_l, tau_r, robot)
                            f1, f2 = tau1, tau2
                    if has_plant:
                        f1, f2 = generalized_forces(tau_l, tau_r, true)
                if disturbance_kind == 0:
                    g1 = g2 = g3 = t * 0.0
                elif disturbance_kind == 1:
                    g1 = paper_force(t, vck, wck, disturbance_constants[0], disturbance_constants[1], NB_OPS)
                    g2 = g3 = g1
                else:
                    g1 = random_force_component(
                        t,
                        vck,
                        wck,
                        params[0, k],
                        params[1, k],
                        params[2, k],
                        params[3, k],
                        params[4, k],
                        params[5, k],
                        params[6, k],
                        params[7, k],
                        NB_OPS,
                    )
                    g2 = random_force_component(
                        t,
                        vck,
                        wck,
                        params[8, k],
                        params[9, k],
                        params[10, k],
                        params[11, k],
                        params[12, k],
                        params[13, k],
                        params[14, k],
                        params[15, k],
                        NB_OPS,
                    )
                    g3 = random_force_component(
                        t,
                        vck,
                        wck,
                        params[16, k],
                        params[17, k],
                        params[18, k],
                        params[19, k],
                        params[20, k],
                        params[21, k],
                        params[22, k],
                        params[23, k],
                        NB_OPS,
                    )
                p1, p2 = disturbance_acceleration(thk, g1, g2, g3, true, NB_OPS)
                acc1, acc2 = velocity_rate(f1, f2, p1, p2, true)
                if servo_kind == 0:
                    z1k, z2k = eso_step(
                        z1k, z2k, vm, tau1, dt, gains[0, 0], gains[0, 1], gains[0, 2], gains[0, 3], gains[0, 4], NB_OPS
                    )
                    z3k, z4k = eso_step(
                        z3k, z4k, wm, tau2, dt, gains[1, 0], gains[1, 1], gains[1, 2], gains[1, 3], gains[1, 4], NB_OPS
                    )
                else:
                    z1k = pi_integral_step(z1k, vck, vm, dt)
                    z2k = pi_integral_step(z2k, wck, wm, dt)
                v_next, w_next = vk + dt * acc1, wk + dt * acc2
                xk, yk, thk = pose_step(xk, yk, thk, 0.5 * (vk + v_next), 0.5 * (wk + w_next), dt, d, NB_OPS)
                vk, wk = v_next, w_next
            if not convert:
                tau_l, tau_r = wheel_torques(tau1, tau2, robot)
            x[k], y[k], th[k], v[k], w[k] = xk, yk, thk, vk, wk
            z1[k], z2[k], z3[k], z4[k] = z1k, z2k, z3k, z4k
            tau1_out[k], tau2_out[k], varpi1_out[k], varpi2_out[k] = tau1, tau2, p1, p2
            tau_l_out[k], tau_r_out[k], saturated_out[k] = tau_l, tau_r, saturated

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


_ONE: Any = None


def one_robot_kernel() -> Any:
    """The kernel for one robot whose state travels in one buffer: a compiled call with 17 arguments instead of
    the kernel's 40 (numba's dispatch costs about 0.2 us an argument, the whole physics of a control step about
    1 us). It slices the buffer into the kernel's length-1 arrays; no arithmetic of its own.

    ``buf`` (18 floats): ``x, y, theta, v, w, tau1, tau2, varpi1, varpi2, tau_l, tau_r`` (the
    :class:`~wmr_gym.plant.PlantState`), the servo's four state slots, then ``v_c, w_c, t0``; ``plant`` holds the
    true plant's ``m, reduced_inertia, d, r, L`` (read only if ``has_plant``).
    """
    global _ONE
    if _ONE is None:
        advance_kernel = kernel()

        @numba.njit(cache=True)
        def advance_one(
            buf,
            saturated,
            params,
            dt,
            substeps,
            robot,
            servo_kind,
            gains,
            disturbance_kind,
            disturbance_constants,
            has_plant,
            plant,
            limited,
            limit_l,
            limit_r,
            noisy,
            noise,
            phase,
        ):  # pragma: no cover - compiled
            advance_kernel(
                buf[0:1],
                buf[1:2],
                buf[2:3],
                buf[3:4],
                buf[4:5],
                buf[5:6],
                buf[6:7],
                buf[7:8],
                buf[8:9],
                buf[9:10],
                buf[10:11],
                saturated,
                buf[11:12],
                buf[12:13],
                buf[13:14],
                buf[14:15],
                buf[15:16],
                buf[16:17],
                buf[17:18],
                params,
                dt,
                substeps,
                robot,
                servo_kind,
                gains,
                disturbance_kind,
                disturbance_constants,
                has_plant,
                plant[0:1],
                plant[1:2],
                plant[2:3],
                plant[3:4],
                plant[4:5],
                limited,
                limit_l,
                limit_r,
                noisy,
                noise,
                phase,
            )

        _ONE = advance_one
    return _ONE


def supports(servo_object: Any, disturbance: Any) -> bool:
    """Whether the kernel can step this servo and disturbance (built-in classes only, numba installed)."""
    name = getattr(type(servo_object), "name", None)
    # Only the built-in class of that name: a subclass may change the equations the kernel compiles.
    builtin = name in SERVO_KINDS and type(servo_object) is servo.SERVOS[name]
    return AVAILABLE and builtin and type(disturbance) in DISTURBANCE_KINDS


def kernel_constants(servo_object: servo.Servo, disturbance: disturbances.Disturbance) -> tuple[np.ndarray, np.ndarray]:
    """The kernel's ``gains`` (2 x 9: per channel ADRC's ``beta1, beta2, b0, sigma, delta`` of the ESO and
    ``k_tau, b0, sigma, delta`` of the NLSEF; PI's ``kp, ki``) and ``disturbance_constants`` (the paper
    disturbance's step time and size) of a built-in servo and disturbance."""
    gains = np.zeros((2, 9))
    if SERVO_KINDS[servo_object.name] == 0:  # the built-in classes only (supports())
        adrc = cast(servo.ADRCServo, servo_object)
        g, b0 = adrc.gains, adrc.b0
        for row in range(2):
            gains[row] = (
                g.beta1[row],
                g.beta2[row],
                b0[row],
                g.sigma,
                g.delta,
                g.k_tau[row],
                b0[row],
                g.sigma,
                g.delta,
            )
    else:
        pi = cast(servo.PIServo, servo_object).gains
        gains[:, 0], gains[:, 1] = pi.kp, pi.ki
    constants = np.zeros(2)
    if DISTURBANCE_KINDS[type(disturbance)] == 1:
        paper = cast(disturbances.PaperDisturbance, disturbance)
        constants[:] = paper.step_time, paper.step_size
    return gains, constants


def compiled_plant(servo_object: Any, disturbance: Any, robot: RobotParams, one_robot: bool = False) -> Any:
    """The compiled plant for this servo and disturbance: :class:`OneRobotPlant` (``one_robot``, the single env's
    floats) or :class:`KernelPlant` (arrays), or None where the kernel does not apply: numba absent, the
    environment variable ``WMR_GYM_NUMBA=0``, or a servo or disturbance other than the built-in ones
    (:func:`supports`). None means: step with :func:`wmr_gym.plant.advance`."""
    if not enabled() or not supports(servo_object, disturbance):
        return None
    return (OneRobotPlant if one_robot else KernelPlant)(servo_object, disturbance, robot)


_STATE_FIELDS = ("x", "y", "theta", "v", "w", "tau1", "tau2", "varpi1", "varpi2", "tau_l", "tau_r")
_EMPTY1 = np.zeros(0)
_EMPTY4 = np.zeros((0, 0, 0, 2))
_PHASE0 = np.zeros(1, dtype=np.int64)


def _float_array(name: str, value: Any, n: int) -> np.ndarray:
    a = np.ascontiguousarray(value, dtype=np.float64)
    if a.shape != (n,):
        raise ValueError(f"{name} must be a float array of shape ({n},), got shape {a.shape}")
    return a


class _CompiledPlant:
    """What both compiled plants hold: the servo, disturbance and nominal robot they step, and the kernel's
    constants of them. A copy is rebuilt from those three (the compiled kernel does not pickle; numba's cache
    loads it again)."""

    def __init__(self, servo_object: servo.Servo, disturbance: disturbances.Disturbance, robot: RobotParams) -> None:
        if not supports(servo_object, disturbance):
            raise ValueError(
                f"the kernel steps the servos {list(SERVO_KINDS)} and the "
                f"disturbances {[c.__name__ for c in DISTURBANCE_KINDS]} only"
            )
        self.servo, self.disturbance, self.nominal = servo_object, disturbance, robot
        self.robot = KernelRobot(
            float(robot.m), float(robot.reduced_inertia), float(robot.d), float(robot.r), float(robot.L)
        )
        self.servo_kind = SERVO_KINDS[servo_object.name]
        self.disturbance_kind = DISTURBANCE_KINDS[type(disturbance)]
        self.gains, self.constants = kernel_constants(servo_object, disturbance)

    def __reduce__(self) -> tuple[Any, ...]:
        return type(self), (self.servo, self.disturbance, self.nominal)


class KernelPlant(_CompiledPlant):
    """:func:`wmr_gym.plant.advance` for arrays of robots, with a built-in servo and disturbance, in one compiled
    call. The plant state and the servo's state arrays are updated in place.

    :param servo_object: an ``"adrc"`` or ``"pi"`` servo of :mod:`wmr_gym.servo` built with ``ops=numpy``, for the
        nominal robot.
    :param robot: the nominal robot (the servo's model; its ``r``, ``L`` convert forces to wheel torques).
    """

    def __init__(self, servo_object: servo.Servo, disturbance: disturbances.Disturbance, robot: RobotParams) -> None:
        super().__init__(servo_object, disturbance, robot)
        self._kernel = kernel()
        self._checked_state: tuple[np.ndarray, ...] = ()
        self._checked_plant: tuple[np.ndarray, ...] = ()
        # Compile (or load from the cache) now, on empty arrays, rather than in the first step.
        empty = types.SimpleNamespace(**{k: np.zeros(0) for k in _STATE_FIELDS}, saturated=np.zeros(0, dtype=bool))
        self._call(
            empty,
            [np.zeros(0) for _ in range(4)],
            np.zeros((24 if self.disturbance_kind == 2 else 0, 0)),
            np.zeros(0),
            np.zeros(0),
            np.zeros(0),
            1e-3,
            1,
            None,
            None,
            None,
        )

    def _servo_arrays(self, n: int) -> list[np.ndarray]:
        arrays = list(self.servo.get_state())  # the live arrays (ADRC: z1_v, z2_v, z1_w, z2_w; PI: the integrals)
        arrays += [np.zeros(n) for _ in range(4 - len(arrays))]
        for a in arrays:  # the kernel writes in place: each must be its own contiguous float array
            if not (
                isinstance(a, np.ndarray)
                and a.dtype == np.float64
                and a.flags.c_contiguous
                and a.flags.writeable
                and a.shape == (n,)
            ):
                raise TypeError("servo state must be writeable float64 arrays of shape (num_envs,)")
        return arrays

    def advance(
        self,
        state: PlantState,
        params: np.ndarray,
        v_c: np.ndarray,
        w_c: np.ndarray,
        t0: np.ndarray,
        dt: float,
        substeps: int,
        plant: PlantParams | None = None,
        torque_limit: tuple[float, float] | None = None,
        servo_noise: np.ndarray | None = None,
        noise_phase: np.ndarray | None = None,
    ) -> None:
        """:func:`wmr_gym.plant.advance` with ``ops=numpy``, in place (``params`` is the ``(count, n)`` array).

        :param plant: the true plants, a :class:`wmr_gym.plant.PlantParams` of ``(n,)`` arrays (one robot per
            lane), or None for the nominal robot.
        :param torque_limit: ``(left, right)`` wheel torque limits [N m], the same for every lane, or None.
        :param servo_noise: ``(n, substeps, 2)`` noise on the servo's measured ``(v, w)``, or None; with
            ``noise_phase``, a block ``(n, rows, substeps, 2)`` of which lane ``k`` reads row ``noise_phase[k]``
            (the vector env's pre-drawn blocks, read in place rather than gathered).
        :param noise_phase: ``(n,)`` integers in ``[0, rows)``, or None.

        ``state`` is a :class:`wmr_gym.plant.PlantState` of float64 ``(n,)`` arrays; ``tau_l``, ``tau_r`` and the
        bool ``saturated`` are made arrays here if they are not yet.
        """
        n = state.x.shape[0]
        if self.disturbance_kind == 2 and params.shape[0] != 24:
            raise ValueError(f"RandomDisturbance needs 24 parameter rows, got {params.shape[0]}")
        for name in ("tau_l", "tau_r"):
            a = getattr(state, name)
            if not (isinstance(a, np.ndarray) and a.shape == (n,)):
                setattr(state, name, np.zeros(n))
        sat = state.saturated
        if not (isinstance(sat, np.ndarray) and sat.shape == (n,) and sat.dtype == np.bool_):
            state.saturated = np.zeros(n, dtype=bool)
        self._call(
            state,
            self._servo_arrays(n),
            params,
            v_c,
            w_c,
            t0,
            dt,
            substeps,
            plant,
            torque_limit,
            servo_noise,
            noise_phase,
        )

    def _state_arrays(self, state: Any) -> tuple[np.ndarray, ...]:
        """The state's 11 float arrays and ``saturated``, checked once per set of arrays: a step passes the same
        arrays as the last (the vector env keeps its state in place), so the check is an identity test then."""
        arrays = tuple(getattr(state, name) for name in _STATE_FIELDS) + (state.saturated,)
        last = self._checked_state
        if len(last) == len(arrays) and all(a is b for a, b in zip(arrays, last)):
            return arrays
        for name, a in zip(_STATE_FIELDS, arrays):
            if not (isinstance(a, np.ndarray) and a.dtype == np.float64 and a.flags.c_contiguous and a.flags.writeable):
                raise TypeError(f"PlantState.{name} must be a writeable float64 array")
        sat = arrays[-1]
        if not (
            isinstance(sat, np.ndarray) and sat.dtype == np.bool_ and sat.flags.c_contiguous and sat.flags.writeable
        ):
            raise TypeError("PlantState.saturated must be a writeable bool array")
        self._checked_state = arrays
        return arrays

    def _plant_arrays(self, plant: Any, n: int) -> tuple[np.ndarray, ...]:
        """The true plants' ``(n,)`` arrays in the kernel's order, checked once per set of arrays (as the state's)."""
        arrays = tuple(getattr(plant, f) for f in KernelRobot._fields)
        last = self._checked_plant
        if len(last) == len(arrays) and all(a is b for a, b in zip(arrays, last)) and arrays[0].shape == (n,):
            return arrays
        checked = tuple(_float_array(f"plant.{f}", a, n) for f, a in zip(KernelRobot._fields, arrays))
        # Only arrays used as they are can be trusted by identity next time (a converted copy is new each call).
        if all(a is b for a, b in zip(arrays, checked)):
            self._checked_plant = arrays
        return checked

    def _call(
        self,
        state: Any,
        servo_arrays: list[np.ndarray],
        params: np.ndarray,
        v_c: np.ndarray,
        w_c: np.ndarray,
        t0: np.ndarray,
        dt: float,
        substeps: int,
        plant: Any,
        torque_limit: Any,
        servo_noise: Any,
        noise_phase: Any = None,
    ) -> None:
        arrays = self._state_arrays(state)
        n = arrays[0].shape[0]
        plant_arrays: tuple[np.ndarray, ...]
        if plant is None:
            has_plant, plant_arrays = False, (_EMPTY1,) * 5
        else:
            has_plant, plant_arrays = True, self._plant_arrays(plant, n)
        if torque_limit is None:
            limited, limit_l, limit_r = False, 0.0, 0.0
        else:
            limited, (limit_l, limit_r) = True, (float(torque_limit[0]), float(torque_limit[1]))
        if servo_noise is None:
            noisy, noise, phase = False, _EMPTY4, _PHASE0
        else:
            noisy, noise, phase = True, *_noise_rows(servo_noise, noise_phase, n, substeps)
        self._kernel(
            *arrays,
            *servo_arrays,
            np.ascontiguousarray(v_c, dtype=np.float64),
            np.ascontiguousarray(w_c, dtype=np.float64),
            np.ascontiguousarray(t0, dtype=np.float64),
            np.ascontiguousarray(params, dtype=np.float64),
            float(dt),
            int(substeps),
            self.robot,
            self.servo_kind,
            self.gains,
            self.disturbance_kind,
            self.constants,
            has_plant,
            *plant_arrays,
            limited,
            limit_l,
            limit_r,
            noisy,
            noise,
            phase,
        )


def _noise_rows(servo_noise: Any, noise_phase: Any, n: int, substeps: int) -> tuple[np.ndarray, np.ndarray]:
    """The kernel's servo noise ``(n, rows, substeps, 2)`` and per-lane row ``(n,)`` from ``(n, substeps, 2)``
    noise (one row) or from a block and its phase.

    :raises ValueError: a shape that does not fit, or a phase outside the block.
    """
    noise = np.ascontiguousarray(servo_noise, dtype=np.float64)
    if noise_phase is None:
        if noise.shape != (n, substeps, 2):
            raise ValueError(
                f"servo_noise must have shape (num_envs, substeps, 2) = ({n}, {substeps}, 2), got {noise.shape}"
            )
        return noise.reshape(n, 1, substeps, 2), np.zeros(n, dtype=np.int64)
    if noise.ndim != 4 or noise.shape[0] != n or noise.shape[2:] != (substeps, 2):
        raise ValueError(
            f"servo_noise with noise_phase must have shape (num_envs, rows, substeps, 2) = ({n}, rows, "
            f"{substeps}, 2), got {noise.shape}"
        )
    phase = np.ascontiguousarray(noise_phase, dtype=np.int64)
    if phase.shape != (n,) or (n and (phase.min() < 0 or phase.max() >= noise.shape[1])):
        raise ValueError(f"noise_phase must be {n} integers in [0, {noise.shape[1]}), got {noise_phase!r}")
    return noise, phase


class OneRobotPlant(_CompiledPlant):
    """:func:`wmr_gym.plant.advance` for one robot on Python floats (the single env's), through the compiled
    kernel: the same loop on the same equations, 5-6x faster than the interpreted loop for the ADRC servo at 10
    inner steps (its Python calls, not its arithmetic, are what costs). Results match
    :func:`~wmr_gym.plant.advance` on floats to rounding (tested). The servo stays the env's own float servo: its
    state goes in and out through the :class:`~wmr_gym.servo.Servo` Protocol's ``get_state``/``set_state``.

    :param servo_object: the env's ``"adrc"`` or ``"pi"`` servo (floats), built for the nominal ``robot``.
    """

    def __init__(self, servo_object: servo.Servo, disturbance: disturbances.Disturbance, robot: RobotParams) -> None:
        super().__init__(servo_object, disturbance, robot)
        self._slots = len(type(servo_object).state_names)
        self._buf = np.zeros(18)
        self._saturated = np.zeros(1, dtype=bool)
        self._plant = np.zeros(5)
        self._kernel = one_robot_kernel()
        self._no_params = np.zeros((0, 1))

    def disturbance_array(self, params: Any) -> np.ndarray:
        """The disturbance's episode parameters (a sequence of floats) as the kernel reads them: one column."""
        return np.array(params, dtype=np.float64).reshape(-1, 1) if len(params) else self._no_params

    def advance(
        self,
        state: PlantState,
        params: np.ndarray,
        v_c: float,
        w_c: float,
        t0: float,
        dt: float,
        substeps: int,
        plant: PlantParams | None = None,
        torque_limit: tuple[float, float] | None = None,
        servo_noise: np.ndarray | None = None,
    ) -> None:
        """:func:`wmr_gym.plant.advance` on floats, in place, for the servo this plant was built with.

        :param params: :meth:`disturbance_array` of the episode's disturbance parameters.
        :param plant: the true plant's :class:`~wmr_gym.plant.PlantParams` (floats), or None for the nominal robot.
        :param servo_noise: ``(substeps, 2)`` or ``(1, substeps, 2)`` noise on the servo's measured ``(v, w)``, or
            None.
        """
        buf, slots = self._buf, self._slots
        z = self.servo.get_state()
        if slots == 4:
            buf[:] = (state.x, state.y, state.theta, state.v, state.w, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *z, v_c, w_c, t0)
        else:
            buf[:] = (
                state.x,
                state.y,
                state.theta,
                state.v,
                state.w,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                *z,
                0.0,
                0.0,
                v_c,
                w_c,
                t0,
            )
        has_plant = plant is not None
        if has_plant:
            self._plant[:] = plant
        if torque_limit is None:
            limited, limit_l, limit_r = False, 0.0, 0.0
        else:
            limited, limit_l, limit_r = True, float(torque_limit[0]), float(torque_limit[1])
        if servo_noise is None:
            noisy, noise = False, _EMPTY4
        else:
            noisy, noise = True, np.ascontiguousarray(servo_noise, dtype=np.float64).reshape(1, 1, substeps, 2)
        self._kernel(
            buf,
            self._saturated,
            params,
            float(dt),
            int(substeps),
            self.robot,
            self.servo_kind,
            self.gains,
            self.disturbance_kind,
            self.constants,
            has_plant,
            self._plant,
            limited,
            limit_l,
            limit_r,
            noisy,
            noise,
            _PHASE0,
        )
        (
            state.x,
            state.y,
            state.theta,
            state.v,
            state.w,
            state.tau1,
            state.tau2,
            state.varpi1,
            state.varpi2,
            state.tau_l,
            state.tau_r,
            *rest,
        ) = buf.tolist()
        self.servo.set_state(tuple(rest[:slots]))
        state.saturated = bool(self._saturated[0])


# --- per-lane Gaussian draws for the robustness options' noise ----------------------------------------------

_NOISE: Any = None


def _noise_kernel() -> Any:
    global _NOISE
    if _NOISE is None:

        @numba.njit(cache=True)
        def noise_blocks(
            generators, lanes, observation, observation_std, servo_noise, servo_std, bound
        ):  # pragma: no cover - compiled
            for i in lanes:
                g = generators[i]
                # rules.draw_noise_block's order and arithmetic: the observation's block, then the servo's, in C
                # order; np.clip is min(max(.)), then the scale.
                if observation.shape[0]:
                    block = observation[i]
                    for k in range(block.shape[0]):
                        for j in range(block.shape[1]):
                            block[k, j] = min(max(g.standard_normal(), -bound), bound) * observation_std[j]
                if servo_noise.shape[0]:
                    lane = servo_noise[i]
                    for k in range(lane.shape[0]):
                        for m in range(lane.shape[1]):
                            for j in range(lane.shape[2]):
                                lane[k, m, j] = min(max(g.standard_normal(), -bound), bound) * servo_std[j]

        _NOISE = noise_blocks
    return _NOISE


class LaneNoise:
    """The vector env's next block of noise (:func:`wmr_gym.rules.draw_noise_block`) for many lanes at once, each
    lane from its own generator, in one compiled call.

    Lane ``i`` gets the numbers, bit for bit, and the advance of its generator's state, that
    ``draw_noise_block(settings, generators[i])`` gives: numba's ``Generator.standard_normal`` is numpy's
    ziggurat on the same bit generator, and the clip and the scale are the same two roundings. Why: the noise is
    25 Gaussian draws per robot and control step (20 of them encoder noise at each inner step), and numpy draws
    one in about 25 ns, the compiled loop in about 6 ns; with numpy calls per lane the draws were most of what
    the options cost the vector env.

    The generators change with every episode: :meth:`set_generator` replaces one lane's (numba's typed list
    holds the generators; the caller keeps the Python objects alive). Without numba the caller draws with
    ``draw_noise_block`` per lane.
    """

    def __init__(self, generators: Any, observation_std: Any, servo_std: Any, bound: float) -> None:
        from numba.typed import List

        self._typed = List(generators)
        self._observation_std = np.ascontiguousarray(
            observation_std if observation_std is not None else [0.0] * 5, dtype=float
        )
        self._servo_std = np.ascontiguousarray(servo_std if servo_std is not None else [0.0] * 2, dtype=float)
        self._bound = float(bound)
        self._draw = _noise_kernel()
        self._no_observation = np.zeros((0, 1, 5))
        self._no_servo = np.zeros((0, 1, 1, 2))

    def set_generator(self, lane: int, generator: np.random.Generator) -> None:
        """Draw lane ``lane``'s noise from ``generator`` from now on (a new episode's)."""
        self._typed[lane] = generator

    def draw(self, lanes: np.ndarray, observation: np.ndarray | None, servo_noise: np.ndarray | None) -> None:
        """Overwrite ``observation[i]`` (``(lanes, NOISE_BLOCK, 5)``) and ``servo_noise[i]`` (``(lanes,
        NOISE_BLOCK, substeps, 2)``) for every ``i`` in ``lanes`` with lane ``i``'s next block; None where off."""
        self._draw(
            self._typed,
            np.asarray(lanes, dtype=np.intp),
            self._no_observation if observation is None else observation,
            self._observation_std,
            self._no_servo if servo_noise is None else servo_noise,
            self._servo_std,
            self._bound,
        )


_NOISY_HEAD: Any = None


def noisy_observation_head() -> Any:
    """The compiled ``noisy_head(out, x, y, theta, v, w, reference, noise, phase)``: for every lane ``i``, the
    observation's first 8 entries (:func:`wmr_gym.rules.observation_head`) from the measured pose and velocities,
    ``state + noise[i, phase[i]]``, written into ``out[i, :8]``: the tracking error (2)-(3) of the noisy pose
    (:func:`wmr_gym.model.tracking_error`, compiled from its source) and the head. Why: in numpy this second
    tracking error and the noise's gather were the largest of the options' costs in the vector env (about 30 us
    a step of 256 robots, against 3 us compiled). The angle error is not wrapped: the head holds its sine and
    cosine only. Matches the numpy path to rounding.
    """
    global _NOISY_HEAD
    if _NOISY_HEAD is None:
        if not AVAILABLE:
            raise RuntimeError("wmr_gym.kernel needs numba: pip install 'wmrtrack[fast]'")
        from wmr_gym import rules

        source_hash = _source_hash() + hashlib.sha256(Path(rules.__file__).read_bytes()).hexdigest()
        for function in (model.tracking_error, rules.observation_head):
            register_jitable(function)
        tracking_error, observation_head = model.tracking_error, rules.observation_head

        @numba.njit(cache=True)
        def noisy_head(out, x, y, theta, v, w, reference, noise, phase):  # pragma: no cover - compiled
            # source_hash is part of numba's cache key (a closure variable): a changed equation recompiles.
            if len(source_hash) == 0:
                return
            for i in range(out.shape[0]):
                k = phase[i]
                error = tracking_error(
                    x[i] + noise[i, k, 0],
                    y[i] + noise[i, k, 1],
                    theta[i] + noise[i, k, 2],
                    reference[i, 0],
                    reference[i, 1],
                    reference[i, 2],
                    NB_OPS,
                )
                head = observation_head(
                    error, v[i] + noise[i, k, 3], w[i] + noise[i, k, 4], reference[i, 3], reference[i, 4], NB_OPS
                )
                for j in range(8):
                    out[i, j] = head[j]

        _NOISY_HEAD = noisy_head
    return _NOISY_HEAD


def enabled() -> bool:
    """Whether compiled code may run: numba installed and the environment variable ``WMR_GYM_NUMBA`` not "0"."""
    return AVAILABLE and os.environ.get("WMR_GYM_NUMBA", "1") != "0"
