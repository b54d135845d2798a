"""The paper's outer loop: the nonlinear MPC (26)-(33) of section 4, as an SB3-style policy.

The optimal control problem (:mod:`baselines.mpc_problem`), transcribed once by multiple shooting on a grid of
``N`` stages of ``dt`` (``T = N dt``) and solved every control step ``h`` from the observation alone:

- decision variables: the normalized command ``s_k = (v/a + w/b, v/a - w/b)`` per stage (piecewise constant),
  so the diamond (25) is the box ``-1 <= s <= 1``, i.e. exactly the two two-sided rows
  ``-1 <= v/a +- w/b <= 1``; the error states ``(x_e, y_e, theta_e)`` at the nodes, the first fixed to the
  measurement by its bounds; the slack ``sigma`` as a fourth state held constant along the horizon. Ordered
  stage-wise, ``[X_0 s_0 X_1 s_1 ... X_N]`` (see :class:`~baselines.mpc_problem.PlanLayout`), so every row couples
  neighbouring stages only: the banded shape structure-exploiting QP solvers (HPIPM) need;
- parameters: the measured error ``(x_e, y_e, theta_e)(t)`` and ``u_r = (v_r, w_r)`` at the ``N + 1`` grid
  nodes, taken from the observation's preview (linearly interpolated when the grids differ);
- prediction (30): :func:`wmr_gym.model.error_dynamics` (4)-(5) with ``theta_e' = w_r - w_c``, RK4 per stage with
  ``u_r`` linear within the stage; the stage cost ``L`` of (26) integrated by the same RK4 as a quadrature state;
- cost (26): ``sum_k int L + 1/2 ||xi_e(t+T)||^2`` (+ the slack's penalty);
- (32) ``||xi_e(t + k dt)||^2 <= (rho T / (k dt))^2 + sigma`` at every node ``k >= 1``;
- (33) ``||xi_e(t+T)||^2 <= eps^2 + sigma``, ``eps`` the smallest radius Theorems 3 and 4 allow (Theorem 4's
  condition corrected by a factor 2, see :func:`terminal_radius`).

``sigma >= 0`` softens (32)-(33) by an exact (L1) penalty: while the hard problem is feasible and the penalty
exceeds the constraint's multiplier the optimum is the hard optimum (``sigma = 0``); when no command can meet
them (a far start) the plan is the least-violating one instead of a failure. ``terminal_constraint="hard"`` fixes
``sigma = 0`` (the paper's problem as printed; infeasibility then ends in the fallback).

Solvers: ``"rti"`` (default), the acados-style real-time iteration of :mod:`baselines.mpc_rti` (one Gauss-Newton
QP step per control step, compiled linearization, HPIPM); ``"sqp-rti"`` (alias ``"sqp"``), the former default,
CasADi ``sqpmethod`` capped at one iteration; ``"ipopt"``, interior point to convergence.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, fields
from typing import Any

import casadi as ca
import numpy as np

from baselines.mpc_problem import (
    PlanLayout,
    build_horizon,
    build_problem,
    interpolation_matrix,
    shift_matrices,
    stage_function,
)
from baselines.mpc_rti import RealTimeIteration
from baselines.terminal_controller import (
    check_episode_start,
    check_normalized_actions,
    check_observation,
    terminal_action,
)
from wmr_gym.model import CostWeights, RobotParams, diamond_to_velocity
from wmr_gym.observation import ObservationLayout
from wmr_gym.validation import check_choice, check_instance, check_positive, check_whole

SOLVERS = ("rti", "sqp-rti", "sqp", "ipopt")
QP_SOLVERS = ("auto", "hpipm", "qrqp")
BATCH_MODES = ("auto", "loop", "map")
TERMINAL_CONSTRAINTS = ("soft", "hard", "none")
CODEGEN_MODES = ("auto", "c", "vm")
QP_INTERFACES = ("auto", "direct", "conic")

#: sqpmethod return statuses after which the iterate is a usable plan (the iteration cap is the RTI-like budget).
_SQP_ACCEPTED = ("Solve_Succeeded", "Maximum_Iterations_Exceeded", "Search_Direction_Becomes_Too_Small")
_IPOPT_ACCEPTED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")

#: Backwards-compatible name of the plan layout.
_PlanLayout = PlanLayout


@dataclass(frozen=True)
class MPCConfig:
    """Settings of :class:`ADRCMPCPolicy`.

    :param horizon_steps: number of stages ``N`` of the prediction grid; ``T = N dt``.
    :param horizon_dt: stage length ``dt`` [s]. Default 30 x 0.1 s (T = 3 s, the env's default preview exactly);
        the paper-faithful grid is 300 x 0.01 s (``dt = h``), see :meth:`paper`.
    :param solver: ``"rti"`` (default: the real-time iteration of :mod:`baselines.mpc_rti`, Gauss-Newton QP steps
        from compiled linearizations), ``"sqp-rti"`` or its alias ``"sqp"`` (CasADi ``sqpmethod`` + ``qpsol``,
        exact Hessian: the former default, kept to compare against) or ``"ipopt"`` (interior point, full
        primal-dual warm start).
    :param max_iter: iteration cap of a warm-started solve; ``None``: 1 for ``"rti"`` and ``"sqp-rti"`` (one QP step
        per control step from the shifted plan), 100 for IPOPT. With ``"rti"``, more iterations stop early once a
        step's inf-norm is below ``tol`` (:meth:`converged` sets 50 and 1e-8). The iterate is used when its primal
        infeasibility is below ``max_infeasibility``.
    :param cold_max_iter: iteration cap of a cold solve (first step of an episode, or after a failure), which
        starts from law (28) rolled out over the horizon; ``None``: 50.
    :param tol: optimality/feasibility tolerance passed to the solver; for ``"rti"``, the inf-norm of a QP step
        below which further iterations stop.
    :param max_infeasibility: largest primal infeasibility (inf-norm of the shooting defects and constraint
        violations) of an accepted plan; above it the fallback is used.
    :param time_budget: wall-clock budget of one solve [s]; a solve that takes longer is discarded for the
        fallback (and IPOPT is told ``max_wall_time``). ``None`` (default) disables it, so results do not depend on
        the machine's load; set it to ``control_dt`` for a real-time check.
    :param terminal_constraint: ``"soft"`` (default: (32)-(33) with an exact penalty slack), ``"hard"`` or ``"none"``
        (drops (32)-(33), keeps the terminal penalty).
    :param slack_weight: weight of the L1 penalty on the slack ``sigma`` [1/m^2].
    :param epsilon: radius ``eps`` of the terminal set (33) [m]; ``None``: the smallest radius both recursive-
        feasibility conditions allow, ``max(rho (T - h) / T, rho exp(-k h))`` with ``k = min(k1, k2)``: Theorem 3's
        ``eps >= rho (T - h) / T`` and Theorem 4's condition corrected to ``k h >= ln(rho / eps)`` (the paper prints
        ``2 k h``, but ``g' <= -2 k g`` with ``g = ||xi_e||^2 / 2`` bounds the norm by ``e^(-k t)``). 2.9007 m on
        the paper's settings; the printed condition's 2.8244 m is available as ``epsilon=rho * exp(-2 k h)``.
    :param k1: gain ``k_1`` of the terminal controller (28) (fallback, and ``k`` of Theorem 4).
    :param k2: gain ``k_2`` of (28).
    :param qpsol: QP solver: ``"hpipm"`` (Riccati-based interior point on the stage structure), ``"qrqp"``
        (CasADi's sparse active-set QP; slower here, and its QP fails on far, infeasible starts) or ``"auto"``
        (default: HPIPM).
    :param qp_max_iter: iteration cap of the QP solver inside ``"rti"``.
    :param qp_tol: largest QP residual (primal, and dual relative to the gradient) of an accepted ``"rti"`` step;
        a step above it is rejected (the fallback, then a cold start).
    :param hpipm_tol: HPIPM's stationarity and complementarity tolerances inside ``"rti"`` (how exactly each QP is
        solved; its equality and inequality residuals stay at 1e-8, below ``qp_tol``). Default 1e-8: the QP step is
        the QP's solution to ~3e-7. 1e-5 (the ``"fast"`` settings of ``benchmarks/mpc_solve_time.py``) saves one of
        HPIPM's ~3 iterations, leaving the plan ~1e-3 off the QP's solution.
    :param codegen: ``"rti"``'s linearization: ``"auto"`` (default: C code generated and compiled once, cached in
        ``~/.cache/wmrtrack``; the CasADi VM, with one warning, where no C compiler exists), ``"c"`` (compiled or an
        error) or ``"vm"`` (never compile; same plans, slower).
    :param qp_interface: how ``"rti"`` calls HPIPM: ``"auto"`` (default: ``"direct"`` where the linearization is
        compiled code, else ``"conic"``; ``"conic"`` with one warning where the direct QP cannot be built),
        ``"direct"`` (:mod:`baselines.hpipm_qp`: compiled against CasADi's HPIPM, its workspace kept between calls;
        an error where it cannot be built) or ``"conic"`` (CasADi's plugin, which sets HPIPM's workspace up on every
        call: a predict then takes 1.12x the direct one's instructions at 30 stages, 1.11x at 300). The same QP
        solutions either way (to the last bit where compared). ``"direct"`` needs ``qpsol`` ``"hpipm"`` and
        compiled code; the other solvers ignore it.
    :param batch: how :meth:`ADRCMPCPolicy.predict` solves a batch: ``"loop"`` (one solver call per env),
        ``"map"`` (one call of the step Function mapped over the batch on ``batch_threads`` threads) or ``"auto"``
        (default: ``"map"`` for ``"rti"``, whose mapped step reports the same statistics as the loop, else
        ``"loop"``; for ``"sqp-rti"`` and ``"ipopt"`` a mapped solve reports no solver status, so plans are
        accepted on their primal infeasibility and ``SolveStats.iterations`` is -1).
    :param batch_threads: threads of ``batch="map"``.
    """

    horizon_steps: int = 30
    horizon_dt: float = 0.1
    solver: str = "rti"
    max_iter: int | None = None
    cold_max_iter: int | None = None
    tol: float = 1e-6
    max_infeasibility: float = 1e-2
    time_budget: float | None = None
    terminal_constraint: str = "soft"
    slack_weight: float = 1e3
    epsilon: float | None = None
    k1: float = 1.5
    k2: float = 1.5
    qpsol: str = "auto"
    qp_max_iter: int = 50
    qp_tol: float = 1e-6
    hpipm_tol: float = 1e-8
    codegen: str = "auto"
    qp_interface: str = "auto"
    batch: str = "auto"
    batch_threads: int = 2

    def __post_init__(self) -> None:
        # Normalized values are written back (frozen dataclass), so np.float32(0.1) is stored as 0.1.
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        put("horizon_steps", check_whole("MPCConfig.horizon_steps", self.horizon_steps, low=1, high=10_000))
        put("horizon_dt", check_positive("MPCConfig.horizon_dt", self.horizon_dt, unit="s"))
        check_choice("MPCConfig.solver", self.solver, SOLVERS)
        check_choice("MPCConfig.batch", self.batch, BATCH_MODES)
        check_choice("MPCConfig.qpsol", self.qpsol, QP_SOLVERS)
        check_choice("MPCConfig.codegen", self.codegen, CODEGEN_MODES)
        check_choice("MPCConfig.qp_interface", self.qp_interface, QP_INTERFACES)
        if self.qp_interface == "direct" and self.resolved_qpsol != "hpipm":
            raise ValueError(f"MPCConfig.qp_interface='direct' calls HPIPM; it needs qpsol 'hpipm' or 'auto', got "
                             f"qpsol={self.qpsol!r} (use qp_interface 'auto' or 'conic')")
        if self.qp_interface == "direct" and self.codegen == "vm":
            raise ValueError("MPCConfig.qp_interface='direct' is compiled code; codegen='vm' never compiles (use "
                             "codegen 'auto' or 'c', or qp_interface 'auto' or 'conic')")
        check_choice("MPCConfig.terminal_constraint", self.terminal_constraint, TERMINAL_CONSTRAINTS)
        put("batch_threads", check_whole("MPCConfig.batch_threads", self.batch_threads, low=1, high=256))
        put("qp_max_iter", check_whole("MPCConfig.qp_max_iter", self.qp_max_iter, low=1, high=100_000))
        for name in ("max_iter", "cold_max_iter"):
            value = getattr(self, name)
            if value is not None:
                put(name, check_whole(f"MPCConfig.{name}", value, low=1, high=100_000))
        for name in ("tol", "max_infeasibility", "slack_weight", "k1", "k2", "qp_tol", "hpipm_tol"):
            put(name, check_positive(f"MPCConfig.{name}", getattr(self, name)))
        for name in ("time_budget", "epsilon"):
            value = getattr(self, name)
            if value is not None:
                put(name, check_positive(f"MPCConfig.{name}", value))

    @property
    def resolved_qpsol(self) -> str:
        """The QP solver that ``qpsol="auto"`` stands for."""
        return "hpipm" if self.qpsol == "auto" else self.qpsol

    @property
    def resolved_solver(self) -> str:
        """``"rti"``, ``"sqp-rti"`` (for ``"sqp"`` too) or ``"ipopt"``."""
        return "sqp-rti" if self.solver == "sqp" else self.solver

    @property
    def resolved_batch(self) -> str:
        """The batch mode that ``batch="auto"`` stands for."""
        if self.batch != "auto":
            return self.batch
        return "map" if self.resolved_solver == "rti" else "loop"

    @property
    def horizon(self) -> float:
        """Prediction horizon ``T = N dt`` [s]."""
        return self.horizon_steps * self.horizon_dt

    @classmethod
    def paper(cls, **overrides: Any) -> "MPCConfig":
        """The paper-faithful grid: 300 stages of ``h = 0.01`` s (T = 3 s)."""
        return cls(**{"horizon_steps": 300, "horizon_dt": 0.01, **overrides})

    @classmethod
    def converged(cls, **overrides: Any) -> "MPCConfig":
        """The real-time iteration's machinery run to convergence every step (up to 50 Gauss-Newton QP steps,
        stopping when a step's inf-norm is below 1e-8): the NLP's optimum, at several times the time."""
        return cls(**{"solver": "rti", "max_iter": 50, "tol": 1e-8, **overrides})


def terminal_radius(rho: float, horizon: float, control_dt: float, k: float) -> float:
    """The default radius ``eps`` of the terminal set (33): the smallest that both recursive-feasibility conditions
    allow.

    - Theorem 3 (the shifted plan stays within (32) at ``t + h``): ``rho > eps >= rho (T - h) / T``;
    - Theorem 4 (law (28) takes ``Omega_rho`` into ``Omega_eps`` in one step ``h``): from (40),
      ``g' <= -2 k g`` with ``g = ||xi_e||^2 / 2``, so ``||xi_e||`` decays like ``e^(-k t)`` (the paper's (41)
      writes ``e^(-2 k t)``, a factor 2 off) and the condition is ``k h >= ln(rho / eps)``, ``eps >= rho e^(-k h)``.

    :param rho: ``rho = ab / sqrt(a^2 + b^2)`` of (32) [m].
    :param horizon: ``T`` [s].
    :param control_dt: ``h`` [s].
    :param k: ``min(k1, k2)`` of (28).
    :return: ``max(rho (T - h) / T, rho e^(-k h))`` [m], below ``rho``.
    """
    return max(rho * (horizon - control_dt) / horizon, rho * math.exp(-k * control_dt))


class SolveStats:
    """Statistics of one env's last call (the plan is decoded from the solver's output only when read).

    :ivar wall_time: wall time of the solver call, warm-start shift included [s].
    :ivar iterations: solver iterations (``"rti"``: QP steps taken, 1 in the real-time iteration).
    :ivar status: what the solver did: for ``"rti"`` ``"QP step accepted"`` (or ``"converged after k QP steps"``);
        the solver's return status for the others; ``"fallback: <why>"`` when the fallback was used.
    :ivar success: the plan was accepted (``fallback`` is its negation).
    :ivar fallback: the returned command is law (28) projected onto the diamond.
    :ivar cost: cost ``J`` of (26) of the plan (with the slack's penalty); ``nan`` on fallback.
    :ivar slack: the slack ``sigma`` of (32)-(33) [m^2]; > 0 means they could not be met.
    :ivar infeasibility: primal infeasibility of the plan (shooting defects, violated rows).
    :ivar cold_start: the solve started from the rolled-out law (28) instead of the shifted previous plan.
    :ivar qp_primal: ``"rti"``: the last QP's primal residual (violation of its linearized constraints and bounds).
    :ivar qp_dual: ``"rti"``: the last QP's stationarity residual, relative to its gradient's size.
    :ivar step: ``"rti"``: inf-norm of the last QP step.
    """

    __slots__ = ("wall_time", "iterations", "status", "success", "fallback", "cost", "slack", "infeasibility",
                 "cold_start", "qp_primal", "qp_dual", "step", "_plan", "_x0", "_robot", "_times", "_layout")

    def __init__(self, wall_time: float = 0.0, iterations: int = 0, status: str = "not solved",
                 success: bool = False, fallback: bool = False, cost: float = math.nan, slack: float = 0.0,
                 infeasibility: float = math.nan, cold_start: bool = False, plan: Any = None,
                 x0: np.ndarray | None = None, robot: RobotParams | None = None,
                 times: np.ndarray | None = None, layout: PlanLayout | None = None, qp_primal: float = math.nan,
                 qp_dual: float = math.nan, step: float = math.nan) -> None:
        self.wall_time, self.iterations, self.status = wall_time, iterations, status
        self.success, self.fallback, self.cost, self.slack = success, fallback, cost, slack
        self.infeasibility, self.cold_start = infeasibility, cold_start
        self.qp_primal, self.qp_dual, self.step = qp_primal, qp_dual, step
        self._plan, self._x0, self._robot, self._times = plan, x0, robot, times
        self._layout = layout

    @property
    def times(self) -> np.ndarray:
        """``(N + 1,)`` prediction times relative to now [s]."""
        return np.zeros(0) if self._times is None else self._times

    def _plan_array(self) -> np.ndarray:
        return np.asarray(self._plan, dtype=float).ravel()

    @property
    def states(self) -> np.ndarray:
        """``(N + 1, 3)`` predicted error states ``(x_e, y_e, theta_e)``, the measured one first."""
        if self._plan is None or self._layout is None:
            return np.zeros((0, 3))
        return np.vstack((self._x0, self._plan_array()[self._layout.x[1:, :3]]))

    @property
    def commands(self) -> np.ndarray:
        """``(N, 2)`` planned commands ``(v_c, w_c)`` per stage [m/s, rad/s] (the solver's, even on fallback)."""
        if self._plan is None or self._layout is None:
            return np.zeros((0, 2))
        s = self._plan_array()[self._layout.u]
        return np.column_stack(diamond_to_velocity(s[:, 0], s[:, 1], self._robot))

    def __repr__(self) -> str:
        return (f"SolveStats(wall_time={self.wall_time:.3g}, iterations={self.iterations}, status={self.status!r}, "
                f"fallback={self.fallback}, cost={self.cost:.6g}, slack={self.slack:.3g}, "
                f"infeasibility={self.infeasibility:.3g}, qp_primal={self.qp_primal:.3g}, "
                f"qp_dual={self.qp_dual:.3g}, step={self.step:.3g}, cold_start={self.cold_start})")


class _WarmStart:
    """One env's solver memory: the last accepted primal(-dual) solution as CasADi DMs (no conversions per call)."""

    __slots__ = ("w", "lam_x", "lam_g", "cold")

    def __init__(self, nw: int, ng: int) -> None:
        self.w, self.lam_x, self.lam_g = ca.DM.zeros(nw), ca.DM.zeros(nw), ca.DM.zeros(ng)
        self.cold = True


def _check_real_observation(observation: Any) -> None:
    """Refuse observations that are not real numbers before they are converted to float (``np.asarray(['0.1'],
    float)`` would parse strings, and complex numbers would lose their imaginary part).

    :raises ValueError: naming ``observation``.
    """
    if isinstance(observation, np.ndarray):
        kind = observation.dtype.kind
    elif isinstance(observation, (str, bytes, dict, set)) or not hasattr(observation, "__len__"):
        raise ValueError(f"observation must be an array of real numbers, got {type(observation).__name__}")
    else:
        try:
            kind = np.asarray(observation).dtype.kind
        except (TypeError, ValueError) as exc:
            raise ValueError(f"observation must be an array of real numbers, got {observation!r:.80}") from exc
    if kind not in "iuf":
        raise ValueError(f"observation must be an array of real numbers (integer or float), got dtype kind {kind!r}")


class ADRCMPCPolicy:
    """The paper's dual closed-loop controller's outer loop: MPC (26)-(33) with the terminal controller (28) as
    fallback. The inner ADRC loop is the env's servo (``inner_loop="adrc"``, the default).

    The problem is built once at construction (and its linearization compiled, or loaded from the cache); each
    :meth:`predict` only fills parameters and calls one CasADi Function per env (or one for the batch).

    The policy pickles by its settings and warm starts, not its solver: unpickling rebuilds the solver (the
    compiled code comes from the cache) and continues from the same warm starts. One policy serves one thread at a
    time (its step Functions write into arrays it owns); give each thread or process its own copy.

    :param robot: the robot (``d`` of (4)-(5); ``a``, ``b`` of the diamond (25); ``rho`` of (32)).
    :param layout: the env's observation layout; its preview must cover the horizon ``T``.
    :param control_dt: outer-loop period ``h`` [s] (the warm start's shift, and ``eps`` of Theorem 4).
    :param weights: ``P``, ``R`` and the terminal weight of (26).
    :param config: grid, solver and constraint settings.
    :raises ValueError: an argument of the wrong type, or a preview shorter than the horizon.
    """

    def __init__(
        self,
        robot: RobotParams,
        layout: ObservationLayout,
        control_dt: float = 0.01,
        weights: CostWeights | None = None,
        config: MPCConfig | None = None,
    ) -> None:
        check_instance("robot", robot, RobotParams, "a wmr_gym.RobotParams")
        check_instance("layout", layout, ObservationLayout, "a wmr_gym.ObservationLayout")
        control_dt = check_positive("control_dt", control_dt, unit="s")
        weights = CostWeights() if weights is None else weights
        check_instance("weights", weights, CostWeights, "a wmr_gym.CostWeights")
        config = MPCConfig() if config is None else config
        check_instance("config", config, MPCConfig, "a baselines.mpc.MPCConfig")
        if layout.horizon < config.horizon * (1.0 - 1e-9):
            raise ValueError(
                f"the observation's preview covers preview_steps x preview_dt = {layout.preview_steps} x "
                f"{layout.preview_dt} = {layout.horizon:g} s, less than the MPC horizon horizon_steps x horizon_dt = "
                f"{config.horizon_steps} x {config.horizon_dt} = {config.horizon:g} s; make the env with a longer "
                f"preview (e.g. preview_steps={math.ceil(config.horizon / layout.preview_dt - 1e-9)}) or shorten the "
                "horizon")
        self.robot = robot
        self.layout = layout
        self.control_dt = float(control_dt)
        self.weights = weights
        self.config = config
        self.solver = config.resolved_solver
        self.rho = robot.rho
        k = min(config.k1, config.k2)
        self.epsilon = config.epsilon if config.epsilon is not None else \
            terminal_radius(self.rho, config.horizon, self.control_dt, k)
        if config.terminal_constraint != "none" and not self.epsilon < self.rho:
            raise ValueError(f"MPCConfig.epsilon={self.epsilon} must be below rho={self.rho:.6g} ((33) needs eps < rho)")

        n, dt = config.horizon_steps, config.horizon_dt
        self._n = n
        self._times = np.arange(n + 1) * dt
        # The observation gives u_r at 0, dp, ..., P dp; the grid needs it at 0, dt, ..., N dt.
        preview_times = np.arange(layout.preview_steps + 1) * layout.preview_dt
        if n == layout.preview_steps and abs(dt - layout.preview_dt) <= 1e-12 * dt:
            self._interp: np.ndarray | None = None
        else:
            self._interp = interpolation_matrix(preview_times, self._times)
        self._ur_slice = slice(layout.reference_velocity.start, layout.preview.stop)
        self.qpsol = config.resolved_qpsol
        self._problem = build_problem(
            robot, weights, n, dt, self.rho, self.epsilon, config.terminal_constraint, config.slack_weight,
            config.k1, config.k2, slack_bound_every_node=self.solver != "ipopt")
        self._layout = self._problem.layout
        self._nw, self._ng = self._layout.nw, self._layout.ng
        self._lbx, self._ubx = self._problem.lbx, self._problem.ubx
        self._lbg, self._ubg = self._problem.lbg, self._problem.ubg
        self._rti: RealTimeIteration | None = None
        self._zeros = np.zeros(self._nw)
        if self.solver == "rti":
            horizon = build_horizon(robot, weights, n, dt, config.slack_weight, config.k1, config.k2)
            self._rti = RealTimeIteration(self._problem, horizon, stage_function(robot, weights, dt),
                                          self.control_dt / dt, self.qpsol, config.qp_max_iter, config.codegen,
                                          hpipm_tol=config.hpipm_tol, qp_interface=config.qp_interface)
        else:
            self._build_nlp()
        self._warm: list[_WarmStart] = []
        self.last_stats: list[SolveStats] = []
        self.solves = 0
        self.fallbacks = 0
        self.slack_active = 0
        self.reset(0)

    @property
    def compiled(self) -> bool:
        """Whether the real-time iteration runs compiled C (False: the CasADi VM, or another solver)."""
        return self._rti is not None and self._rti.compiled

    @property
    def direct_qp(self) -> bool:
        """Whether the real-time iteration calls HPIPM directly (:mod:`baselines.hpipm_qp`; False: CasADi's
        ``conic``, or another solver)."""
        return self._rti is not None and self._rti.direct

    # --- pickling: the settings and the warm starts, never the solver ------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        warm = [(np.asarray(ws.w).ravel(), np.asarray(ws.lam_x).ravel(), np.asarray(ws.lam_g).ravel(), ws.cold)
                for ws in self._warm]
        return {"args": (self.robot, self.layout, self.control_dt, self.weights, self.config), "warm": warm,
                "stack": [np.asarray(m) for m in self._stack], "stack_cold": self._stack_cold.copy(),
                "rti_plans": self._rti_plans.copy(),
                "counters": (self.solves, self.fallbacks, self.slack_active)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(*state["args"])
        self.reset(len(state["warm"]))
        for ws, (w, lam_x, lam_g, cold) in zip(self._warm, state["warm"]):
            # The RTI keeps its plans in numpy arrays (bound to its Functions' buffers), the others in DMs.
            ws.w = np.array(w) if self._rti is not None else ca.DM(w)
            ws.lam_x, ws.lam_g, ws.cold = ca.DM(lam_x), ca.DM(lam_g), cold
        if len(state["stack_cold"]) == len(self._warm):
            self._stack = [ca.DM(m) for m in state["stack"]]
            self._stack_cold = state["stack_cold"].copy()
            self._rti_plans = state["rti_plans"].copy()
        self.solves, self.fallbacks, self.slack_active = state["counters"]

    # --- construction -------------------------------------------------------------------------------------

    @classmethod
    def from_env(cls, env: Any, config: MPCConfig | None = None, **config_overrides: Any) -> "ADRCMPCPolicy":
        """Build from a ``WMRTrack-v0`` env (wrapped, or a vector env's sub-env): reads ``robot``, ``weights``,
        ``control_dt`` and ``observation_layout``. Warns if the env's servo is not ADRC (then this is not the
        paper's dual closed-loop controller).

        :param config: settings; ``config_overrides`` replace its fields (``from_env(env, solver="ipopt")``).
        :raises ValueError: the env's preview covers less than the horizon.
        """
        base = check_normalized_actions(env, "ADRCMPCPolicy")
        for name in ("robot", "observation_layout", "control_dt", "weights", "inner_loop"):
            if not hasattr(base, name):
                raise ValueError(f"env must be a WMRTrack-v0 env (it has no attribute {name!r}), got {env!r}")
        if config_overrides:
            current = config or MPCConfig()
            values = {f.name: getattr(current, f.name) for f in fields(MPCConfig)}
            unknown = sorted(set(config_overrides) - set(values))
            if unknown:
                raise ValueError(f"unknown MPCConfig field(s) {unknown}; valid choices: {sorted(values)}")
            config = MPCConfig(**{**values, **config_overrides})
        if base.inner_loop != "adrc":
            warnings.warn(
                f"the env's inner loop is {base.inner_loop!r}, not 'adrc': ADRCMPCPolicy then runs the MPC outer loop "
                "without the paper's ADRC servo, which is not the paper's dual closed-loop controller",
                UserWarning, stacklevel=2)
        return cls(base.robot, base.observation_layout, base.control_dt, base.weights, config)

    def _build_nlp(self) -> None:
        """``sqpmethod`` or IPOPT on the NLP, wrapped with the warm-start shift in one Function per start kind."""
        cfg = self.config
        nlp = self._problem.nlp
        warm_iter = cfg.max_iter if cfg.max_iter is not None else (100 if self.solver == "ipopt" else 1)
        cold_iter = cfg.cold_max_iter if cfg.cold_max_iter is not None else 50
        self._accepted = _IPOPT_ACCEPTED if self.solver == "ipopt" else _SQP_ACCEPTED
        self._solver = self._make_solver(nlp, warm_iter, "adrc_mpc")
        cold_solver = self._make_solver(nlp, cold_iter, "adrc_mpc_cold")
        n_par = self._problem.p.numel()
        self._step_warm = self._wrap_solver(self._solver, None, n_par)
        self._step_cold = self._wrap_solver(cold_solver, self._problem.cold_guess, n_par)
        # The batched path: one Function that runs the warm (0) or the cold (1) step, mapped over the batch.
        self._step_any = ca.Function.conditional("mpc_step_any", [self._step_warm], self._step_cold)
        self._mapped: dict[int, ca.Function] = {}

    def _make_solver(self, nlp: dict, max_iter: int, name: str) -> ca.Function:
        cfg = self.config
        if self.solver == "ipopt":
            ipopt = {
                "print_level": 0, "sb": "yes", "tol": cfg.tol, "acceptable_tol": 1e-4, "max_iter": max_iter,
                # The full warm start: without these IPOPT pushes the shifted solution away from the bounds and
                # restarts mu at 0.1, which costs it most of the warm start's gain.
                "warm_start_init_point": "yes", "mu_init": 1e-3,
                "warm_start_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6,
                "warm_start_slack_bound_push": 1e-6, "warm_start_bound_frac": 1e-6,
                "warm_start_slack_bound_frac": 1e-6,
            }
            if cfg.time_budget is not None:
                ipopt["max_wall_time"] = cfg.time_budget
            return ca.nlpsol(name, "ipopt", nlp, {"expand": True, "print_time": False, "ipopt": ipopt})
        n = cfg.horizon_steps
        qpsol = self.qpsol
        if qpsol == "hpipm":
            # The OCP structure of the stage-wise layout: N stages, 4 states, 2 commands, one (32)/(33) row per node
            # from node 1 on.
            qp_opts = {"N": n, "nx": [4] * (n + 1), "nu": [2] * n + [0], "ng": [0] + [1] * n,
                       "hpipm": {"mode": "robust", "iter_max": 50}, "error_on_fail": False}
        else:
            qp_opts = {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}
        opts = {
            "expand": True, "print_time": False, "print_header": False, "print_iteration": False,
            "print_status": False, "qpsol": qpsol, "qpsol_options": qp_opts,
            "hessian_approximation": "exact",
            # The exact Hessian of the Lagrangian is indefinite away from the optimum (the rotation terms of (4)).
            "convexify_strategy": "regularize",
            "max_iter": max_iter, "tol_pr": cfg.tol, "tol_du": cfg.tol, "error_on_fail": False,
        }
        return ca.nlpsol(name, "sqpmethod", nlp, opts)

    def _shift_matrices(self) -> tuple[ca.DM, ca.DM]:
        """Sparse maps of the previous primal (and bound-multiplier) vector and of the constraint multipliers onto
        their warm starts one control step ``h`` later (:func:`baselines.mpc_problem.shift_matrices`)."""
        return shift_matrices(self._layout, self.control_dt / self.config.horizon_dt)

    def _wrap_solver(self, solver: ca.Function, cold_guess: ca.Function | None, n_par: int) -> ca.Function:
        """One CasADi call per control step: warm-start shift, solve, infeasibility, first command.

        Converting numpy arrays to DMs costs ~20 us each, so the warm start stays in DMs from call to call and
        the shift happens inside the graph (a sparse matrix product).
        """
        lay, nw, ng = self._layout, self._nw, self._ng
        w_prev, lx_prev, lg_prev = ca.MX.sym("w_prev", nw), ca.MX.sym("lam_x_prev", nw), ca.MX.sym("lam_g_prev", ng)
        p = ca.MX.sym("p", n_par)
        measured = p[:3]
        mw, mg = self._shift_matrices()
        theta = np.array(lay.x)[:, 2]
        if cold_guess is None:
            w_s = ca.mtimes(mw, w_prev)
            # theta_e is wrapped in the observation but continuous in the plan: keep the plan on the measured branch.
            turn = 2 * math.pi * ca.floor((w_s[int(theta[0])] - p[2]) / (2 * math.pi) + 0.5)
            theta_mask = np.zeros(nw)
            theta_mask[theta] = 1.0
            w_s = w_s - turn * ca.DM(theta_mask)
            x_init = ca.vertcat(measured, w_s[3:])
            lx_init, lg_init = ca.mtimes(mw, lx_prev), ca.mtimes(mg, lg_prev)
        else:
            x_init, lx_init, lg_init = cold_guess(measured, p[3:]), ca.DM.zeros(nw), ca.DM.zeros(ng)
        lbx = ca.vertcat(measured, ca.DM(self._lbx[3:]))
        ubx = ca.vertcat(measured, ca.DM(self._ubx[3:]))
        sol = solver(x0=x_init, p=p, lbx=lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg,
                     lam_x0=lx_init, lam_g0=lg_init)
        w, g = sol["x"], sol["g"]
        gap = np.array(lay.gap).ravel()
        violation = [ca.mmax(ca.fabs(g[gap.tolist()])), ca.mmax(ca.fabs(w[:3] - measured))]
        finite = np.flatnonzero(np.isfinite(self._ubg[lay.row]))
        if finite.size:
            violation.append(ca.mmax(g[lay.row[finite].tolist()] - ca.DM(self._ubg[lay.row[finite]])))
        s_all = w[np.array(lay.u).ravel().tolist()]
        violation += [ca.mmax(ca.fabs(s_all)) - 1.0, -ca.mmin(w[lay.sigma.tolist()]), 0]
        infeasibility = ca.mmax(ca.vertcat(*violation))
        u0 = lay.u[0]
        return ca.Function("mpc_step", [w_prev, lx_prev, lg_prev, p],
                           [w, sol["lam_x"], sol["lam_g"], sol["f"], infeasibility, w[int(u0[0]):int(u0[1]) + 1],
                            w[int(lay.sigma[-1])]],
                           ["w_prev", "lam_x_prev", "lam_g_prev", "p"],
                           ["w", "lam_x", "lam_g", "f", "infeasibility", "s0", "sigma"])

    # --- the policy ---------------------------------------------------------------------------------------

    def reset(self, n_envs: int | None = None) -> None:
        """Forget every warm start (and set the number of envs, if given). The counters are kept."""
        count = len(self._warm) if n_envs is None else n_envs
        self._warm = [_WarmStart(self._nw, self._ng) for _ in range(count)]
        self.last_stats = [SolveStats() for _ in range(count)]
        # The mapped path's memory: the warm starts stacked column-wise, and which env starts cold.
        self._stack = [ca.DM.zeros(self._nw, count), ca.DM.zeros(self._nw, count), ca.DM.zeros(self._ng, count)]
        self._stack_cold = np.ones(count, dtype=bool)
        self._rti_plans = np.zeros((count, self._nw))  # the RTI's mapped path: one plan per row

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """SB3-style ``predict``: solve the MPC for each observation and return the first planned command (35).

        :param observation: one observation ``(dim,)`` or a batch ``(n_envs, dim)`` of the env's layout (real
            numbers).
        :param state: passed through (SB3's recurrent state; the warm starts live in the policy, one per row).
        :param episode_start: bool (or 0/1) per env; ``True`` resets that env's warm start (a new episode began).
        :param deterministic: accepted for SB3 compatibility; the MPC is deterministic.
        :return: ``(action, state)``, the action float32 ``(2,)`` or ``(n_envs, 2)`` in the normalized space.
        :raises ValueError: naming ``observation`` (not real numbers, wrong shape, non-finite) or ``episode_start``
            (not bools, wrong length).
        """
        obs, single = self._observations(observation)
        n_envs = obs.shape[0]
        starts = check_episode_start(episode_start, n_envs)
        if n_envs != len(self._warm):
            self.reset(n_envs)
        if starts is not None and starts.any():
            for i in np.flatnonzero(starts):
                self._warm[i] = _WarmStart(self._nw, self._ng)
            self._stack_cold[starts] = True
        if single and self._rti is not None:
            # One env, the common case: the least numpy per step. The clip is a guard against bound relaxation.
            s1, s2 = self._solve_one(obs[0], 0).tolist()
            action = np.array((min(1.0, max(-1.0, s1)), min(1.0, max(-1.0, s2))), dtype=np.float32)
            return action, state
        if self.config.resolved_batch == "map" and (n_envs > 1 or self.solver != "rti"):
            actions = self._solve_mapped(obs).astype(np.float32)
        else:
            actions = np.empty((n_envs, 2), dtype=np.float32)
            for i in range(n_envs):
                actions[i] = self._solve_one(obs[i], i)
        # float32 of a value in [-1, 1] stays in [-1, 1]; the clip is a guard against bound relaxation.
        np.clip(actions, -1.0, 1.0, out=actions)
        return (actions[0] if single else actions), state

    def _observations(self, observation: Any) -> tuple[np.ndarray, bool]:
        """The observations as a float64 ``(n, dim)`` array and whether one was given, checked: a finite real array
        of this layout's size takes a fast path, anything else :func:`baselines.terminal_controller.check_observation`
        and its messages.

        :raises ValueError: naming ``observation``.
        """
        if isinstance(observation, np.ndarray) and observation.dtype.kind == "f" \
                and observation.shape[-1:] == (self.layout.size,) and observation.ndim <= 2:
            obs = observation.astype(np.float64, copy=False)
            if obs.ndim == 1:
                obs = obs[None, :]
            if np.isfinite(obs).all():
                return obs, observation.ndim == 1
        _check_real_observation(observation)
        return check_observation(observation, self.layout)

    def _parameters(self, obs: np.ndarray) -> np.ndarray:
        """The NLP's parameters ``(x_e, y_e, theta_e, u_r at the N + 1 nodes)``, one row per observation."""
        h0 = self.layout.heading_error.start
        theta_e = np.arctan2(obs[:, h0], obs[:, h0 + 1])
        ur = obs[:, self._ur_slice]
        if self._interp is not None:
            ur = np.matmul(self._interp, ur.reshape(len(obs), -1, 2)).reshape(len(obs), -1)
        return np.column_stack((obs[:, self.layout.tracking_error], theta_e, ur))

    def _fallback_action(self, p: np.ndarray) -> np.ndarray:
        """Law (28) projected onto the diamond, for parameter rows ``p``."""
        return terminal_action(p[..., 0], p[..., 1], p[..., 2], p[..., 3], p[..., 4], self.robot, self.config.k1,
                               self.config.k2)

    # --- the real-time iteration --------------------------------------------------------------------------

    def _rti_verdict(self, values: list[float], wall: float) -> tuple[str | None, bool]:
        """Why an RTI step is rejected (None: accepted), and whether its plan may warm-start the next step.

        A QP step is accepted when it is finite, the QP's residuals are below ``qp_tol`` (HPIPM really solved
        the QP) and the new plan's primal infeasibility is below ``max_infeasibility``.

        :param values: the step's :data:`~baselines.mpc_rti.INFO_FIELDS` as Python floats.
        """
        cfg = self.config
        if not all(map(math.isfinite, values)):
            return "QP step rejected: non-finite step", False
        if values[5] > cfg.qp_tol or values[6] > cfg.qp_tol:
            return (f"QP step rejected: QP residuals primal {values[5]:.2e}, dual {values[6]:.2e} > qp_tol "
                    f"{cfg.qp_tol:.0e}"), False
        if not values[3] <= cfg.max_infeasibility:
            # Not yet feasible but the QP was solved: the next step continues from it.
            return f"infeasible iterate ({values[3]:.2e} > max_infeasibility)", True
        if cfg.time_budget is not None and wall > cfg.time_budget:
            return f"time budget overrun ({wall * 1e3:.2f} ms > {cfg.time_budget * 1e3:.2f} ms)", True
        return None, True

    def _rti_stats(self, i: int, plan: Any, info: np.ndarray, steps: int, wall: float, cold: bool,
                   p: np.ndarray) -> tuple[SolveStats, bool]:
        """Record env ``i``'s step; return its stats and whether it was accepted (counters updated)."""
        values = info.tolist()  # Python floats: cheaper to test and store than numpy scalars, this runs every step
        reason, usable = self._rti_verdict(values, wall)
        if reason is None:
            status = "QP step accepted" if steps == 1 else (
                f"converged after {steps} QP steps" if values[7] <= self.config.tol else f"{steps} QP steps accepted")
        else:
            status = f"fallback: {reason}"
        st = SolveStats(wall_time=wall, iterations=steps, status=status, success=reason is None,
                        fallback=reason is not None, cost=values[2] if reason is None else math.nan,
                        slack=values[4], infeasibility=values[3], cold_start=cold, plan=plan, x0=p[:3],
                        robot=self.robot, times=self._times, layout=self._layout, qp_primal=values[5],
                        qp_dual=values[6], step=values[7])
        self.last_stats[i] = st
        self.solves += 1
        if reason is None:
            if st.slack > 1e-9:
                self.slack_active += 1
        else:
            self.fallbacks += 1
        return st, usable

    def _solve_one_rti(self, p: np.ndarray, i: int) -> np.ndarray:
        warm = self._warm[i]
        cfg = self.config
        cold = warm.cold
        t0 = time.perf_counter()
        w_prev = warm.w if isinstance(warm.w, np.ndarray) else self._zeros
        plan, info, steps = self._rti.solve_one(w_prev, p, cold, cfg.max_iter or 1, cfg.cold_max_iter or 50, cfg.tol)
        wall = time.perf_counter() - t0
        st, usable = self._rti_stats(i, plan, info, steps, wall, cold, p)
        if usable:
            warm.w, warm.cold = plan, False
        else:
            warm.cold = True
        return info[:2] if st.success else self._fallback_action(p)

    def _solve_mapped_rti(self, obs: np.ndarray) -> np.ndarray:
        """All envs in one mapped call of the step (threads), then further iterations for the envs that need them
        (cold starts, ``max_iter > 1``) in mapped calls of the iteration: the per-env loop's arithmetic exactly."""
        cfg, rti = self.config, self._rti
        n_envs = len(obs)
        p = self._parameters(obs)
        cold = self._stack_cold.copy()
        plans_prev = self._rti_plans if self._rti_plans.shape == (n_envs, self._nw) else np.zeros((n_envs, self._nw))
        t0 = time.perf_counter()
        plans, info = rti.mapped("any", n_envs, cfg.batch_threads)(cold, plans_prev, p)
        steps = np.ones(n_envs, dtype=int)
        caps = np.where(cold, cfg.cold_max_iter or 50, cfg.max_iter or 1)
        active = (steps < caps) & (info[:, 7] > cfg.tol) & np.all(np.isfinite(info), axis=1)
        while active.any():
            # Only the envs still iterating: a cold start after one env's reset iterates 10-20 times, and mapping
            # every env's QP for it made a sixth of the calls of residual training over the MPC. The mapped call's
            # width is the next power of two (padded with repeats of an active env, whose columns are dropped), so
            # at most log2(N) + 1 mapped Functions are ever built, none after the first few steps.
            idx = np.flatnonzero(active)
            width = min(n_envs, 1 << (len(idx) - 1).bit_length())
            cols = np.resize(idx, width)
            more, more_info = rti.mapped("iterate", width, cfg.batch_threads)(plans[cols], p[cols])
            plans[idx], info[idx] = more[:len(idx)], more_info[:len(idx)]
            steps[idx] += 1
            active &= (steps < caps) & (info[:, 7] > cfg.tol) & np.all(np.isfinite(info), axis=1)
        wall = time.perf_counter() - t0
        actions = np.empty((n_envs, 2))
        usable = np.zeros(n_envs, dtype=bool)
        share = wall / n_envs
        for i in range(n_envs):
            st, usable[i] = self._rti_stats(i, plans[i], info[i], int(steps[i]), share, bool(cold[i]), p[i])
            actions[i] = info[i, :2] if st.success else self._fallback_action(p[i])
        self._rti_plans = plans
        self._stack_cold = ~usable
        return actions

    # --- sqpmethod and IPOPT ------------------------------------------------------------------------------

    def _mapped_step(self, n_envs: int) -> ca.Function:
        """The per-step Function mapped over ``n_envs`` problems on ``batch_threads`` threads (built once per size)."""
        step = self._mapped.get(n_envs)
        if step is None:
            step = self._step_any.map(n_envs, "thread", self.config.batch_threads)
            self._mapped[n_envs] = step
        return step

    def _solve_mapped(self, obs: np.ndarray) -> np.ndarray:
        """All envs in one CasADi call (no Python loop of solver calls). For ``"sqp-rti"`` and IPOPT, CasADi reports
        no solver status from inside a map, so a plan is accepted on its outputs alone: finite, primal infeasibility
        below ``max_infeasibility``, and the batch within ``time_budget``; ``SolveStats.iterations`` is -1 and
        ``status`` is ``"mapped"``."""
        if self._rti is not None:
            return self._solve_mapped_rti(obs)
        n_envs = len(obs)
        p = self._parameters(obs)
        cold = self._stack_cold.copy()
        step = self._mapped_step(n_envs)
        t0 = time.perf_counter()
        w, lam_x, lam_g, f, infeasibility, s0, sigma = step.call(
            [ca.DM(cold.astype(float)).T, *self._stack, ca.DM(p.T)])
        wall = time.perf_counter() - t0
        self.solves += n_envs
        plans = np.asarray(w)
        f, infeasibility, sigma = (np.asarray(v).ravel() for v in (f, infeasibility, sigma))
        s0 = np.asarray(s0).T
        usable = np.isfinite(infeasibility) & np.all(np.isfinite(plans), axis=0)
        accepted = usable & (infeasibility <= self.config.max_infeasibility)
        over_budget = self.config.time_budget is not None and wall > self.config.time_budget
        if over_budget:
            accepted[:] = False
        # Accepted and usable (capped but not yet feasible) iterates are the next warm start; failed ones start cold.
        self._stack = [w, lam_x, lam_g]
        self._stack_cold = ~usable
        actions = s0.copy()
        share = wall / n_envs
        for i in range(n_envs):
            st = SolveStats(wall_time=share, iterations=-1, status="mapped", success=bool(accepted[i]),
                            fallback=not accepted[i], cost=float(f[i]), slack=float(sigma[i]),
                            infeasibility=float(infeasibility[i]), cold_start=bool(cold[i]), plan=plans[:, i],
                            x0=p[i, :3], robot=self.robot, times=self._times, layout=self._layout)
            self.last_stats[i] = st
            if accepted[i]:
                if st.slack > 1e-9:
                    self.slack_active += 1
                continue
            self.fallbacks += 1
            if not usable[i]:
                reason = "non-finite iterate"
            elif over_budget:
                reason = f"time budget overrun ({wall * 1e3:.2f} ms > {self.config.time_budget * 1e3:.2f} ms)"
            else:
                reason = f"infeasible iterate ({infeasibility[i]:.2e} > max_infeasibility)"
            st.status, st.cost = f"fallback: {reason}", math.nan
        rejected = np.flatnonzero(~accepted)
        if rejected.size:
            actions[rejected] = self._fallback_action(p[rejected])
        return actions

    def _parameters_one(self, obs: np.ndarray) -> np.ndarray:
        """:meth:`_parameters` of one observation, in fewer numpy calls (it runs every control step)."""
        h0 = self.layout.heading_error.start
        ur = obs[self._ur_slice]
        if self._interp is not None:
            ur = (self._interp @ ur.reshape(-1, 2)).ravel()
        e0 = self.layout.tracking_error.start
        # np.arctan2, not math.atan2: the batch path's vectorized arctan2 and math.atan2 differ in the last bit in ~7 %
        # of cases, and per-env and batched plans must be equal.
        return np.concatenate((obs[e0:e0 + 2], (np.arctan2(obs[h0], obs[h0 + 1]),), ur))

    def _solve_one(self, obs: np.ndarray, i: int) -> np.ndarray:
        p = self._parameters_one(obs)
        if self._rti is not None:
            return self._solve_one_rti(p, i)
        warm = self._warm[i]
        cold = warm.cold

        step = self._step_cold if cold else self._step_warm
        t0 = time.perf_counter()
        w, lam_x, lam_g, f, infeasibility, s0, sigma = step.call([warm.w, warm.lam_x, warm.lam_g, ca.DM(p)])
        wall = time.perf_counter() - t0
        stats = step.stats()
        self.solves += 1

        status = str(stats.get("return_status", "unknown"))
        infeasibility = float(infeasibility)
        reason = None
        usable = status in self._accepted and math.isfinite(infeasibility)
        if not usable:
            reason = status
        elif not infeasibility <= self.config.max_infeasibility:
            reason = f"infeasible iterate ({infeasibility:.2e} > max_infeasibility) after {status}"
        elif self.config.time_budget is not None and wall > self.config.time_budget:
            reason = f"time budget overrun ({wall * 1e3:.2f} ms > {self.config.time_budget * 1e3:.2f} ms)"
        st = SolveStats(wall_time=wall, iterations=int(stats.get("iter_count", 0)), status=status,
                        success=reason is None, fallback=reason is not None, cost=float(f), slack=float(sigma),
                        infeasibility=infeasibility, cold_start=cold, plan=w, x0=p[:3], robot=self.robot,
                        times=self._times, layout=self._layout)
        self.last_stats[i] = st
        if reason is None:
            warm.w, warm.lam_x, warm.lam_g, warm.cold = w, lam_x, lam_g, False
            if st.slack > 1e-9:
                self.slack_active += 1
            return np.array(s0.nonzeros())
        self.fallbacks += 1
        if usable:
            # A capped iterate that is not yet feasible is still the best guess: the next SQP step continues from it.
            warm.w, warm.lam_x, warm.lam_g, warm.cold = w, lam_x, lam_g, False
        else:
            # A failed solve leaves nothing trustworthy to warm-start from: the next call starts cold.
            warm.cold = True
        st.status, st.cost = f"fallback: {reason}", math.nan
        return self._fallback_action(p)

    # --- statistics ---------------------------------------------------------------------------------------

    @property
    def fallback_rate(self) -> float:
        """Fraction of solves that ended in the fallback."""
        return self.fallbacks / self.solves if self.solves else 0.0
