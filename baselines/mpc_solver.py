"""The interface between the MPC policy and the ways of solving its problem: :class:`MPCSolver`.

:class:`baselines.mpc.ADRCMPCPolicy` is a shell around one solver. The policy checks each observation, turns it
into the problem's parameters, hands them to its solver and counts what comes back; everything that plans lives
behind this interface, one class per way of solving:

- :class:`baselines.mpc_rti.RTISolver` (``MPCConfig(solver="rti")``, the default): the real-time iteration, one
  Gauss-Newton QP step per control step from compiled linearizations;
- :class:`baselines.mpc_nlp.NLPSolver` (``"sqp-rti"`` or its alias ``"sqp"``, and ``"ipopt"``): CasADi's
  ``sqpmethod`` capped at one iteration, or IPOPT to convergence, on the NLP.

**What a solver does per control step and env.** Its input is the parameter vector

``p = (x_e, y_e, theta_e, v_r(0), w_r(0), v_r(dt), w_r(dt), ..., v_r(N dt), w_r(N dt))``

(float64, ``3 + 2 (N + 1)`` entries): the error state ``(2)-(3)`` to plan from and the reference velocities at the
``N + 1`` nodes of the solver's grid (``N = config.horizon_steps`` stages of ``dt = config.horizon_dt``). The
policy takes both from the observation (the preview interpolated onto the grid where the grids differ); a
privileged teacher may build ``p`` from the true state instead and call the solver directly. From ``p`` and its
own warm start for that env (the previous plan shifted by ``h = control_dt``, or a cold start after a reset, an
episode start or a rejected plan) the solver plans, decides whether to accept the plan, updates the warm start
and returns ``(command, stats)``:

- ``command``: the normalized command ``s = (s1, s2)`` to apply, float64 ``(2,)``: the plan's first command, or,
  where the plan is rejected, the fallback law (28) projected onto the diamond (:func:`fallback_command`), so a
  solver that plans from a propagated state falls back from it too;
- ``stats``: a :class:`SolveStats`: ``success`` (the plan was accepted) and ``fallback`` (its negation),
  ``status`` (``"fallback: <why>"`` when rejected, ``cost`` then ``nan``), ``slack``, ``infeasibility``,
  ``cold_start``, the wall time, and the plan itself (``states``, ``commands``, decoded when read).

:meth:`MPCSolver.solve_batch` does the same for every env of a batch, ``p`` of shape ``(n_envs, len(p))``, in one
mapped call; its warm starts are kept apart from :meth:`MPCSolver.solve`'s (the policy sends a batch of a given size
always the same way, :meth:`baselines.mpc_config.MPCConfig.mapped`). A solver that has no faster batched form
loops over :meth:`~MPCSolver.solve`.

**Who owns what.** The policy: observation checks, ``p``, episode starts (:meth:`~MPCSolver.restart`), the choice
of ``solve`` or ``solve_batch``, the counters (``solves``, ``fallbacks``, ``slack_active``), ``last_stats``, the
float32 action and pickling (the settings plus :meth:`~MPCSolver.warm_state`, never CasADi objects). The solver: its
CasADi Functions, the warm starts (one per env index, plus the batch's), acceptance, the fallback, the statistics.

**Adding a solver** (a delay-compensating MPC, a teacher planning with more than the observation):

1. Write a class with the methods of :class:`MPCSolver`, built from a :class:`SolverSpec`: ``MySolver(spec)``.
   It may build the shared transcription (:func:`baselines.mpc_problem.build_problem`) or wrap another solver:
   ``make_solver(dataclasses.replace(spec, config=dataclasses.replace(spec.config, solver="rti")))``. A
   delay-compensating solver, say, keeps per env the commands it returned that are still in flight, propagates
   ``x_e`` through them (:func:`wmr_gym.model.error_dynamics`), shifts the preview by the delay, and calls the
   wrapped solver's ``solve`` with that ``p``; ``reset`` and ``restart`` clear its history with the warm starts.
2. Register it: one entry ``"name": factory`` in :data:`SOLVER_FACTORIES`, a function that imports its module
   when called, as the two below do (the solver modules import this one). ``MPCConfig(solver="name")`` then
   validates, ``ADRCMPCPolicy`` and ``wmr-bench --solver name`` build it, and the policy is unchanged. Settings
   of its own are fields of :class:`~baselines.mpc_config.MPCConfig` (checked in its ``__post_init__``).
3. Test it against a hand-computed case and through the policy: ``ADRCMPCPolicy.from_env(env, solver="name")``
   with ``predict`` single and batched, ``episode_start`` and a pickle round trip. mypy checks that the factory's
   class satisfies the protocol.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Protocol

import numpy as np
import numpy.typing as npt

from baselines.mpc_problem import PlanLayout
from baselines.terminal_controller import terminal_action
from wmr_gym.model import CostWeights, RobotParams, diamond_to_velocity

if TYPE_CHECKING:
    from baselines.mpc_config import MPCConfig

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class SolverSpec:
    """What every solver is built from: the problem as the policy defines it.

    :ivar robot: the robot (``d`` of (4)-(5), the diamond (25), ``rho`` of (32)).
    :ivar weights: ``P``, ``R`` and the terminal weight of (26).
    :ivar control_dt: the outer loop's period ``h`` [s] (the warm start's shift).
    :ivar config: grid, solver and constraint settings.
    :ivar epsilon: the terminal radius ``eps`` of (33) [m], ``config.epsilon`` or its default resolved.
    """

    robot: RobotParams
    weights: CostWeights
    control_dt: float
    config: MPCConfig
    epsilon: float

    @property
    def times(self) -> FloatArray:
        """``(N + 1,)`` times of the grid's nodes relative to now [s]."""
        return np.asarray(np.arange(self.config.horizon_steps + 1) * self.config.horizon_dt, dtype=np.float64)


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

    __slots__ = (
        "wall_time",
        "iterations",
        "status",
        "success",
        "fallback",
        "cost",
        "slack",
        "infeasibility",
        "cold_start",
        "qp_primal",
        "qp_dual",
        "step",
        "_plan",
        "_x0",
        "_robot",
        "_times",
        "_layout",
    )

    def __init__(
        self,
        wall_time: float = 0.0,
        iterations: int = 0,
        status: str = "not solved",
        success: bool = False,
        fallback: bool = False,
        cost: float = math.nan,
        slack: float = 0.0,
        infeasibility: float = math.nan,
        cold_start: bool = False,
        plan: Any = None,
        x0: FloatArray | None = None,
        robot: RobotParams | None = None,
        times: FloatArray | None = None,
        layout: PlanLayout | None = None,
        qp_primal: float = math.nan,
        qp_dual: float = math.nan,
        step: float = math.nan,
    ) -> None:
        self.wall_time, self.iterations, self.status = wall_time, iterations, status
        self.success, self.fallback, self.cost, self.slack = success, fallback, cost, slack
        self.infeasibility, self.cold_start = infeasibility, cold_start
        self.qp_primal, self.qp_dual, self.step = qp_primal, qp_dual, step
        self._plan, self._x0, self._robot, self._times = plan, x0, robot, times
        self._layout = layout

    @property
    def times(self) -> FloatArray:
        """``(N + 1,)`` prediction times relative to now [s]."""
        return np.zeros(0) if self._times is None else self._times

    def _plan_array(self) -> FloatArray:
        return np.asarray(self._plan, dtype=float).ravel()

    @property
    def states(self) -> FloatArray:
        """``(N + 1, 3)`` predicted error states ``(x_e, y_e, theta_e)``, the measured one first."""
        if self._plan is None or self._layout is None or self._x0 is None:
            return np.zeros((0, 3))
        return np.vstack((self._x0, self._plan_array()[self._layout.x[1:, :3]]))

    @property
    def commands(self) -> FloatArray:
        """``(N, 2)`` planned commands ``(v_c, w_c)`` per stage [m/s, rad/s] (the solver's, even on fallback)."""
        if self._plan is None or self._layout is None or self._robot is None:
            return np.zeros((0, 2))
        s = self._plan_array()[self._layout.u]
        return np.column_stack(diamond_to_velocity(s[:, 0], s[:, 1], self._robot))

    def __repr__(self) -> str:
        return (
            f"SolveStats(wall_time={self.wall_time:.3g}, iterations={self.iterations}, status={self.status!r}, "
            f"fallback={self.fallback}, cost={self.cost:.6g}, slack={self.slack:.3g}, "
            f"infeasibility={self.infeasibility:.3g}, qp_primal={self.qp_primal:.3g}, "
            f"qp_dual={self.qp_dual:.3g}, step={self.step:.3g}, cold_start={self.cold_start})"
        )


class MPCSolver(Protocol):
    """One way of solving the MPC (26)-(33) every control step, with a warm start per env (see the module's
    docstring). Env indices run from 0 to the ``n_envs`` of the last :meth:`reset`."""

    def reset(self, n_envs: int) -> None:
        """Forget every warm start; the next calls serve ``n_envs`` envs."""

    def restart(self, envs: BoolArray) -> None:
        """Start the envs where ``envs`` (``(n_envs,)``) is True cold at their next solve: a new episode began."""

    def solve(self, i: int, p: FloatArray) -> tuple[FloatArray, SolveStats]:
        """Env ``i``'s step from its own warm start.

        :param p: the parameters ``(x_e, y_e, theta_e, u_r at the N + 1 nodes)``, float64 ``(3 + 2 (N + 1),)``.
        :return: the command to apply ``(2,)`` (the plan's first, or the fallback's) and the step's statistics.
        """
        ...

    def solve_batch(self, p: FloatArray) -> tuple[FloatArray, list[SolveStats]]:
        """Every env's step in one call, from the batch's own warm starts.

        :param p: one parameter row per env, ``(n_envs, 3 + 2 (N + 1))``.
        :return: the commands ``(n_envs, 2)`` and each env's statistics.
        """
        ...

    def warm_state(self) -> dict[str, Any]:
        """The warm starts as picklable numpy data: what a pickled policy carries instead of the solver."""
        ...

    def load_warm_state(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`warm_state`'s data (after :meth:`reset` to the same number of envs)."""


def fallback_command(p: FloatArray, spec: SolverSpec) -> FloatArray:
    """The fallback of every solver: law (28) with ``config.k1``, ``config.k2``, projected onto the diamond, as the
    normalized command, for one parameter vector ``p`` or rows of them (only the first five entries are read)."""
    return terminal_action(
        p[..., 0], p[..., 1], p[..., 2], p[..., 3], p[..., 4], spec.robot, spec.config.k1, spec.config.k2
    )


def _rti(spec: SolverSpec) -> MPCSolver:
    # Imported when built: the solver modules import this one.
    from baselines.mpc_rti import RTISolver

    return RTISolver(spec)


def _nlp(spec: SolverSpec) -> MPCSolver:
    from baselines.mpc_nlp import NLPSolver

    return NLPSolver(spec)


#: ``MPCConfig.solver`` name -> factory building that solver from a :class:`SolverSpec`, in the order the choices
#: are listed. ``"sqp"`` is an alias of ``"sqp-rti"`` (``MPCConfig.resolved_solver``).
SOLVER_FACTORIES: dict[str, Callable[[SolverSpec], MPCSolver]] = {
    "rti": _rti,
    "sqp-rti": _nlp,
    "sqp": _nlp,
    "ipopt": _nlp,
}


def make_solver(spec: SolverSpec) -> MPCSolver:
    """The solver ``spec.config.solver`` names, built for ``spec``."""
    return SOLVER_FACTORIES[spec.config.solver](spec)
