"""Settings of the MPC (26)-(33): :class:`MPCConfig`, and the default terminal radius of (33).

Nothing here builds a problem: the settings are checked on construction and read by the policy
(:class:`baselines.mpc.ADRCMPCPolicy`) and by the solver it names (:mod:`baselines.mpc_solver`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from baselines.mpc_solver import SOLVER_FACTORIES
from wmr_gym.validation import check_choice, check_positive, check_whole

#: ``MPCConfig.solver`` choices: the names of :data:`baselines.mpc_solver.SOLVER_FACTORIES`.
SOLVERS = tuple(SOLVER_FACTORIES)
QP_SOLVERS = ("auto", "hpipm", "qrqp")
BATCH_MODES = ("auto", "loop", "map")
TERMINAL_CONSTRAINTS = ("soft", "hard", "none")
CODEGEN_MODES = ("auto", "c", "vm")
QP_INTERFACES = ("auto", "direct", "conic")

#: The NLP solvers, whose mapped call reports no solver status (see ``MPCConfig.batch``).
NLP_SOLVERS = ("sqp-rti", "ipopt")


@dataclass(frozen=True)
class MPCConfig:
    """Settings of :class:`~baselines.mpc.ADRCMPCPolicy`.

    :param horizon_steps: number of stages ``N`` of the prediction grid; ``T = N dt``.
    :param horizon_dt: stage length ``dt`` [s]. Default 30 x 0.1 s (T = 3 s, the env's default preview exactly);
        the paper-faithful grid is 300 x 0.01 s (``dt = h``), see :meth:`paper`.
    :param solver: ``"rti"`` (default: the real-time iteration of :mod:`baselines.mpc_rti`, Gauss-Newton QP steps
        from compiled linearizations), ``"sqp-rti"`` or its alias ``"sqp"`` (CasADi ``sqpmethod`` + ``qpsol``,
        exact Hessian, kept to compare against) or ``"ipopt"`` (interior point, full
        primal-dual warm start): a name of :data:`baselines.mpc_solver.SOLVER_FACTORIES`.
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
    :param batch: how :meth:`baselines.mpc.ADRCMPCPolicy.predict` solves a batch: ``"loop"`` (one solver call per
        env), ``"map"`` (one call of the step Function mapped over the batch on ``batch_threads`` threads) or ``"auto"``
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
            raise ValueError(
                f"MPCConfig.qp_interface='direct' calls HPIPM; it needs qpsol 'hpipm' or 'auto', got "
                f"qpsol={self.qpsol!r} (use qp_interface 'auto' or 'conic')"
            )
        if self.qp_interface == "direct" and self.codegen == "vm":
            raise ValueError(
                "MPCConfig.qp_interface='direct' is compiled code; codegen='vm' never compiles (use "
                "codegen 'auto' or 'c', or qp_interface 'auto' or 'conic')"
            )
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

    def mapped(self, n_envs: int) -> bool:
        """Whether a batch of ``n_envs`` observations goes to the solver's mapped call (``solve_batch``) rather than
        one call per env (``solve``): in batch mode ``"map"``, every batch of the NLP solvers (so each of their
        calls reports the same mapped statistics) and a batch of two or more for the others (one env's own call
        is the faster and reports the same)."""
        return self.resolved_batch == "map" and (n_envs > 1 or self.resolved_solver in NLP_SOLVERS)

    @property
    def horizon(self) -> float:
        """Prediction horizon ``T = N dt`` [s]."""
        return self.horizon_steps * self.horizon_dt

    @classmethod
    def paper(cls, **overrides: Any) -> MPCConfig:
        """The paper-faithful grid: 300 stages of ``h = 0.01`` s (T = 3 s)."""
        return cls(**{"horizon_steps": 300, "horizon_dt": 0.01, **overrides})

    @classmethod
    def converged(cls, **overrides: Any) -> MPCConfig:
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
