"""The NLP solvers of the MPC (26)-(33): CasADi ``sqpmethod`` capped at one iteration (``"sqp-rti"``, alias
``"sqp"``) and IPOPT to convergence (``"ipopt"``), as the policy's :class:`~baselines.mpc_solver.MPCSolver`.

Both solve the NLP of :func:`baselines.mpc_problem.build_problem`; one CasADi Function per start kind wraps the
solver with the warm-start shift (the previous primal-dual solution moved by ``h``) or the cold guess (law (28)
rolled out), the plan's primal infeasibility and its first command, so a control step is one call from Python.
"""

from __future__ import annotations

import math
import time
from typing import Any

import casadi as ca
import numpy as np

from baselines.mpc_problem import build_problem, shift_matrices
from baselines.mpc_solver import BoolArray, FloatArray, SolverSpec, SolveStats, fallback_command

#: sqpmethod return statuses after which the iterate is a usable plan (the iteration cap is the RTI-like budget).
_SQP_ACCEPTED = ("Solve_Succeeded", "Maximum_Iterations_Exceeded", "Search_Direction_Becomes_Too_Small")
_IPOPT_ACCEPTED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


class _WarmStart:
    """One env's solver memory: the last accepted primal-dual solution as CasADi DMs (no conversions per call)."""

    __slots__ = ("w", "lam_x", "lam_g", "cold")

    def __init__(self, nw: int, ng: int) -> None:
        self.w, self.lam_x, self.lam_g = ca.DM.zeros(nw), ca.DM.zeros(nw), ca.DM.zeros(ng)
        self.cold = True


class NLPSolver:
    """``sqpmethod`` or IPOPT on the NLP, warm-started from the shifted primal-dual solution.

    A solve is accepted when the solver's status is a usable one, the plan's primal infeasibility is below
    ``max_infeasibility`` and the solve took no longer than ``time_budget`` (if set). A capped iterate that is not
    yet feasible still warm-starts the next step; a failed solve leaves the next one to start cold.

    :param spec: the problem; ``spec.config.solver`` is ``"sqp-rti"``, ``"sqp"`` or ``"ipopt"``.
    """

    def __init__(self, spec: SolverSpec) -> None:
        cfg, robot = spec.config, spec.robot
        self.spec = spec
        self.solver = cfg.resolved_solver
        self.problem = build_problem(
            robot,
            spec.weights,
            cfg.horizon_steps,
            cfg.horizon_dt,
            robot.rho,
            spec.epsilon,
            cfg.terminal_constraint,
            cfg.slack_weight,
            cfg.k1,
            cfg.k2,
            slack_bound_every_node=self.solver != "ipopt",
        )
        #: Whether the solver runs compiled C (never: CasADi's VM).
        self.compiled = False
        self._times = spec.times
        self._layout = self.problem.layout
        self._nw, self._ng = self._layout.nw, self._layout.ng
        nlp = self.problem.nlp
        warm_iter = cfg.max_iter if cfg.max_iter is not None else (100 if self.solver == "ipopt" else 1)
        cold_iter = cfg.cold_max_iter if cfg.cold_max_iter is not None else 50
        self._accepted = _IPOPT_ACCEPTED if self.solver == "ipopt" else _SQP_ACCEPTED
        n_par = self.problem.p.numel()
        self._step_warm = self._wrap_solver(self._make_solver(nlp, warm_iter, "adrc_mpc"), None, n_par)
        self._step_cold = self._wrap_solver(
            self._make_solver(nlp, cold_iter, "adrc_mpc_cold"), self.problem.cold_guess, n_par
        )
        # The batched path: one Function that runs the warm (0) or the cold (1) step, mapped over the batch.
        self._step_any = ca.Function.conditional("mpc_step_any", [self._step_warm], self._step_cold)
        self._mapped: dict[int, ca.Function] = {}
        self.warm: list[_WarmStart] = []
        self.reset(0)

    def _make_solver(self, nlp: dict[str, ca.SX], max_iter: int, name: str) -> ca.Function:
        cfg = self.spec.config
        if self.solver == "ipopt":
            ipopt: dict[str, Any] = {
                "print_level": 0,
                "sb": "yes",
                "tol": cfg.tol,
                "acceptable_tol": 1e-4,
                "max_iter": max_iter,
                # The full warm start: without these IPOPT pushes the shifted solution away from the bounds and
                # restarts mu at 0.1, which costs it most of the warm start's gain.
                "warm_start_init_point": "yes",
                "mu_init": 1e-3,
                "warm_start_bound_push": 1e-6,
                "warm_start_mult_bound_push": 1e-6,
                "warm_start_slack_bound_push": 1e-6,
                "warm_start_bound_frac": 1e-6,
                "warm_start_slack_bound_frac": 1e-6,
            }
            if cfg.time_budget is not None:
                ipopt["max_wall_time"] = cfg.time_budget
            return ca.nlpsol(name, "ipopt", nlp, {"expand": True, "print_time": False, "ipopt": ipopt})
        qpsol = cfg.resolved_qpsol
        if qpsol == "hpipm":
            qp_opts: dict[str, Any] = {
                **self._layout.hpipm_structure(),
                "hpipm": {"mode": "robust", "iter_max": 50},
                "error_on_fail": False,
            }
        else:
            qp_opts = {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}
        opts = {
            "expand": True,
            "print_time": False,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "qpsol": qpsol,
            "qpsol_options": qp_opts,
            "hessian_approximation": "exact",
            # The exact Hessian of the Lagrangian is indefinite away from the optimum (the rotation terms of (4)).
            "convexify_strategy": "regularize",
            "max_iter": max_iter,
            "tol_pr": cfg.tol,
            "tol_du": cfg.tol,
            "error_on_fail": False,
        }
        return ca.nlpsol(name, "sqpmethod", nlp, opts)

    def _wrap_solver(self, solver: ca.Function, cold_guess: ca.Function | None, n_par: int) -> ca.Function:
        """One CasADi call per control step: warm-start shift, solve, infeasibility, first command.

        Converting numpy arrays to DMs costs ~20 us each, so the warm start stays in DMs from call to call and
        the shift happens inside the graph (a sparse matrix product).
        """
        lay, nw, ng, pb = self._layout, self._nw, self._ng, self.problem
        w_prev, lx_prev, lg_prev = ca.MX.sym("w_prev", nw), ca.MX.sym("lam_x_prev", nw), ca.MX.sym("lam_g_prev", ng)
        p = ca.MX.sym("p", n_par)
        measured = p[:3]
        mw, mg = shift_matrices(lay, self.spec.control_dt / self.spec.config.horizon_dt)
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
        lbx = ca.vertcat(measured, ca.DM(pb.lbx[3:]))
        ubx = ca.vertcat(measured, ca.DM(pb.ubx[3:]))
        sol = solver(x0=x_init, p=p, lbx=lbx, ubx=ubx, lbg=pb.lbg, ubg=pb.ubg, lam_x0=lx_init, lam_g0=lg_init)
        w, g = sol["x"], sol["g"]
        gap = np.array(lay.gap).ravel()
        violation = [ca.mmax(ca.fabs(g[gap.tolist()])), ca.mmax(ca.fabs(w[:3] - measured))]
        finite = np.flatnonzero(np.isfinite(pb.ubg[lay.row]))
        if finite.size:
            violation.append(ca.mmax(g[lay.row[finite].tolist()] - ca.DM(pb.ubg[lay.row[finite]])))
        s_all = w[np.array(lay.u).ravel().tolist()]
        violation += [ca.mmax(ca.fabs(s_all)) - 1.0, -ca.mmin(w[lay.sigma.tolist()]), 0]
        infeasibility = ca.mmax(ca.vertcat(*violation))
        u0 = lay.u[0]
        return ca.Function(
            "mpc_step",
            [w_prev, lx_prev, lg_prev, p],
            [
                w,
                sol["lam_x"],
                sol["lam_g"],
                sol["f"],
                infeasibility,
                w[int(u0[0]) : int(u0[1]) + 1],
                w[int(lay.sigma[-1])],
            ],
            ["w_prev", "lam_x_prev", "lam_g_prev", "p"],
            ["w", "lam_x", "lam_g", "f", "infeasibility", "s0", "sigma"],
        )

    def reset(self, n_envs: int) -> None:
        self.warm = [_WarmStart(self._nw, self._ng) for _ in range(n_envs)]
        # The mapped path's memory: the warm starts stacked column-wise, and which env starts cold.
        self._stack = [ca.DM.zeros(self._nw, n_envs), ca.DM.zeros(self._nw, n_envs), ca.DM.zeros(self._ng, n_envs)]
        self._stack_cold = np.ones(n_envs, dtype=bool)

    def restart(self, envs: BoolArray) -> None:
        for i in np.flatnonzero(envs):
            self.warm[i] = _WarmStart(self._nw, self._ng)
        self._stack_cold[envs] = True

    def solve(self, i: int, p: FloatArray) -> tuple[FloatArray, SolveStats]:
        cfg, warm = self.spec.config, self.warm[i]
        cold = warm.cold
        step = self._step_cold if cold else self._step_warm
        t0 = time.perf_counter()
        w, lam_x, lam_g, f, infeasibility, s0, sigma = step.call([warm.w, warm.lam_x, warm.lam_g, ca.DM(p)])
        wall = time.perf_counter() - t0
        stats = step.stats()

        status = str(stats.get("return_status", "unknown"))
        infeasibility = float(infeasibility)
        reason = None
        usable = status in self._accepted and math.isfinite(infeasibility)
        if not usable:
            reason = status
        elif not infeasibility <= cfg.max_infeasibility:
            reason = f"infeasible iterate ({infeasibility:.2e} > max_infeasibility) after {status}"
        elif cfg.time_budget is not None and wall > cfg.time_budget:
            reason = f"time budget overrun ({wall * 1e3:.2f} ms > {cfg.time_budget * 1e3:.2f} ms)"
        st = SolveStats(
            wall_time=wall,
            iterations=int(stats.get("iter_count", 0)),
            status=status,
            success=reason is None,
            fallback=reason is not None,
            cost=float(f),
            slack=float(sigma),
            infeasibility=infeasibility,
            cold_start=cold,
            plan=w,
            x0=p[:3],
            robot=self.spec.robot,
            times=self._times,
            layout=self._layout,
        )
        if reason is None:
            warm.w, warm.lam_x, warm.lam_g, warm.cold = w, lam_x, lam_g, False
            return np.array(s0.nonzeros()), st
        if usable:
            # A capped iterate that is not yet feasible is still the best guess: the next SQP step continues from it.
            warm.w, warm.lam_x, warm.lam_g, warm.cold = w, lam_x, lam_g, False
        else:
            # A failed solve leaves nothing trustworthy to warm-start from: the next call starts cold.
            warm.cold = True
        st.status, st.cost = f"fallback: {reason}", math.nan
        return fallback_command(p, self.spec), st

    def _mapped_step(self, n_envs: int) -> ca.Function:
        """The per-step Function mapped over ``n_envs`` problems on ``batch_threads`` threads (built once per size)."""
        step = self._mapped.get(n_envs)
        if step is None:
            step = self._step_any.map(n_envs, "thread", self.spec.config.batch_threads)
            self._mapped[n_envs] = step
        return step

    def solve_batch(self, p: FloatArray) -> tuple[FloatArray, list[SolveStats]]:
        """All envs in one CasADi call (no Python loop of solver calls). CasADi reports no solver status from inside
        a map, so a plan is accepted on its outputs alone: finite, primal infeasibility below ``max_infeasibility``,
        and the batch within ``time_budget``; ``SolveStats.iterations`` is -1 and ``status`` is ``"mapped"``."""
        cfg = self.spec.config
        n_envs = len(p)
        cold = self._stack_cold.copy()
        step = self._mapped_step(n_envs)
        t0 = time.perf_counter()
        w, lam_x, lam_g, f, infeasibility, s0, sigma = step.call(
            [ca.DM(cold.astype(float)).T, *self._stack, ca.DM(p.T)]
        )
        wall = time.perf_counter() - t0
        plans = np.asarray(w)
        f, infeasibility, sigma = (np.asarray(v).ravel() for v in (f, infeasibility, sigma))
        s0 = np.asarray(s0).T
        usable = np.isfinite(infeasibility) & np.all(np.isfinite(plans), axis=0)
        accepted = usable & (infeasibility <= cfg.max_infeasibility)
        over_budget = cfg.time_budget is not None and wall > cfg.time_budget
        if over_budget:
            accepted[:] = False
        # Accepted and usable (capped but not yet feasible) iterates are the next warm start; failed ones start cold.
        self._stack = [w, lam_x, lam_g]
        self._stack_cold = ~usable
        commands = s0.copy()
        share = wall / n_envs
        stats = []
        for i in range(n_envs):
            st = SolveStats(
                wall_time=share,
                iterations=-1,
                status="mapped",
                success=bool(accepted[i]),
                fallback=not accepted[i],
                cost=float(f[i]),
                slack=float(sigma[i]),
                infeasibility=float(infeasibility[i]),
                cold_start=bool(cold[i]),
                plan=plans[:, i],
                x0=p[i, :3],
                robot=self.spec.robot,
                times=self._times,
                layout=self._layout,
            )
            stats.append(st)
            if accepted[i]:
                continue
            if not usable[i]:
                reason = "non-finite iterate"
            elif over_budget and cfg.time_budget is not None:
                reason = f"time budget overrun ({wall * 1e3:.2f} ms > {cfg.time_budget * 1e3:.2f} ms)"
            else:
                reason = f"infeasible iterate ({infeasibility[i]:.2e} > max_infeasibility)"
            st.status, st.cost = f"fallback: {reason}", math.nan
        rejected = np.flatnonzero(~accepted)
        if rejected.size:
            commands[rejected] = fallback_command(p[rejected], self.spec)
        return commands, stats

    def warm_state(self) -> dict[str, Any]:
        warm = [
            (np.asarray(ws.w).ravel(), np.asarray(ws.lam_x).ravel(), np.asarray(ws.lam_g).ravel(), ws.cold)
            for ws in self.warm
        ]
        return {"warm": warm, "stack": [np.asarray(m) for m in self._stack], "stack_cold": self._stack_cold.copy()}

    def load_warm_state(self, state: dict[str, Any]) -> None:
        for ws, (w, lam_x, lam_g, cold) in zip(self.warm, state["warm"]):
            ws.w, ws.lam_x, ws.lam_g, ws.cold = ca.DM(w), ca.DM(lam_x), ca.DM(lam_g), cold
        self._stack = [ca.DM(m) for m in state["stack"]]
        self._stack_cold = state["stack_cold"].copy()
