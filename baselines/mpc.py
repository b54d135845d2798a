"""The paper's outer loop: the nonlinear MPC (26)-(33) of section 4, as an SB3-style policy.

The optimal control problem, transcribed once by multiple shooting on a grid of ``N`` stages of ``dt``
(``T = N dt``) and solved every control step ``h`` from the observation alone:

- decision variables: the normalized command ``s_k = (v/a + w/b, v/a - w/b)`` per stage (piecewise constant),
  so the diamond (25) is the box ``-1 <= s <= 1``, i.e. exactly the two two-sided rows
  ``-1 <= v/a +- w/b <= 1``; the error states ``(x_e, y_e, theta_e)`` at the stage ends; one slack ``sigma``;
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
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from baselines.terminal_controller import check_observation, terminal_action
from wmr_gym.model import (
    CostWeights,
    RobotParams,
    diamond_to_velocity,
    error_dynamics,
    kinematic_error_control,
    stage_cost,
)
from wmr_gym.observation import ObservationLayout

SOLVERS = ("sqp", "ipopt")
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
    :param solver: ``"sqp"`` (CasADi ``sqpmethod`` + ``qrqp``, exact Hessian, iteration cap ``max_iter``: the fast
        default) or ``"ipopt"`` (interior point, full primal-dual warm start: the robust setting).
    :param max_iter: iteration cap of the solver (SQP: a small cap makes it RTI-like; the capped iterate is used
        when its primal infeasibility is below ``max_infeasibility``).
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
    """

    horizon_steps: int = 30
    horizon_dt: float = 0.1
    solver: str = "sqp"
    max_iter: int | None = None
    tol: float = 1e-6
    max_infeasibility: float = 1e-3
    time_budget: float | None = None
    terminal_constraint: str = "soft"
    slack_weight: float = 1e3
    epsilon: float | None = None
    k1: float = 1.5
    k2: float = 1.5

    def __post_init__(self) -> None:
        if isinstance(self.horizon_steps, bool) or not isinstance(self.horizon_steps, (int, np.integer)) \
                or self.horizon_steps < 1:
            raise ValueError(f"MPCConfig.horizon_steps must be a whole number >= 1, got {self.horizon_steps!r}")
        if not (isinstance(self.horizon_dt, (int, float)) and math.isfinite(self.horizon_dt) and self.horizon_dt > 0):
            raise ValueError(f"MPCConfig.horizon_dt must be a finite positive number [s], got {self.horizon_dt!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"MPCConfig.solver={self.solver!r} is not known; valid choices: {list(SOLVERS)}")
        if self.terminal_constraint not in TERMINAL_CONSTRAINTS:
            raise ValueError(f"MPCConfig.terminal_constraint={self.terminal_constraint!r} is not known; valid "
                             f"choices: {list(TERMINAL_CONSTRAINTS)}")
        if self.max_iter is not None and (isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int)
                                          or self.max_iter < 1):
            raise ValueError(f"MPCConfig.max_iter must be None or a whole number >= 1, got {self.max_iter!r}")
        for name in ("tol", "max_infeasibility", "slack_weight", "k1", "k2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"MPCConfig.{name} must be a finite positive number, got {value!r}")
        for name in ("time_budget", "epsilon"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"MPCConfig.{name} must be None or a finite positive number, got {value!r}")

    @property
    def horizon(self) -> float:
        """Prediction horizon ``T = N dt`` [s]."""
        return self.horizon_steps * self.horizon_dt

    @classmethod
    def paper(cls, **overrides: Any) -> "MPCConfig":
        """The paper-faithful grid: 300 stages of ``h = 0.01`` s (T = 3 s)."""
        return cls(**{"horizon_steps": 300, "horizon_dt": 0.01, **overrides})


@dataclass
class SolveStats:
    """Statistics of one env's last call.

    :param wall_time: wall time of the solver call [s] (0 when no solve was attempted).
    :param iterations: solver iterations.
    :param status: solver return status, or why the fallback was used.
    :param success: the plan was accepted (``fallback`` is its negation).
    :param fallback: the returned command is law (28) projected onto the diamond.
    :param cost: optimal cost ``J`` of (26) (with the slack's penalty); ``nan`` on fallback.
    :param slack: the slack ``sigma`` of (32)-(33) [m^2]; > 0 means the constraints could not be met.
    :param infeasibility: primal infeasibility of the returned iterate.
    :param times: ``(N + 1,)`` prediction times relative to now [s].
    :param states: ``(N + 1, 3)`` predicted ``(x_e, y_e, theta_e)``.
    :param commands: ``(N, 2)`` planned ``(v_c, w_c)`` per stage [m/s, rad/s].
    """

    wall_time: float = 0.0
    iterations: int = 0
    status: str = "not solved"
    success: bool = False
    fallback: bool = False
    cost: float = math.nan
    slack: float = 0.0
    infeasibility: float = math.nan
    times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    states: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    commands: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))


class _WarmStart:
    """One env's solver memory: the last accepted primal-dual solution (``None`` means cold start)."""

    __slots__ = ("w", "lam_x", "lam_g")

    def __init__(self) -> None:
        self.w: np.ndarray | None = None
        self.lam_x: np.ndarray | None = None
        self.lam_g: np.ndarray | None = None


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
        self._build_nlp()
        self._shift = _interpolation_matrix(np.arange(n, dtype=float), np.arange(n) + self.control_dt / dt)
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
        base = getattr(env, "unwrapped", env)
        for name in ("robot", "observation_layout", "control_dt", "weights", "inner_loop"):
            if not hasattr(base, name):
                raise ValueError(f"env must be a WMRTrack-v0 env (it has no attribute {name!r}), got {env!r}")
        if config_overrides:
            fields = {**(config or MPCConfig()).__dict__, **config_overrides}
            config = MPCConfig(**fields)
        if base.inner_loop != "adrc":
            warnings.warn(
                f"the env's inner loop is {base.inner_loop!r}, not 'adrc': ADRCMPCPolicy then runs the MPC outer loop "
                "without the paper's ADRC servo, which is not the paper's dual closed-loop controller",
                UserWarning, stacklevel=2)
        return cls(base.robot, base.observation_layout, base.control_dt, base.weights, config)

    def _build_nlp(self) -> None:
        cfg, robot, weights = self.config, self.robot, self.weights
        n, dt, d = cfg.horizon_steps, cfg.horizon_dt, robot.d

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
        # Per stage k the variables are [s_k (2), x_{k+1} (3)]: a block layout that makes the shift a matrix.
        w = ca.SX.sym("w", 5 * n + 1)
        sigma = w[5 * n]
        cost = 0
        g = []
        x_prev = x0
        for k in range(n):
            s_k, x_k1 = w[5 * k:5 * k + 2], w[5 * k + 2:5 * k + 5]
            x_pred, q_k = stage(x_prev, s_k, ur[2 * k:2 * k + 2], ur[2 * k + 2:2 * k + 4])
            cost += q_k
            g += [x_pred - x_k1, ca.sumsqr(x_k1[:2]) - sigma]
            x_prev = x_k1
        cost += weights.terminal * ca.sumsqr(x_prev[:2]) + cfg.slack_weight * sigma + sigma**2
        g.append(ca.sumsqr(x_prev[:2]) - sigma)
        g_all = ca.vertcat(*g)
        nlp = {"x": w, "p": ca.vertcat(x0, ur), "f": cost, "g": g_all}

        ng = 4 * n + 1
        lbg, ubg = np.zeros(ng), np.zeros(ng)
        node = np.arange(1, n + 1)
        # (32) at t + k dt: ||xi_e|| <= rho T / (k dt) = rho N / k; (33) last.
        state_bound = (self.rho * n / node) ** 2
        lbg[3::4], ubg[3::4] = -np.inf, state_bound
        lbg[-1], ubg[-1] = -np.inf, self.epsilon**2
        if cfg.terminal_constraint == "none":
            ubg[3::4], ubg[-1] = np.inf, np.inf
        lbx, ubx = np.full(5 * n + 1, -np.inf), np.full(5 * n + 1, np.inf)
        for j in (0, 1):
            lbx[j:5 * n:5], ubx[j:5 * n:5] = -1.0, 1.0
        lbx[-1] = 0.0
        ubx[-1] = np.inf if cfg.terminal_constraint == "soft" else 0.0
        self._lbx, self._ubx, self._lbg, self._ubg = lbx, ubx, lbg, ubg
        self._nw, self._ng = 5 * n + 1, ng

        if cfg.solver == "ipopt":
            ipopt = {
                "print_level": 0, "sb": "yes", "tol": cfg.tol, "acceptable_tol": 1e-4,
                "max_iter": cfg.max_iter if cfg.max_iter is not None else 100,
                # The full warm start: without these IPOPT pushes the shifted solution away from the bounds and
                # restarts mu at 0.1, which costs it most of the warm start's gain.
                "warm_start_init_point": "yes", "mu_init": 1e-3,
                "warm_start_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6,
                "warm_start_slack_bound_push": 1e-6, "warm_start_bound_frac": 1e-6,
                "warm_start_slack_bound_frac": 1e-6,
            }
            if cfg.time_budget is not None:
                ipopt["max_wall_time"] = cfg.time_budget
            opts = {"expand": True, "print_time": False, "ipopt": ipopt}
            self._accepted = _IPOPT_ACCEPTED
        else:
            opts = {
                "expand": True, "print_time": False, "print_header": False, "print_iteration": False,
                "print_status": False, "qpsol": "qrqp",
                "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                                  "error_on_fail": False},
                "hessian_approximation": "exact",
                # The exact Hessian of the Lagrangian is indefinite away from the optimum (the rotation terms of (4)).
                "convexify_strategy": "regularize",
                "max_iter": cfg.max_iter if cfg.max_iter is not None else 10,
                "tol_pr": cfg.tol, "tol_du": cfg.tol, "error_on_fail": False,
            }
            self._accepted = _SQP_ACCEPTED
        self._solver = ca.nlpsol("adrc_mpc", cfg.solver if cfg.solver == "ipopt" else "sqpmethod", nlp, opts)

        # Cold-start guess: roll law (28) forward (scaled radially into the square; only an initial guess).
        x_cur = x0
        guess = []
        for k in range(n):
            ur_k = ur[2 * k:2 * k + 2]
            v_l = cfg.k1 * x_cur[0] + ur_k[0] * ca.cos(x_cur[2]) - d * ur_k[1] * ca.sin(x_cur[2])
            w_l = (cfg.k2 * x_cur[1] + ur_k[0] * ca.sin(x_cur[2]) + d * ur_k[1] * ca.cos(x_cur[2])) / d
            s_l = ca.vertcat(v_l / robot.a + w_l / robot.b, v_l / robot.a - w_l / robot.b)
            s_l = s_l / ca.fmax(1.0, ca.mmax(ca.fabs(s_l)))
            x_cur, _ = stage(x_cur, s_l, ur_k, ur[2 * k + 2:2 * k + 4])
            guess += [s_l, x_cur]
        guess.append(ca.DM(0.0))
        self._cold_guess = ca.Function("cold_guess", [x0, ur], [ca.vertcat(*guess)]).expand()

    # --- the policy ---------------------------------------------------------------------------------------

    def reset(self, n_envs: int | None = None) -> None:
        """Forget every warm start (and set the number of envs, if given). The counters are kept."""
        count = len(self._warm) if n_envs is None else n_envs
        self._warm = [_WarmStart() for _ in range(count)]
        self.last_stats = [SolveStats() for _ in range(count)]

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
                self._warm[i] = _WarmStart()
        actions = np.empty((n_envs, 2), dtype=np.float32)
        for i in range(n_envs):
            actions[i] = self._solve_one(obs[i], i)
        # float32 of a value in [-1, 1] stays in [-1, 1]; the clip is a guard against bound relaxation.
        np.clip(actions, -1.0, 1.0, out=actions)
        return (actions[0] if single else actions), state

    def _solve_one(self, obs: np.ndarray, i: int) -> np.ndarray:
        lay = self.layout
        x_e, y_e = obs[0], obs[1]
        h0 = lay.heading_error.start
        theta_e = math.atan2(obs[h0], obs[h0 + 1])
        ur = obs[self._ur_slice]
        if self._interp is not None:
            ur = (self._interp @ ur.reshape(-1, 2)).ravel()
        p = np.concatenate(((x_e, y_e, theta_e), ur))
        warm = self._warm[i]
        if warm.w is None:
            w0 = np.asarray(self._cold_guess(p[:3], p[3:])).ravel()
            lam_x0, lam_g0 = np.zeros(self._nw), np.zeros(self._ng)
        else:
            w0, lam_x0, lam_g0 = self._shifted(warm, theta_e)

        t0 = time.perf_counter()
        sol = self._solver(x0=w0, p=p, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg,
                           lam_x0=lam_x0, lam_g0=lam_g0)
        wall = time.perf_counter() - t0
        stats = self._solver.stats()
        self.solves += 1

        w = np.asarray(sol["x"]).ravel()
        status = str(stats.get("return_status", "unknown"))
        iterations = int(stats.get("iter_count", 0))
        infeasibility = math.inf
        if np.all(np.isfinite(w)):
            g = np.asarray(sol["g"]).ravel()
            infeasibility = float(max(np.max(self._lbg - g), np.max(g - self._ubg),
                                      np.max(self._lbx - w), np.max(w - self._ubx), 0.0))
        reason = None
        if status not in self._accepted:
            reason = status
        elif not infeasibility <= self.config.max_infeasibility:
            reason = f"infeasible iterate ({infeasibility:.2e} > max_infeasibility) after {status}"
        elif self.config.time_budget is not None and wall > self.config.time_budget:
            reason = f"time budget overrun ({wall * 1e3:.2f} ms > {self.config.time_budget * 1e3:.2f} ms)"

        blocks = w[:5 * self._n].reshape(self._n, 5)
        states = np.vstack((p[:3], blocks[:, 2:]))
        v_c, w_c = diamond_to_velocity(blocks[:, 0], blocks[:, 1], self.robot)
        st = SolveStats(wall_time=wall, iterations=iterations, status=status, success=reason is None,
                        fallback=reason is not None, cost=float(sol["f"]), slack=float(w[-1]),
                        infeasibility=infeasibility, times=self._times, states=states,
                        commands=np.column_stack((v_c, w_c)))
        self.last_stats[i] = st
        if reason is None:
            warm.w, warm.lam_x, warm.lam_g = w, np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
            if st.slack > 1e-9:
                self.slack_active += 1
            return blocks[0, :2]
        # A failed solve leaves nothing trustworthy to warm-start from: the next call starts cold.
        self.fallbacks += 1
        self._warm[i] = _WarmStart()
        st.status, st.cost = f"fallback: {reason}", math.nan
        return terminal_action(x_e, y_e, theta_e, ur[0], ur[1], self.robot, self.config.k1, self.config.k2)

    def _shifted(self, warm: _WarmStart, theta_e: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The previous solution moved forward by ``h`` along the grid (linear interpolation between stages)."""
        n, shift = self._n, self._shift
        w = warm.w.copy()
        w[:5 * n] = (shift @ warm.w[:5 * n].reshape(n, 5)).ravel()
        # theta_e is wrapped in the observation but continuous in the plan: keep the plan on the measured branch.
        turn = round((w[4] - theta_e) / (2.0 * math.pi)) * 2.0 * math.pi
        if turn:
            w[4:5 * n:5] -= turn
        lam_x = warm.lam_x.copy()
        lam_x[:5 * n] = (shift @ warm.lam_x[:5 * n].reshape(n, 5)).ravel()
        lam_g = warm.lam_g.copy()
        lam_g[:4 * n] = (shift @ warm.lam_g[:4 * n].reshape(n, 4)).ravel()
        return w, lam_x, lam_g

    # --- statistics ---------------------------------------------------------------------------------------

    @property
    def fallback_rate(self) -> float:
        """Fraction of solves that ended in the fallback."""
        return self.fallbacks / self.solves if self.solves else 0.0
