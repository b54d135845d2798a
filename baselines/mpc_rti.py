"""The real-time iteration (RTI) of the MPC (26)-(33), the acados scheme built from CasADi parts.

Each control step is one Gauss-Newton SQP step on the problem of :mod:`baselines.mpc_problem`, in two phases:

- **preparation**: shift the previous plan by ``h`` (the warm start) and linearize there: the QP's Hessian (the
  Gauss-Newton ``2 J_r^T J_r`` of the stage costs' residuals, plus the exact Hessian of the quadratic terminal and
  slack terms), the cost's gradient, the Jacobian of the multiple-shooting gaps and of the (32)-(33) rows. One SX
  Function, code-generated to C and compiled (:mod:`baselines.mpc_codegen`); it needs the reference preview
  ``u_r`` but not the measured state.
- **feedback**: embed the measured error as the bounds of ``dX_0``, solve the QP (HPIPM on the stage structure by
  default, called directly with a workspace kept between calls (:mod:`baselines.hpipm_qp`), or through CasADi
  ``conic``), step ``w + dw``, and evaluate the new plan's cost and infeasibility.

Both phases and the acceptance figures run in one CasADi Function call (an MX graph around the compiled parts),
so a control step costs one call from Python. The Gauss-Newton Hessian is positive semi-definite by
construction, so no convexification is needed (the exact Lagrangian Hessian is indefinite away from the optimum,
through the rotation terms of (4)). More iterations of the same step on a fixed linearization point converge to
the NLP's KKT point: the "converged" setting.

:class:`RealTimeIteration` holds the Functions; :class:`RTISolver` runs them as the policy's
:class:`~baselines.mpc_solver.MPCSolver` (``MPCConfig(solver="rti")``): the warm starts, the acceptance test of
each step and the statistics.
"""

from __future__ import annotations

import math
import time
from typing import Any

import casadi as ca
import numpy as np

from baselines.hpipm_qp import direct_qp, warn_conic
from baselines.mpc_codegen import compile_functions
from baselines.mpc_problem import (
    HorizonExpressions,
    PlanLayout,
    Problem,
    build_horizon,
    build_problem,
    shift_matrices,
    stage_function,
)
from baselines.mpc_solver import BoolArray, FloatArray, SolverSpec, SolveStats, fallback_command

#: Entries of the ``info`` output of a step Function, in order.
INFO_FIELDS = ("s0", "s1", "cost", "infeasibility", "sigma", "qp_primal", "qp_dual", "step")


class BoundCall:
    """A CasADi Function bound to numpy arrays through its buffer interface: a call copies the inputs into the bound
    arrays and evaluates, with no ``DM`` conversion (a ``DM`` from a numpy vector costs ~15 us, a ``Function.call``
    ~10 us more; this ~1 us).

    :param fn: the Function.
    :param columns: for a mapped Function (inputs and outputs dense), the number of columns (one env per column): the
        arrays are then ``(columns, rows)`` in C order, which is CasADi's column-major ``(rows, columns)``; ``None``:
        each array holds its input's or output's nonzeros (a dense vector's entries).
    """

    def __init__(self, fn: ca.Function, columns: int | None = None) -> None:
        def shape(sp: ca.Sparsity) -> tuple[int, ...]:
            return (sp.nnz(),) if columns is None else (sp.size2(), sp.size1())

        self.args = [np.zeros(shape(fn.sparsity_in(i))) for i in range(fn.n_in())]
        self.res = [np.zeros(shape(fn.sparsity_out(i))) for i in range(fn.n_out())]
        self._fn = fn  # the buffer refers to the Function: keep it alive
        self._flat = columns is None  # 1-D arrays: inputs are copied in without a reshape
        self._buffer, self._trigger = fn.buffer()
        self._ret = self._buffer.ret
        for i, a in enumerate(self.args):
            self._buffer.set_arg(i, a.data)
        for i, r in enumerate(self.res):
            self._buffer.set_res(i, r.data)

    def __call__(self, *inputs: Any) -> list[np.ndarray]:
        """Evaluate at ``inputs``; return copies of the outputs (NaN where the evaluation failed)."""
        if self._flat:
            for a, x in zip(self.args, inputs):
                a[...] = x
        else:
            for a, x in zip(self.args, inputs):
                a[...] = np.reshape(x, a.shape)
        self._trigger()
        if self._ret() != 0:
            return [np.full_like(r, np.nan) for r in self.res]
        return [r.copy() for r in self.res]


class RealTimeIteration:
    """The compiled preparation, the QP and the step Functions of one problem.

    :param problem: the transcribed problem (its layout and bounds).
    :param horizon: the same problem as compact MX expressions (what is compiled).
    :param stage: the stage Function (30) of :func:`baselines.mpc_problem.stage_function`.
    :param fraction: the warm start's shift, ``h / dt`` stages.
    :param qpsol: ``"hpipm"`` or ``"qrqp"`` (any CasADi conic plugin taking the problem's sparsity).
    :param qp_iter_max: iteration cap of the QP solver.
    :param codegen: ``"auto"``, ``"c"`` or ``"vm"`` (see :func:`baselines.mpc_codegen.compile_functions`).
    :param name: prefix of the Functions and of the compiled library.
    :param hpipm_tol: HPIPM's stationarity and complementarity tolerances (``res_g_max``, ``res_m_max``).
    :param qp_interface: how HPIPM is called: ``"direct"`` (:mod:`baselines.hpipm_qp`: a compiled external Function
        keeping HPIPM's workspace between calls; an error where it cannot be built), ``"conic"`` (CasADi's ``conic``
        plugin, which sets HPIPM up on every call) or ``"auto"`` (direct where the linearization is compiled code,
        else conic; conic, with one warning, where the direct QP cannot be built). Same QP solutions; ignored for
        ``qpsol="qrqp"``.
    """

    def __init__(
        self,
        problem: Problem,
        horizon: HorizonExpressions,
        stage: ca.Function,
        fraction: float,
        qpsol: str,
        qp_iter_max: int,
        codegen: str,
        name: str = "wmr_rti",
        hpipm_tol: float = 1e-8,
        qp_interface: str = "auto",
    ) -> None:
        self.problem = problem
        lay = problem.layout
        ur, x0 = horizon.ur, horizon.x0
        # The preparation phase needs u_r only: the measurement enters through the bounds of dX_0.
        prepare = self._prepare_function(lay, horizon, stage, f"{name}_prepare")
        hessian_sp, jac_sp = prepare.sparsity_out(0), prepare.sparsity_out(2)
        evaluate = self._evaluate_function(lay, horizon, f"{name}_evaluate")
        cold = ca.Function(f"{name}_cold_guess", [x0, ur], [horizon.cold_guess])
        # Bounds (epsilon, hard or soft (33)) are inputs, not constants: one compiled library serves them all.
        self._row_ub = ca.DM(problem.ubg[lay.row])
        self._sigma_ub = ca.DM(problem.ubx[lay.sigma[-1]])
        functions = [prepare, evaluate, cold]
        if codegen == "vm":
            functions = [f.expand() for f in functions]  # the SX VM is several times faster than the MX one
        (self.prepare, self.evaluate, self.cold), self.compiled = compile_functions(functions, name, codegen)
        if not self.compiled and codegen != "vm":
            self.prepare, self.evaluate, self.cold = (f.expand() for f in (self.prepare, self.evaluate, self.cold))

        if qpsol == "hpipm":
            # "speed" mode: the step's residuals are checked below, so the robust mode's safeguards buy nothing on
            # this well-conditioned QP (robust and balance: 1.13x the time). "speed_abs" skips the residuals per
            # iteration but leaves the gaps' multipliers at 0 (the dual check then fails on every step) and, with
            # them computed (comp_dual_sol_eq), stops on mu alone: plans 2e-3 off, dual residuals 1e-4.
            # Tolerances: HPIPM stops after ~3 iterations (p99 7-9; 30 and 300 stages), on the stationarity one at 300
            # stages and the complementarity one at 30. hpipm_tol=1e-8 (the default) solves the QP to ~3e-7 in the plan
            # (the gradient is ~1e3, the slack's penalty, and speed mode's 1e-6 moved the converged plan by ~5e-6); 1e-5
            # saves one iteration (QP 0.80x at 30 stages, 0.78-0.85x at 300, same QPs replayed), with the plan ~1e-3 off
            # the QP's solution and closed-loop costs within 0.09 % of 1e-8's: the default stays exact (a step is the
            # QP's solution, as sqpmethod's is) and 1e-5 is the named "fast" setting of benchmarks/mpc_solve_time.py.
            # Measured without gain (within 2 %, same QPs replayed): cond_pred_corr 0, mu0 1e2 (1 and 0.1 no better),
            # inf 1e4 for the clipped infinite bounds (1e12 stalls at iter_max), warm_start 1 even from the exact
            # solution (HPIPM pushes its slacks 0.1 inside, and conic passes no multipliers); pred_corr 0 is 0.88x at
            # the median but doubles the p99 iterations (7 -> 11).
            qp_opts: dict[str, Any] = {
                **lay.hpipm_structure(),
                "error_on_fail": False,
                "hpipm": {"mode": "speed", "iter_max": qp_iter_max, "res_g_max": hpipm_tol, "res_m_max": hpipm_tol},
            }
        else:
            qp_opts = {
                "print_iter": False,
                "print_header": False,
                "print_info": False,
                "error_on_fail": False,
                "max_iter": qp_iter_max,
            }
        #: Whether the QP is :mod:`baselines.hpipm_qp`'s direct HPIPM call (else CasADi's ``conic``).
        self.direct = False
        if qpsol == "hpipm" and (qp_interface == "direct" or (qp_interface == "auto" and self.compiled)):
            try:
                self.qp = direct_qp(f"{name}_qp_direct", lay.hpipm_structure(), hessian_sp, jac_sp, qp_opts["hpipm"])
                self.direct = True
            except RuntimeError as error:
                if qp_interface == "direct":
                    raise
                warn_conic(str(error))
        if not self.direct:
            self.qp = ca.conic(f"{name}_qp", qpsol, {"h": hessian_sp, "a": jac_sp}, qp_opts)
        self.nw, self.npar = lay.nw, 3 + ur.numel()
        self._mw, _ = shift_matrices(lay, fraction)
        #: Per step kind, ``(w_in, p) -> (w_lin, h, g, a, lba, uba, lbx, ubx)``: the linearization point and the QP.
        self.linearization: dict[str, ca.Function] = {}
        self.warm = self._step("warm", f"{name}_warm")
        self.iterate = self._step("iterate", f"{name}_iterate")
        self.cold_step = self._step("cold", f"{name}_cold")
        # The batched path: the warm (0) or the cold (1) step per column, mapped over the batch.
        self.any = ca.Function.conditional(f"{name}_any", [self.warm], self.cold_step)
        self._bound = {
            kind: BoundCall(fn)
            for kind, fn in (("warm", self.warm), ("iterate", self.iterate), ("cold", self.cold_step))
        }
        self._mapped: dict[tuple[str, int, int], BoundCall] = {}

    @staticmethod
    def _prepare_function(lay: PlanLayout, horizon: HorizonExpressions, stage: ca.Function, name: str) -> ca.Function:
        """``(w, u_r) -> (H, grad, A, g)``: the QP's matrices at ``w``, stage by stage.

        One SX Function linearizes a stage (its gap's Jacobian in ``(X_k, s_k)``, the Gauss-Newton block
        ``2 J_r^T J_r`` of its cost's residuals, its cost's gradient); it is mapped over the ``N`` stages (a loop in
        the generated code) and the blocks are scattered into the stage-wise sparse ``H`` and ``A`` by one gather of
        nonzeros each.
        """
        n = lay.n
        xk, sk = ca.SX.sym("X", 4), ca.SX.sym("s", 2)
        ur0, ur1 = ca.SX.sym("ur0", 2), ca.SX.sym("ur1", 2)
        x_next, q, r = stage(xk[:3], sk, ur0, ur1)
        z = ca.vertcat(xk, sk)
        f_k = ca.vertcat(x_next, xk[3])
        j_r = ca.jacobian(r, z)
        lin = ca.Function(
            "stage_lin",
            [xk, sk, ur0, ur1],
            [ca.densify(ca.jacobian(f_k, z)), ca.densify(2 * ca.mtimes(j_r.T, j_r)), ca.densify(ca.gradient(q, z))],
        )
        w, ur = horizon.w, horizon.ur
        blocks = ca.reshape(w[: 6 * n], 6, n)
        urs = ca.reshape(ur, 2, n + 1)
        jac, hess, grad = lin.map(n, "serial")(blocks[:4, :], blocks[4:6, :], urs[:, :n], urs[:, 1:])
        x_end = w[6 * n :]
        term_grad = ca.gradient(horizon.exact_quadratic, w)[6 * n :]
        # The terminal block: the exact Hessian of the (quadratic) terminal and slack terms, a constant.
        quadratic = ca.Function("quadratic", [w], [horizon.exact_quadratic])
        t_sym = ca.SX.sym("t", 4)
        term_hess = np.asarray(ca.evalf(ca.hessian(quadratic(ca.vertcat(ca.SX.zeros(6 * n), t_sym)), t_sym)[0]))
        nodes = ca.horzcat(blocks[:4, 1:], x_end)  # X_1 .. X_N
        row_jac = ca.vertcat(2 * nodes[:2, :], ca.MX.zeros(1, n), -ca.MX.ones(1, n))  # d r_k / d X_k

        # Values: [vec(jac) (24 N), vec(row_jac) (4 N), -1]; triplets of A refer to them by index.
        a_rows: list[int] = []
        a_cols: list[int] = []
        a_vals: list[int] = []
        for k in range(n):
            cols = np.concatenate((lay.x[k], lay.u[k]))
            for i in range(4):
                for j in range(6):
                    a_rows.append(int(lay.gap[k, i]))
                    a_cols.append(int(cols[j]))
                    a_vals.append(24 * k + 4 * j + i)
                a_rows.append(int(lay.gap[k, i]))
                a_cols.append(int(lay.x[k + 1, i]))
                a_vals.append(28 * n)
            for j in range(4):
                a_rows.append(int(lay.row[k]))
                a_cols.append(int(lay.x[k + 1, j]))
                a_vals.append(24 * n + 4 * k + j)
        a_values = ca.vertcat(ca.vec(jac), ca.vec(row_jac), -1)
        # Values: [vec(hess) (36 N), the terminal block (16)].
        h_rows: list[int] = []
        h_cols: list[int] = []
        h_vals: list[int] = []
        for k in range(n + 1):
            cols = np.concatenate((lay.x[k], lay.u[k])) if k < n else lay.x[n]
            size = len(cols)
            for j in range(size):
                for i in range(size):
                    if k == n and term_hess[i, j] == 0:
                        continue
                    h_rows.append(int(cols[i]))
                    h_cols.append(int(cols[j]))
                    h_vals.append(36 * k + 6 * j + i if k < n else 36 * n + 4 * j + i)
        h_values = ca.vertcat(ca.vec(hess), ca.vec(ca.DM(term_hess)))
        a_matrix = RealTimeIteration._scatter(lay.ng, lay.nw, a_rows, a_cols, a_vals, a_values)
        h_matrix = RealTimeIteration._scatter(lay.nw, lay.nw, h_rows, h_cols, h_vals, h_values)
        gradient = ca.vertcat(ca.vec(grad), term_grad)
        return ca.Function(
            name, [w, ur], [h_matrix, gradient, a_matrix, horizon.g], ["w", "ur"], ["H", "grad", "A", "g"]
        )

    @staticmethod
    def _scatter(
        nrow: int, ncol: int, rows: list[int], cols: list[int], value_index: list[int], values: ca.MX
    ) -> ca.MX:
        """The sparse matrix with entry ``values[value_index[t]]`` at ``(rows[t], cols[t])`` (one gather)."""
        sparsity, mapping = ca.Sparsity.triplet(nrow, ncol, [int(r) for r in rows], [int(c) for c in cols], False)
        order = np.asarray(value_index)[np.asarray(mapping, dtype=int)]  # mapping[nz]: the triplet of nonzero nz
        return ca.MX(sparsity, values[order.tolist()])

    @staticmethod
    def _evaluate_function(lay: PlanLayout, horizon: HorizonExpressions, name: str) -> ca.Function:
        """``(w, x0, u_r, row_ub, sigma_ub) -> (cost, infeasibility, sigma_N)``: the plan's cost (26) and primal
        infeasibility (the largest shooting gap, deviation from the measurement, violated (32)-(33) row or bound)."""
        w, g = horizon.w, horizon.g
        row_ub, sigma_ub = ca.MX.sym("row_ub", lay.n), ca.MX.sym("sigma_ub")
        gap = g[np.asarray(lay.gap).ravel().tolist()]
        s_all = w[np.asarray(lay.u).ravel().tolist()]
        sigma = w[lay.sigma.tolist()]
        # An infinite row bound (terminal_constraint="none") gives -inf, which max() ignores.
        violation = ca.vertcat(
            ca.mmax(ca.fabs(gap)),
            ca.mmax(ca.fabs(w[:3] - horizon.x0)),
            ca.mmax(g[lay.row.tolist()] - row_ub),
            ca.mmax(ca.fabs(s_all)) - 1.0,
            -ca.mmin(sigma),
            ca.mmax(sigma) - sigma_ub,
            0,
        )
        return ca.Function(
            name,
            [w, horizon.x0, horizon.ur, row_ub, sigma_ub],
            [horizon.f, ca.mmax(violation), w[int(lay.sigma[-1])]],
            ["w", "x0", "ur", "row_ub", "sigma_ub"],
            ["cost", "infeasibility", "sigma"],
        )

    def _step(self, kind: str, name: str) -> ca.Function:
        """One RTI step ``(w_in, p) -> (w, info)``: from the shifted ``w_in`` (``"warm"``), from ``w_in`` itself
        (``"iterate"``: another iteration at the same time) or from law (28) rolled out (``"cold"``)."""
        pb, lay = self.problem, self.problem.layout
        w_in, p = ca.MX.sym("w_in", self.nw), ca.MX.sym("p", self.npar)
        x0, ur = p[:3], p[3:]
        if kind == "warm":
            w_lin = ca.mtimes(self._mw, w_in)
            # theta_e is wrapped in the observation but continuous in the plan: move the plan onto the measured
            # branch (the QP's matrices are 2 pi-periodic in theta_e, so this changes no linearization).
            theta = np.asarray(lay.x)[:, 2]
            turn = 2 * math.pi * ca.floor((w_lin[int(theta[0])] - x0[2]) / (2 * math.pi) + 0.5)
            mask = np.zeros(self.nw)
            mask[theta] = 1.0
            w_lin = w_lin - turn * ca.DM(mask)
        elif kind == "iterate":
            w_lin = w_in
        else:
            w_lin = self.cold(x0, ur)
        # Preparation phase.
        hessian, grad, jac_g, g = self.prepare(w_lin, ur)
        lbx = ca.vertcat(x0 - w_lin[:3], ca.DM(pb.lbx[3:]) - w_lin[3:])
        ubx = ca.vertcat(x0 - w_lin[:3], ca.DM(pb.ubx[3:]) - w_lin[3:])
        lba, uba = ca.DM(pb.lbg) - g, ca.DM(pb.ubg) - g
        # Feedback phase: the measurement is in the bounds of dX_0.
        sol = self.qp(h=hessian, g=grad, a=jac_g, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        dw, lam_a, lam_x = sol["x"], sol["lam_a"], sol["lam_x"]
        w_new = w_lin + dw
        # The QP's own residuals: the honest status of the step (is dw the QP's solution?).
        a_dw = ca.mtimes(jac_g, dw)
        primal = ca.mmax(
            ca.vertcat(ca.fmax(lba - a_dw, 0), ca.fmax(a_dw - uba, 0), ca.fmax(lbx - dw, 0), ca.fmax(dw - ubx, 0))
        )
        dual = ca.mmax(ca.fabs(ca.mtimes(hessian, dw) + grad + ca.mtimes(jac_g.T, lam_a) + lam_x))
        dual = dual / ca.fmax(1.0, ca.mmax(ca.fabs(grad)))
        cost, infeasibility, sigma = self.evaluate(w_new, x0, ur, self._row_ub, self._sigma_ub)
        u0 = lay.u[0]
        info = ca.vertcat(
            w_new[int(u0[0])], w_new[int(u0[1])], cost, infeasibility, sigma, primal, dual, ca.mmax(ca.fabs(dw))
        )
        # The QP a step solves, for profiling (benchmarks/mpc_solve_time.py --breakdown): never called per step.
        self.linearization[kind] = ca.Function(
            f"{name}_linearization",
            [w_in, p],
            [w_lin, hessian, grad, jac_g, lba, uba, lbx, ubx],
            ["w_in", "p"],
            ["w_lin", "h", "g", "a", "lba", "uba", "lbx", "ubx"],
        )
        return ca.Function(name, [w_in, p], [w_new, info], ["w_in", "p"], ["w", "info"])

    def mapped(self, kind: str, n: int, threads: int) -> BoundCall:
        """The step ``kind`` (``"any"``: the conditional warm/cold step, flag first; ``"iterate"``) mapped over
        ``n`` envs on ``threads`` threads and bound to ``(n, ...)`` arrays, built once per size."""
        key = (kind, n, threads)
        call = self._mapped.get(key)
        if call is None:
            base = self.any if kind == "any" else self.iterate
            fn = base.map(n, "thread", threads) if threads > 1 and n > 1 else base.map(n, "serial")
            call = BoundCall(fn, columns=n)
            self._mapped[key] = call
        return call

    def solve_one(
        self, w_prev: np.ndarray, p: np.ndarray, cold: bool, max_iter: int, cold_max_iter: int, tol: float
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """The step of one env: cold (law (28) rolled out) or warm (the shifted previous plan), then more iterations at
        the same time while the step's inf-norm exceeds ``tol``, at most ``max_iter`` (``cold_max_iter``) in all.

        :return: the plan, its :data:`INFO_FIELDS` and the number of QP steps taken.
        """
        w, info = self._bound["cold" if cold else "warm"](w_prev, p)
        cap = cold_max_iter if cold else max_iter
        count = 1
        while count < cap and info[7] > tol and np.all(np.isfinite(info)):
            w, info = self._bound["iterate"](w, p)
            count += 1
        return w, info, count


class _WarmStart:
    """One env's memory: its last usable plan, and whether the next step starts cold."""

    __slots__ = ("w", "cold")

    def __init__(self, w: FloatArray) -> None:
        self.w, self.cold = w, True


class RTISolver:
    """The real-time iteration as the policy's solver: per control step one Gauss-Newton QP step from the shifted
    plan (more while a step's inf-norm exceeds ``tol``, up to ``max_iter``; up to ``cold_max_iter`` from law (28)
    rolled out after a cold start).

    A step is accepted when it is finite, the QP's residuals are below ``qp_tol`` (HPIPM really solved the QP) and
    the new plan's primal infeasibility is below ``max_infeasibility`` (and within ``time_budget``, if set). A
    rejected step returns the fallback; its plan still warm-starts the next step when the QP was solved (an
    iterate that is not yet feasible), else the next step starts cold.

    :param spec: the problem (see :class:`~baselines.mpc_solver.SolverSpec`).
    """

    def __init__(self, spec: SolverSpec) -> None:
        cfg, robot, weights = spec.config, spec.robot, spec.weights
        n, dt = cfg.horizon_steps, cfg.horizon_dt
        self.spec = spec
        self.problem = build_problem(
            robot,
            weights,
            n,
            dt,
            robot.rho,
            spec.epsilon,
            cfg.terminal_constraint,
            cfg.slack_weight,
            cfg.k1,
            cfg.k2,
            slack_bound_every_node=True,
        )
        horizon = build_horizon(robot, weights, n, dt, cfg.slack_weight, cfg.k1, cfg.k2)
        #: The compiled Functions (:class:`RealTimeIteration`).
        self.rti = RealTimeIteration(
            self.problem,
            horizon,
            stage_function(robot, weights, dt),
            spec.control_dt / dt,
            cfg.resolved_qpsol,
            cfg.qp_max_iter,
            cfg.codegen,
            hpipm_tol=cfg.hpipm_tol,
            qp_interface=cfg.qp_interface,
        )
        #: Whether the linearization runs compiled C (False: the CasADi VM).
        self.compiled = self.rti.compiled
        #: Whether the QP is HPIPM called directly (:mod:`baselines.hpipm_qp`; False: CasADi's ``conic``).
        self.direct_qp = self.rti.direct
        self._times = spec.times
        self._nw = self.problem.layout.nw
        self._zeros = np.zeros(self._nw)
        self.warm: list[_WarmStart] = []
        self.reset(0)

    def reset(self, n_envs: int) -> None:
        self.warm = [_WarmStart(self._zeros) for _ in range(n_envs)]
        # The mapped path's memory: one plan per row, and which env starts cold.
        self._batch_plans = np.zeros((n_envs, self._nw))
        self._batch_cold = np.ones(n_envs, dtype=bool)

    def restart(self, envs: BoolArray) -> None:
        for i in np.flatnonzero(envs):
            self.warm[i] = _WarmStart(self._zeros)
        self._batch_cold[envs] = True

    def _verdict(self, values: list[float], wall: float) -> tuple[str | None, bool]:
        """Why a step is rejected (None: accepted), and whether its plan may warm-start the next step.

        :param values: the step's :data:`INFO_FIELDS` as Python floats.
        """
        cfg = self.spec.config
        if not all(map(math.isfinite, values)):
            return "QP step rejected: non-finite step", False
        if values[5] > cfg.qp_tol or values[6] > cfg.qp_tol:
            return (
                f"QP step rejected: QP residuals primal {values[5]:.2e}, dual {values[6]:.2e} > qp_tol {cfg.qp_tol:.0e}"
            ), False
        if not values[3] <= cfg.max_infeasibility:
            # Not yet feasible but the QP was solved: the next step continues from it.
            return f"infeasible iterate ({values[3]:.2e} > max_infeasibility)", True
        if cfg.time_budget is not None and wall > cfg.time_budget:
            return f"time budget overrun ({wall * 1e3:.2f} ms > {cfg.time_budget * 1e3:.2f} ms)", True
        return None, True

    def _stats(
        self, plan: FloatArray, info: FloatArray, steps: int, wall: float, cold: bool, p: FloatArray
    ) -> tuple[SolveStats, bool]:
        """One env's step as :class:`SolveStats`, and whether its plan may warm-start the next step."""
        values = info.tolist()  # Python floats: cheaper to test and store than numpy scalars, this runs every step
        reason, usable = self._verdict(values, wall)
        if reason is None:
            status = (
                "QP step accepted"
                if steps == 1
                else (
                    f"converged after {steps} QP steps"
                    if values[7] <= self.spec.config.tol
                    else f"{steps} QP steps accepted"
                )
            )
        else:
            status = f"fallback: {reason}"
        st = SolveStats(
            wall_time=wall,
            iterations=steps,
            status=status,
            success=reason is None,
            fallback=reason is not None,
            cost=values[2] if reason is None else math.nan,
            slack=values[4],
            infeasibility=values[3],
            cold_start=cold,
            plan=plan,
            x0=p[:3],
            robot=self.spec.robot,
            times=self._times,
            layout=self.problem.layout,
            qp_primal=values[5],
            qp_dual=values[6],
            step=values[7],
        )
        return st, usable

    def solve(self, i: int, p: FloatArray) -> tuple[FloatArray, SolveStats]:
        warm, cfg = self.warm[i], self.spec.config
        cold = warm.cold
        t0 = time.perf_counter()
        plan, info, steps = self.rti.solve_one(warm.w, p, cold, cfg.max_iter or 1, cfg.cold_max_iter or 50, cfg.tol)
        wall = time.perf_counter() - t0
        st, usable = self._stats(plan, info, steps, wall, cold, p)
        if usable:
            warm.w, warm.cold = plan, False
        else:
            warm.cold = True
        return (info[:2] if st.success else fallback_command(p, self.spec)), st

    def solve_batch(self, p: FloatArray) -> tuple[FloatArray, list[SolveStats]]:
        """All envs in one mapped call of the step (threads), then further iterations for the envs that need them
        (cold starts, ``max_iter > 1``) in mapped calls of the iteration: the per-env loop's arithmetic exactly."""
        cfg, rti = self.spec.config, self.rti
        n_envs = len(p)
        cold = self._batch_cold.copy()
        plans_prev = (
            self._batch_plans if self._batch_plans.shape == (n_envs, self._nw) else np.zeros((n_envs, self._nw))
        )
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
            plans[idx], info[idx] = more[: len(idx)], more_info[: len(idx)]
            steps[idx] += 1
            active &= (steps < caps) & (info[:, 7] > cfg.tol) & np.all(np.isfinite(info), axis=1)
        wall = time.perf_counter() - t0
        commands = np.empty((n_envs, 2))
        usable = np.zeros(n_envs, dtype=bool)
        stats: list[SolveStats] = []
        share = wall / n_envs
        for i in range(n_envs):
            st, usable[i] = self._stats(plans[i], info[i], int(steps[i]), share, bool(cold[i]), p[i])
            stats.append(st)
            commands[i] = info[i, :2] if st.success else fallback_command(p[i], self.spec)
        self._batch_plans = plans
        self._batch_cold = ~usable
        return commands, stats

    def warm_state(self) -> dict[str, Any]:
        return {
            "plans": [ws.w.copy() for ws in self.warm],
            "cold": [ws.cold for ws in self.warm],
            "batch_plans": self._batch_plans.copy(),
            "batch_cold": self._batch_cold.copy(),
        }

    def load_warm_state(self, state: dict[str, Any]) -> None:
        for ws, w, cold in zip(self.warm, state["plans"], state["cold"]):
            ws.w, ws.cold = np.array(w), bool(cold)
        self._batch_plans = np.array(state["batch_plans"])
        self._batch_cold = np.array(state["batch_cold"], dtype=bool)
