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

The policy is a shell: it checks observations, turns each into the problem's parameters (the measured error and
the reference preview on the grid) and hands them to a solver (:mod:`baselines.mpc_solver`, where the interface
and how to add a solver are described): ``"rti"`` (default), the acados-style real-time iteration of
:mod:`baselines.mpc_rti` (one Gauss-Newton QP step per control step, compiled linearization, HPIPM);
``"sqp-rti"`` (alias ``"sqp"``), CasADi ``sqpmethod`` capped at one iteration (for comparison), and ``"ipopt"``,
interior point to convergence (both :mod:`baselines.mpc_nlp`). The settings are :class:`MPCConfig`
(:mod:`baselines.mpc_config`).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import fields
from typing import Any

import numpy as np

from baselines.mpc_config import (
    BATCH_MODES,
    CODEGEN_MODES,
    QP_INTERFACES,
    QP_SOLVERS,
    SOLVERS,
    TERMINAL_CONSTRAINTS,
    MPCConfig,
    terminal_radius,
)
from baselines.mpc_problem import interpolation_matrix
from baselines.mpc_solver import FloatArray, MPCSolver, SolverSpec, SolveStats, make_solver
from baselines.terminal_controller import check_episode_start, check_normalized_actions, check_observation
from wmr_gym.model import CostWeights, RobotParams
from wmr_gym.observation import ObservationLayout
from wmr_gym.validation import check_instance, check_positive

__all__ = [
    "ADRCMPCPolicy",
    "BATCH_MODES",
    "CODEGEN_MODES",
    "MPCConfig",
    "QP_INTERFACES",
    "QP_SOLVERS",
    "SOLVERS",
    "SolveStats",
    "TERMINAL_CONSTRAINTS",
    "terminal_radius",
]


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

    The problem is built once at construction by the solver ``config.solver`` names (its linearization compiled,
    or loaded from the cache); each :meth:`predict` only fills parameters and makes one solver call per env (or one
    for the batch).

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
                "horizon"
            )
        self.robot = robot
        self.layout = layout
        self.control_dt = float(control_dt)
        self.weights = weights
        self.config = config
        self.solver = config.resolved_solver
        self.rho = robot.rho
        k = min(config.k1, config.k2)
        self.epsilon = (
            config.epsilon
            if config.epsilon is not None
            else terminal_radius(self.rho, config.horizon, self.control_dt, k)
        )
        if config.terminal_constraint != "none" and not self.epsilon < self.rho:
            raise ValueError(
                f"MPCConfig.epsilon={self.epsilon} must be below rho={self.rho:.6g} ((33) needs eps < rho)"
            )
        self.qpsol = config.resolved_qpsol

        # The observation gives u_r at 0, dp, ..., P dp; the grid needs it at 0, dt, ..., N dt.
        n, dt = config.horizon_steps, config.horizon_dt
        preview_times = np.arange(layout.preview_steps + 1) * layout.preview_dt
        if n == layout.preview_steps and abs(dt - layout.preview_dt) <= 1e-12 * dt:
            self._interp: FloatArray | None = None
        else:
            self._interp = interpolation_matrix(preview_times, np.arange(n + 1) * dt)
        self._ur_slice = slice(layout.reference_velocity.start, layout.preview.stop)
        self._spec = SolverSpec(robot, weights, self.control_dt, config, self.epsilon)
        #: The solver of every step (:class:`~baselines.mpc_solver.MPCSolver`), the one ``config.solver`` names.
        self.backend: MPCSolver = make_solver(self._spec)
        self.last_stats: list[SolveStats] = []
        self.solves = 0
        self.fallbacks = 0
        self.slack_active = 0
        self.reset(0)

    @property
    def compiled(self) -> bool:
        """Whether the solver runs compiled C (the real-time iteration's linearization; False: the CasADi VM, or
        another solver)."""
        return bool(getattr(self.backend, "compiled", False))

    @property
    def direct_qp(self) -> bool:
        """Whether the real-time iteration calls HPIPM directly (:mod:`baselines.hpipm_qp`; False: CasADi's
        ``conic``, or another solver)."""
        return bool(getattr(self.backend, "direct_qp", False))

    # --- pickling: the settings and the warm starts, never the solver ------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        return {
            "args": (self.robot, self.layout, self.control_dt, self.weights, self.config),
            "n_envs": len(self.last_stats),
            "warm": self.backend.warm_state(),
            "counters": (self.solves, self.fallbacks, self.slack_active),
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        ADRCMPCPolicy.__init__(self, *state["args"])
        self.reset(state["n_envs"])
        self.backend.load_warm_state(state["warm"])
        self.solves, self.fallbacks, self.slack_active = state["counters"]

    # --- construction -------------------------------------------------------------------------------------

    @classmethod
    def from_env(cls, env: Any, config: MPCConfig | None = None, **config_overrides: Any) -> ADRCMPCPolicy:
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
                UserWarning,
                stacklevel=2,
            )
        return cls(base.robot, base.observation_layout, base.control_dt, base.weights, config)

    # --- the policy ---------------------------------------------------------------------------------------

    def reset(self, n_envs: int | None = None) -> None:
        """Forget every warm start (and set the number of envs, if given). The counters are kept."""
        count = len(self.last_stats) if n_envs is None else n_envs
        self.backend.reset(count)
        self.last_stats = [SolveStats() for _ in range(count)]

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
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
        if n_envs != len(self.last_stats):
            self.reset(n_envs)
        if starts is not None and starts.any():
            self.backend.restart(starts)
        if self.config.mapped(n_envs):
            actions = self._solve_batch(obs).astype(np.float32)
        elif single:
            # One env, the common case: the least numpy per step. The clip is a guard against bound relaxation.
            s1, s2 = self._solve(obs[0], 0).tolist()
            return np.array((min(1.0, max(-1.0, s1)), min(1.0, max(-1.0, s2))), dtype=np.float32), state
        else:
            actions = np.empty((n_envs, 2), dtype=np.float32)
            for i in range(n_envs):
                actions[i] = self._solve(obs[i], i)
        # float32 of a value in [-1, 1] stays in [-1, 1]; the clip is a guard against bound relaxation.
        np.clip(actions, -1.0, 1.0, out=actions)
        return (actions[0] if single else actions), state

    def _solve(self, obs: FloatArray, i: int) -> FloatArray:
        command, st = self.backend.solve(i, self._parameters_one(obs))
        self._count(i, st)
        return command

    def _solve_batch(self, obs: FloatArray) -> FloatArray:
        commands, stats = self.backend.solve_batch(self._parameters(obs))
        for i, st in enumerate(stats):
            self._count(i, st)
        return commands

    def _count(self, i: int, st: SolveStats) -> None:
        self.last_stats[i] = st
        self.solves += 1
        if not st.success:
            self.fallbacks += 1
        elif st.slack > 1e-9:
            self.slack_active += 1

    def _observations(self, observation: Any) -> tuple[FloatArray, bool]:
        """The observations as a float64 ``(n, dim)`` array and whether one was given, checked: a finite real array
        of this layout's size takes a fast path, anything else :func:`baselines.terminal_controller.check_observation`
        and its messages.

        :raises ValueError: naming ``observation``.
        """
        if (
            isinstance(observation, np.ndarray)
            and observation.dtype.kind == "f"
            and observation.shape[-1:] == (self.layout.size,)
            and observation.ndim <= 2
        ):
            obs = observation.astype(np.float64, copy=False)
            if obs.ndim == 1:
                obs = obs[None, :]
            if np.isfinite(obs).all():
                return obs, observation.ndim == 1
        _check_real_observation(observation)
        return check_observation(observation, self.layout)

    def _parameters(self, obs: FloatArray) -> FloatArray:
        """The problem's parameters ``(x_e, y_e, theta_e, u_r at the N + 1 nodes)``, one row per observation."""
        h0 = self.layout.heading_error.start
        theta_e = np.arctan2(obs[:, h0], obs[:, h0 + 1])
        ur = obs[:, self._ur_slice]
        if self._interp is not None:
            ur = np.matmul(self._interp, ur.reshape(len(obs), -1, 2)).reshape(len(obs), -1)
        return np.column_stack((obs[:, self.layout.tracking_error], theta_e, ur))

    def _parameters_one(self, obs: FloatArray) -> FloatArray:
        """:meth:`_parameters` of one observation, in fewer numpy calls (it runs every control step)."""
        h0 = self.layout.heading_error.start
        ur = obs[self._ur_slice]
        if self._interp is not None:
            ur = (self._interp @ ur.reshape(-1, 2)).ravel()
        e0 = self.layout.tracking_error.start
        # np.arctan2, not math.atan2: the batch path's vectorized arctan2 and math.atan2 differ in the last bit in ~7 %
        # of cases, and per-env and batched plans must be equal.
        return np.concatenate((obs[e0 : e0 + 2], (np.arctan2(obs[h0], obs[h0 + 1]),), ur))

    # --- statistics ---------------------------------------------------------------------------------------

    @property
    def fallback_rate(self) -> float:
        """Fraction of solves that ended in the fallback."""
        return self.fallbacks / self.solves if self.solves else 0.0
