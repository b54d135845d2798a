"""The paper's outer loop: the nonlinear MPC (26)-(33) of section 4, as an SB3-style policy.

The optimal control problem, transcribed once by multiple shooting on a grid of ``N`` stages of ``dt``
(``T = N dt``) and solved every control step ``h`` from the observation alone:

- decision variables: the normalized command ``s_k = (v/a + w/b, v/a - w/b)`` per stage (piecewise constant),
  so the diamond (25) is the box ``-1 <= s <= 1``, i.e. exactly the two two-sided rows
  ``-1 <= v/a +- w/b <= 1``; the error states ``(x_e, y_e, theta_e)`` at the nodes, the first fixed to the
  measurement by its bounds; the slack ``sigma`` as a fourth state held constant along the horizon. Ordered
  stage-wise, ``[X_0 s_0 X_1 s_1 ... X_N]`` (see :class:`_PlanLayout`), so every row couples neighbouring stages
  only: the banded shape structure-exploiting QP solvers (HPIPM) need, and one that gives qrqp's sparse QR
  little fill-in (at 300 stages the QP took 11.9 ms with the former ``[s_k, x_{k+1}]`` blocks and a trailing slack,
  1.1 ms now);
- parameters: the measured error ``(x_e, y_e, theta_e)(t)`` and ``u_r = (v_r, w_r)`` at the ``N + 1`` grid
  nodes, taken from the observation's preview (linearly interpolated when the grids differ);
- prediction (30): :func:`wmr_gym.model.error_dynamics` (4)-(5) with ``theta_e' = w_r - w_c``, RK4 per stage with
  ``u_r`` linear within the stage; the stage cost ``L`` of (26) integrated by the same RK4 as a quadrature state;
- cost (26): ``sum_k int L + 1/2 ||xi_e(t+T)||^2`` (+ the slack's penalty);
- (32) ``||xi_e(t + k dt)||^2 <= (rho T / (k dt))^2 + sigma`` at every node ``k >= 1``;
- (33) ``||xi_e(t+T)||^2 <= eps^2 + sigma``, ``eps = rho exp(-2 min(k1, k2) h)`` by Theorem 4's condition.

``sigma >= 0`` softens (32)-(33) by an exact (L1) penalty: while the hard problem is feasible and the penalty
exceeds the constraint's multiplier the optimum is the hard optimum (``sigma = 0``); when no command can meet
them (a far start) the plan is the least-violating one instead of a failure. ``terminal_constraint="hard"`` fixes
``sigma = 0`` (the paper's problem as printed; infeasibility then ends in the fallback).
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from baselines.terminal_controller import (
    check_normalized_actions,
    check_observation,
    terminal_action,
    terminal_control,
)
from wmr_gym.model import (
    CostWeights,
    RobotParams,
    diamond_to_velocity,
    error_dynamics,
    kinematic_error_control,
    stage_cost,
    velocity_to_diamond,
)
from wmr_gym.observation import ObservationLayout

SOLVERS = ("sqp", "ipopt")
QP_SOLVERS = ("auto", "hpipm", "qrqp")
BATCH_MODES = ("loop", "map")
TERMINAL_CONSTRAINTS = ("soft", "hard", "none")

#: sqpmethod return statuses after which the iterate is a usable plan (the iteration cap is the RTI-like budget).
_SQP_ACCEPTED = ("Solve_Succeeded", "Maximum_Iterations_Exceeded", "Search_Direction_Becomes_Too_Small")
_IPOPT_ACCEPTED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


@dataclass(frozen=True)
class MPCConfig:
    """Settings of :class:`ADRCMPCPolicy`.

    :param horizon_steps: number of stages ``N`` of the prediction grid; ``T = N dt``.
    :param horizon_dt: stage length ``dt`` [s]. Default 30 x 0.1 s (T = 3 s, the env's default preview exactly);
        the paper-faithful grid is 300 x 0.01 s (``dt = h``), see :meth:`paper`.
    :param solver: ``"sqp"`` (CasADi ``sqpmethod`` + the QP solver ``qpsol``, exact Hessian, iteration cap ``max_iter``: the fast
        default) or ``"ipopt"`` (interior point, full primal-dual warm start: the robust setting).
    :param max_iter: iteration cap of a warm-started solve; ``None``: 1 for SQP (real-time iteration: one SQP step
        per control step from the shifted plan), 100 for IPOPT. The capped iterate is used
        when its primal infeasibility is below ``max_infeasibility``).
    :param cold_max_iter: iteration cap of a cold solve (first step of an episode, or after a failure), which
        starts from law (28) rolled out over the horizon; ``None``: 50.
    :param tol: optimality/feasibility tolerance passed to the solver.
    :param max_infeasibility: largest primal infeasibility (inf-norm of the shooting defects and constraint
        violations) of an accepted plan; above it the fallback is used.
    :param time_budget: wall-clock budget of one solve [s]; a solve that takes longer is discarded for the
        fallback (and IPOPT is told ``max_wall_time``). ``None`` (default) disables it, so results do not depend on
        the machine's load; set it to ``control_dt`` for a real-time check.
    :param terminal_constraint: ``"soft"`` (default: (32)-(33) with an exact penalty slack), ``"hard"`` or ``"none"``
        (drops (32)-(33), keeps the terminal penalty).
    :param slack_weight: weight of the L1 penalty on the slack ``sigma`` [1/m^2].
    :param epsilon: radius ``eps`` of the terminal set (33) [m]; ``None``: ``rho exp(-2 min(k1, k2) h)``, the
        smallest value Theorem 4's condition ``2 k h >= ln(rho / eps)`` allows.
    :param k1: gain ``k_1`` of the terminal controller (28) (fallback, and ``k`` of Theorem 4).
    :param k2: gain ``k_2`` of (28).
    :param qpsol: QP solver of the SQP setting: ``"hpipm"`` (Riccati-based interior point on the stage structure),
        ``"qrqp"`` (CasADi's sparse active-set QP: ~20% faster medians in closed loop on this layout, but its QP
        fails on far, infeasible starts, e.g. 9 m off with ``epsilon=1e-3``) or ``"auto"`` (default: HPIPM).
    :param batch: how :meth:`ADRCMPCPolicy.predict` solves a batch: ``"loop"`` (default: one solver call per env,
        full solver statistics) or ``"map"`` (one call of the step Function mapped over the batch on
        ``batch_threads`` threads; no Python loop of solver calls, but CasADi reports no solver status from inside a
        map: plans are accepted on their primal infeasibility and ``SolveStats.iterations`` is -1).
    :param batch_threads: threads of ``batch="map"``.
    """

    horizon_steps: int = 30
    horizon_dt: float = 0.1
    solver: str = "sqp"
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
    batch: str = "loop"
    batch_threads: int = 2

    def __post_init__(self) -> None:
        if isinstance(self.horizon_steps, bool) or not isinstance(self.horizon_steps, (int, np.integer)) \
                or self.horizon_steps < 1:
            raise ValueError(f"MPCConfig.horizon_steps must be a whole number >= 1, got {self.horizon_steps!r}")
        if not (isinstance(self.horizon_dt, (int, float)) and math.isfinite(self.horizon_dt) and self.horizon_dt > 0):
            raise ValueError(f"MPCConfig.horizon_dt must be a finite positive number [s], got {self.horizon_dt!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"MPCConfig.solver={self.solver!r} is not known; valid choices: {list(SOLVERS)}")
        if self.batch not in BATCH_MODES:
            raise ValueError(f"MPCConfig.batch={self.batch!r} is not known; valid choices: {list(BATCH_MODES)}")
        if isinstance(self.batch_threads, bool) or not isinstance(self.batch_threads, (int, np.integer)) \
                or self.batch_threads < 1:
            raise ValueError(f"MPCConfig.batch_threads must be a whole number >= 1, got {self.batch_threads!r}")
        if self.qpsol not in QP_SOLVERS:
            raise ValueError(f"MPCConfig.qpsol={self.qpsol!r} is not known; valid choices: {list(QP_SOLVERS)}")
        if self.terminal_constraint not in TERMINAL_CONSTRAINTS:
            raise ValueError(f"MPCConfig.terminal_constraint={self.terminal_constraint!r} is not known; valid "
                             f"choices: {list(TERMINAL_CONSTRAINTS)}")
        for name in ("max_iter", "cold_max_iter"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer))
                                      or value < 1):
                raise ValueError(f"MPCConfig.{name} must be None or a whole number >= 1, got {value!r}")
        for name in ("tol", "max_infeasibility", "slack_weight", "k1", "k2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"MPCConfig.{name} must be a finite positive number, got {value!r}")
        for name in ("time_budget", "epsilon"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"MPCConfig.{name} must be None or a finite positive number, got {value!r}")

    @property
    def resolved_qpsol(self) -> str:
        """The QP solver of the SQP setting that ``qpsol="auto"`` stands for."""
        return "hpipm" if self.qpsol == "auto" else self.qpsol

    @property
    def horizon(self) -> float:
        """Prediction horizon ``T = N dt`` [s]."""
        return self.horizon_steps * self.horizon_dt

    @classmethod
    def paper(cls, **overrides: Any) -> "MPCConfig":
        """The paper-faithful grid: 300 stages of ``h = 0.01`` s (T = 3 s)."""
        return cls(**{"horizon_steps": 300, "horizon_dt": 0.01, **overrides})


class SolveStats:
    """Statistics of one env's last call (the plan is decoded from the solver's output only when read).

    :ivar wall_time: wall time of the solver call, warm-start shift included [s].
    :ivar iterations: solver iterations.
    :ivar status: solver return status; ``"fallback: <why>"`` when the fallback was used.
    :ivar success: the plan was accepted (``fallback`` is its negation).
    :ivar fallback: the returned command is law (28) projected onto the diamond.
    :ivar cost: optimal cost ``J`` of (26) (with the slack's penalty); ``nan`` on fallback.
    :ivar slack: the slack ``sigma`` of (32)-(33) [m^2]; > 0 means they could not be met.
    :ivar infeasibility: primal infeasibility of the solver's iterate (shooting defects, violated rows).
    :ivar cold_start: the solve started from the rolled-out law (28) instead of the shifted previous plan.
    """

    __slots__ = ("wall_time", "iterations", "status", "success", "fallback", "cost", "slack", "infeasibility",
                 "cold_start", "_plan", "_x0", "_robot", "_times", "_layout")

    def __init__(self, wall_time: float = 0.0, iterations: int = 0, status: str = "not solved",
                 success: bool = False, fallback: bool = False, cost: float = math.nan, slack: float = 0.0,
                 infeasibility: float = math.nan, cold_start: bool = False, plan: Any = None,
                 x0: np.ndarray | None = None, robot: RobotParams | None = None,
                 times: np.ndarray | None = None, layout: "_PlanLayout | None" = None) -> None:
        self.wall_time, self.iterations, self.status = wall_time, iterations, status
        self.success, self.fallback, self.cost, self.slack = success, fallback, cost, slack
        self.infeasibility, self.cold_start = infeasibility, cold_start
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
                f"infeasibility={self.infeasibility:.3g}, cold_start={self.cold_start})")


class _PlanLayout:
    """Where each quantity sits in the decision vector ``w`` and the constraint vector ``g`` (stage-wise order).

    ``w = [X_0 s_0 X_1 s_1 ... X_{N-1} s_{N-1} X_N]`` with ``X_k = (x_e, y_e, theta_e, sigma)`` at node ``k`` and
    ``s_k`` the normalized command of stage ``k``; ``g = [gap_0, gap_1, r_1, gap_2, r_2, ..., gap_{N-1}, r_{N-1},
    r_N]`` with ``gap_k = F(X_k, s_k) - X_{k+1}`` (4 rows) and ``r_k = ||xi_e(k)||^2 - sigma_k`` ((32), and (33) at
    ``k = N``).

    :ivar x: ``(N + 1, 4)`` indices of ``X_k`` in ``w``.
    :ivar u: ``(N, 2)`` indices of ``s_k`` in ``w``.
    :ivar sigma: ``(N + 1,)`` indices of ``sigma_k`` in ``w``.
    :ivar gap: ``(N, 4)`` indices of ``gap_k`` in ``g``.
    :ivar row: ``(N,)`` indices of ``r_1 .. r_N`` in ``g``.
    """

    __slots__ = ("n", "nw", "ng", "x", "u", "sigma", "gap", "row")

    def __init__(self, n: int) -> None:
        self.n, self.nw, self.ng = n, 6 * n + 4, 5 * n
        k = np.arange(n + 1)[:, None]
        self.x = 6 * k + np.arange(4)
        self.u = 6 * k[:n] + 4 + np.arange(2)
        self.sigma = self.x[:, 3]
        # gap_0 at 0..3; stage k >= 1 occupies 5 rows from 5 k - 1: gap_k, then r_k; r_N last.
        start = np.concatenate(([0], 5 * np.arange(1, n) - 1))
        self.gap = start[:, None] + np.arange(4)
        self.row = np.concatenate((start[1:] + 4, [5 * n - 1])).astype(int)


class _WarmStart:
    """One env's solver memory: the last accepted primal-dual solution as CasADi DMs (no conversions per call)."""

    __slots__ = ("w", "lam_x", "lam_g", "cold")

    def __init__(self, nw: int, ng: int) -> None:
        self.w, self.lam_x, self.lam_g = ca.DM.zeros(nw), ca.DM.zeros(nw), ca.DM.zeros(ng)
        self.cold = True


def _interpolation_matrix(src_times: np.ndarray, dst_times: np.ndarray) -> np.ndarray:
    """Matrix ``M`` with ``M @ f(src_times) = interp(dst_times)`` (linear, held at the ends)."""
    eye = np.eye(len(src_times))
    return np.stack([np.interp(dst_times, src_times, eye[:, j]) for j in range(len(src_times))], axis=1)


class ADRCMPCPolicy:
    """The paper's dual closed-loop controller's outer loop: MPC (26)-(33) with the terminal controller (28) as
    fallback. The inner ADRC loop is the env's servo (``inner_loop="adrc"``, the default).

    The NLP is built once at construction; each :meth:`predict` only fills parameters and calls the solver.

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
        if not isinstance(robot, RobotParams):
            raise ValueError(f"robot must be a wmr_gym.RobotParams, got {robot!r}")
        if not isinstance(layout, ObservationLayout):
            raise ValueError(f"layout must be a wmr_gym.ObservationLayout, got {layout!r}")
        if not (isinstance(control_dt, (int, float)) and math.isfinite(control_dt) and control_dt > 0):
            raise ValueError(f"control_dt must be a finite positive number [s], got {control_dt!r}")
        weights = CostWeights() if weights is None else weights
        if not isinstance(weights, CostWeights):
            raise ValueError(f"weights must be a wmr_gym.CostWeights, got {weights!r}")
        config = MPCConfig() if config is None else config
        if not isinstance(config, MPCConfig):
            raise ValueError(f"config must be a baselines.mpc.MPCConfig, got {config!r}")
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
        self.rho = robot.rho
        k = min(config.k1, config.k2)
        self.epsilon = config.epsilon if config.epsilon is not None else \
            self.rho * math.exp(-2.0 * k * self.control_dt)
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
            self._interp = _interpolation_matrix(preview_times, self._times)
        self._ur_slice = slice(layout.reference_velocity.start, layout.preview.stop)
        # The warm start moves forward by h = control_dt, a fraction of a stage on the default grid.
        self._shift = _interpolation_matrix(np.arange(n, dtype=float), np.arange(n) + self.control_dt / dt)
        self._layout = _PlanLayout(n)
        self.qpsol = config.resolved_qpsol
        self._build_nlp()
        self._warm: list[_WarmStart] = []
        self.last_stats: list[SolveStats] = []
        self.solves = 0
        self.fallbacks = 0
        self.slack_active = 0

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
            fields = {**(config or MPCConfig()).__dict__}
            unknown = sorted(set(config_overrides) - set(fields))
            if unknown:
                raise ValueError(f"unknown MPCConfig field(s) {unknown}; valid choices: {sorted(fields)}")
            config = MPCConfig(**{**fields, **config_overrides})
        if base.inner_loop != "adrc":
            warnings.warn(
                f"the env's inner loop is {base.inner_loop!r}, not 'adrc': ADRCMPCPolicy then runs the MPC outer loop "
                "without the paper's ADRC servo, which is not the paper's dual closed-loop controller",
                UserWarning, stacklevel=2)
        return cls(base.robot, base.observation_layout, base.control_dt, base.weights, config)

    def _build_nlp(self) -> None:
        cfg, robot, weights = self.config, self.robot, self.weights
        n, dt, d = cfg.horizon_steps, cfg.horizon_dt, robot.d
        lay = self._layout

        xs, s = ca.SX.sym("x", 3), ca.SX.sym("s", 2)
        ur0, ur1 = ca.SX.sym("ur0", 2), ca.SX.sym("ur1", 2)
        v_c, w_c = diamond_to_velocity(s[0], s[1], robot)

        def rate(x: Any, ur: Any) -> tuple[Any, Any]:
            dx = error_dynamics(x[0], x[1], x[2], v_c, w_c, ur[0], ur[1], d, ca)
            u_e1, u_e2 = kinematic_error_control(x[2], v_c, w_c, ur[0], ur[1], d, ca)
            return ca.vertcat(*dx), stage_cost(x[0], x[1], u_e1, u_e2, weights.P, weights.R)

        # RK4 with u_r linear over the stage; the cost rides along as a quadrature state.
        urm = 0.5 * (ur0 + ur1)
        k1, q1 = rate(xs, ur0)
        k2, q2 = rate(xs + 0.5 * dt * k1, urm)
        k3, q3 = rate(xs + 0.5 * dt * k2, urm)
        k4, q4 = rate(xs + dt * k3, ur1)
        x_next = xs + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        q = dt / 6.0 * (q1 + 2 * q2 + 2 * q3 + q4)
        stage = ca.Function("stage", [xs, s, ur0, ur1], [x_next, q])

        x0 = ca.SX.sym("x0", 3)
        ur = ca.SX.sym("ur", 2 * (n + 1))
        # Stage-wise layout [X_0 s_0 X_1 s_1 ... X_N] with the state X_k = (x_e, y_e, theta_e, sigma): the slack is a
        # state held constant along the horizon (sigma_{k+1} = sigma_k), so every row couples neighbours only, the
        # shape a Riccati-based QP solver (HPIPM) needs. X_0's error is fixed to the measurement by its bounds.
        w = ca.SX.sym("w", lay.nw)
        cost = 0
        g = []
        for k in range(n):
            x_k, s_k, x_k1 = w[lay.x[k]], w[lay.u[k]], w[lay.x[k + 1]]
            x_pred, q_k = stage(x_k[:3], s_k, ur[2 * k:2 * k + 2], ur[2 * k + 2:2 * k + 4])
            cost += q_k
            # Stage k's rows: the gap to X_{k+1}, then (32) at node k (none at node 0, the measurement).
            g.append(ca.vertcat(x_pred, x_k[3]) - x_k1)
            if k >= 1:
                g.append(ca.sumsqr(x_k[:2]) - x_k[3])
        x_end = w[lay.x[n]]
        # (32) and (33) at the last node share a row: both bound ||xi_e(t+T)||^2 - sigma, and eps < rho.
        g.append(ca.sumsqr(x_end[:2]) - x_end[3])
        sigma = x_end[3]
        cost += weights.terminal * ca.sumsqr(x_end[:2]) + cfg.slack_weight * sigma + sigma**2
        g_all = ca.vertcat(*g)
        nlp = {"x": w, "p": ca.vertcat(x0, ur), "f": cost, "g": g_all}

        ng = lay.ng
        lbg, ubg = np.zeros(ng), np.zeros(ng)
        node = np.arange(1, n + 1)
        # (32) at t + k dt: ||xi_e|| <= rho T / (k dt) = rho N / k; (33) at the last node (eps < rho: it binds).
        state_bound = (self.rho * n / node) ** 2
        state_bound[-1] = min(state_bound[-1], self.epsilon**2)
        lbg[lay.row] = -np.inf
        ubg[lay.row] = np.inf if cfg.terminal_constraint == "none" else state_bound
        lbx, ubx = np.full(lay.nw, -np.inf), np.full(lay.nw, np.inf)
        lbx[lay.u], ubx[lay.u] = -1.0, 1.0
        # sigma >= 0 at every node for the SQP (its QP must not wander through negative slacks while the gaps are
        # open); IPOPT bounds it once, at the last node (the gaps hold it constant, and an interior point would
        # otherwise pay N + 1 barrier terms, and relax N + 1 bounds, for one variable).
        bounded = lay.sigma[-1:] if cfg.solver == "ipopt" else lay.sigma
        lbx[bounded] = 0.0
        ubx[bounded] = np.inf if cfg.terminal_constraint == "soft" else 0.0
        # X_0's error (entries 0..2) is the measurement: its bounds are set per call.
        self._lbx, self._ubx, self._lbg, self._ubg = lbx, ubx, lbg, ubg
        self._nw, self._ng = lay.nw, ng

        warm_iter = cfg.max_iter if cfg.max_iter is not None else (100 if cfg.solver == "ipopt" else 1)
        cold_iter = cfg.cold_max_iter if cfg.cold_max_iter is not None else 50
        if cfg.solver == "ipopt":
            self._accepted = _IPOPT_ACCEPTED
        else:
            self._accepted = _SQP_ACCEPTED
        self._solver = self._make_solver(nlp, warm_iter, "adrc_mpc")
        cold_solver = self._make_solver(nlp, cold_iter, "adrc_mpc_cold")

        # Cold-start guess: roll law (28) forward (scaled radially into the square; only an initial guess).
        x_cur = x0
        guess = [x_cur, ca.DM(0.0)]
        for k in range(n):
            ur_k = ur[2 * k:2 * k + 2]
            v_l, w_l = terminal_control(x_cur[0], x_cur[1], x_cur[2], ur_k[0], ur_k[1], d, cfg.k1, cfg.k2, ca)
            s_l = ca.vertcat(*velocity_to_diamond(v_l, w_l, robot))
            s_l = s_l / ca.fmax(1.0, ca.mmax(ca.fabs(s_l)))
            x_cur, _ = stage(x_cur, s_l, ur_k, ur[2 * k + 2:2 * k + 4])
            guess += [s_l, x_cur, ca.DM(0.0)]
        cold_guess = ca.Function("cold_guess", [x0, ur], [ca.vertcat(*guess)]).expand()
        n_par = ca.vertcat(x0, ur).numel()
        self._step_warm = self._wrap_solver(self._solver, None, n_par)
        self._step_cold = self._wrap_solver(cold_solver, cold_guess, n_par)
        # The batched path: one Function that runs the warm (0) or the cold (1) step, mapped over the batch.
        self._step_any = ca.Function.conditional("mpc_step_any", [self._step_warm], self._step_cold)
        self._mapped: dict[int, ca.Function] = {}

    def _make_solver(self, nlp: dict, max_iter: int, name: str) -> ca.Function:
        cfg = self.config
        if cfg.solver == "ipopt":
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
        their warm starts one control step ``h`` later: node and stage values interpolated at ``+h``, held at the
        end."""
        lay, n, f = self._layout, self._n, self.control_dt / self.config.horizon_dt
        node_shift = _interpolation_matrix(np.arange(n + 1, dtype=float), np.arange(n + 1) + f)
        stage_shift = self._shift

        def scatter(matrix: np.ndarray, size: int, blocks: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
            for index, shift in blocks:  # index: (count, width) entries of the vector, one row per node/stage
                for c in range(index.shape[1]):
                    matrix[np.ix_(index[:, c], index[:, c])] = shift
            return matrix

        mw = scatter(np.zeros((lay.nw, lay.nw)), lay.nw,
                     [(np.array(lay.x), node_shift), (np.array(lay.u), stage_shift)])
        mg = scatter(np.zeros((lay.ng, lay.ng)), lay.ng,
                     [(np.array(lay.gap), stage_shift), (lay.row[:, None], node_shift[1:, 1:])])
        return ca.sparsify(ca.DM(mw)), ca.sparsify(ca.DM(mg))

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

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """SB3-style ``predict``: solve the MPC for each observation and return the first planned command (35).

        :param observation: one observation ``(dim,)`` or a batch ``(n_envs, dim)`` of the env's layout.
        :param state: passed through (SB3's recurrent state; the warm starts live in the policy, one per row).
        :param episode_start: bool per env; ``True`` resets that env's warm start (a new episode began).
        :param deterministic: accepted for SB3 compatibility; the MPC is deterministic.
        :return: ``(action, state)``, the action float32 ``(2,)`` or ``(n_envs, 2)`` in the normalized space.
        :raises ValueError: wrong observation shape, or ``episode_start`` of the wrong length.
        """
        obs, single = check_observation(observation, self.layout)
        n_envs = obs.shape[0]
        if n_envs != len(self._warm):
            self.reset(n_envs)
        if episode_start is not None:
            starts = np.asarray(episode_start, dtype=bool).reshape(-1)
            if starts.size != n_envs:
                raise ValueError(f"episode_start must have one entry per observation ({n_envs}), got {starts.size}")
            for i in np.flatnonzero(starts):
                self._warm[i] = _WarmStart(self._nw, self._ng)
            self._stack_cold[starts] = True
        if self.config.batch == "map":
            actions = self._solve_mapped(obs).astype(np.float32)
        else:
            actions = np.empty((n_envs, 2), dtype=np.float32)
            for i in range(n_envs):
                actions[i] = self._solve_one(obs[i], i)
        # float32 of a value in [-1, 1] stays in [-1, 1]; the clip is a guard against bound relaxation.
        np.clip(actions, -1.0, 1.0, out=actions)
        return (actions[0] if single else actions), state

    def _parameters(self, obs: np.ndarray) -> np.ndarray:
        """The NLP's parameters ``(x_e, y_e, theta_e, u_r at the N + 1 nodes)``, one row per observation."""
        h0 = self.layout.heading_error.start
        theta_e = np.arctan2(obs[:, h0], obs[:, h0 + 1])
        ur = obs[:, self._ur_slice]
        if self._interp is not None:
            ur = np.matmul(self._interp, ur.reshape(len(obs), -1, 2)).reshape(len(obs), -1)
        return np.column_stack((obs[:, self.layout.tracking_error], theta_e, ur))

    def _mapped_step(self, n_envs: int) -> ca.Function:
        """The per-step Function mapped over ``n_envs`` problems on ``batch_threads`` threads (built once per size)."""
        step = self._mapped.get(n_envs)
        if step is None:
            step = self._step_any.map(n_envs, "thread", self.config.batch_threads)
            self._mapped[n_envs] = step
        return step

    def _solve_mapped(self, obs: np.ndarray) -> np.ndarray:
        """All envs in one CasADi call (no Python loop of solver calls). CasADi reports no solver status from inside
        a map, so a plan is accepted on its outputs alone: finite, primal infeasibility below ``max_infeasibility``,
        and the batch within ``time_budget``; ``SolveStats.iterations`` is -1 and ``status`` is ``"mapped"``."""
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
            actions[rejected] = terminal_action(p[rejected, 0], p[rejected, 1], p[rejected, 2], p[rejected, 3],
                                                p[rejected, 4], self.robot, self.config.k1, self.config.k2)
        return actions

    def _solve_one(self, obs: np.ndarray, i: int) -> np.ndarray:
        p = self._parameters(obs[None, :])[0]
        theta_e = p[2]
        ur = p[3:]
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
        x_e, y_e = obs[self.layout.tracking_error]
        return terminal_action(x_e, y_e, theta_e, ur[0], ur[1], self.robot, self.config.k1, self.config.k2)

    # --- statistics ---------------------------------------------------------------------------------------

    @property
    def fallback_rate(self) -> float:
        """Fraction of solves that ended in the fallback."""
        return self.fallbacks / self.solves if self.solves else 0.0
