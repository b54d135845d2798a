"""The optimal control problem (26)-(33) transcribed once, for every solver of :mod:`baselines.mpc`.

Multiple shooting on ``N`` stages of ``dt``, stage-wise variable order ``w = [X_0 s_0 X_1 s_1 ... X_N]`` (see
:class:`PlanLayout`), the prediction model (30) from :func:`wmr_gym.model.error_dynamics` by RK4. Besides the NLP
(``sqpmethod``, IPOPT) it gives what the real-time iteration (:mod:`baselines.mpc_rti`) linearizes: the stage
cost's residuals for a Gauss-Newton Hessian, and the cold-start guess (law (28) rolled out).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from baselines.terminal_controller import terminal_control
from wmr_gym import symbolic
from wmr_gym.model import CostWeights, RobotParams, velocity_to_diamond


class PlanLayout:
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

    def hpipm_structure(self) -> dict[str, Any]:
        """HPIPM's OCP dimensions of this layout: ``N`` stages, 4 states, 2 commands, one (32)/(33) row per node from
        node 1 on."""
        n = self.n
        return {"N": n, "nx": [4] * (n + 1), "nu": [2] * n + [0], "ng": [0] + [1] * n}


@dataclass
class Problem:
    """The transcribed problem: the NLP's symbols and bounds, and the pieces of its linearization.

    :ivar w: decision vector (SX, :class:`PlanLayout` order).
    :ivar p: parameters ``(x_e, y_e, theta_e, u_r at the N + 1 nodes)`` (SX).
    :ivar f: cost (26) with the slack's penalty.
    :ivar g: constraints (gaps, (32)-(33) rows).
    :ivar residuals: the stage costs' weighted residuals ``r`` with ``sum_k int L = ||r||^2`` (RK4 quadrature), so
        ``2 J_r^T J_r`` (``J_r = dr/dw``) is the cost's Gauss-Newton Hessian.
    :ivar exact_quadratic: the cost's remaining terms (terminal penalty, slack), quadratic, Hessian exact.
    :ivar lbx, ubx, lbg, ubg: bounds (``X_0``'s error entries are the measurement, set per call).
    :ivar cold_guess: Function ``(x0, u_r) -> w``: law (28) rolled out over the horizon.
    """

    layout: PlanLayout
    w: ca.SX
    p: ca.SX
    f: ca.SX
    g: ca.SX
    residuals: ca.SX
    exact_quadratic: ca.SX
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    cold_guess: ca.Function

    @property
    def nlp(self) -> dict[str, ca.SX]:
        return {"x": self.w, "p": self.p, "f": self.f, "g": self.g}


def stage_function(robot: RobotParams, weights: CostWeights, dt: float) -> ca.Function:
    """One stage of the prediction (30): ``(x, s, u_r0, u_r1) -> (x_next, q, r)``, the project's one symbolic
    stage, :func:`wmr_gym.symbolic.error_step` on the normalized command.

    RK4 of :func:`wmr_gym.model.error_dynamics` (4)-(5) with ``u_r`` linear within the stage; ``q`` the stage cost
    ``int L`` of (26) by the same RK4 as a quadrature; ``r`` its residuals at the four RK4 points, weighted so that
    ``q = ||r||^2`` (for the Gauss-Newton Hessian ``2 J_r^T J_r`` of the real-time iteration).
    """
    return symbolic.error_step(dt, robot, weights, command="normalized", residuals=True)


def build_problem(
    robot: RobotParams,
    weights: CostWeights,
    n: int,
    dt: float,
    rho: float,
    epsilon: float,
    terminal_constraint: str,
    slack_weight: float,
    k1: float,
    k2: float,
    slack_bound_every_node: bool,
) -> Problem:
    """Transcribe (26)-(33) on ``n`` stages of ``dt``.

    :param rho: ``rho`` of (32) [m].
    :param epsilon: terminal radius ``eps`` of (33) [m].
    :param terminal_constraint: ``"soft"``, ``"hard"`` or ``"none"``.
    :param slack_weight: weight of the L1 penalty on the slack.
    :param k1: gain of law (28) (cold-start guess).
    :param k2: gain of law (28).
    :param slack_bound_every_node: bound ``sigma >= 0`` at every node (SQP, RTI: their QPs must not wander through
        negative slacks while the gaps are open) or only at the last (IPOPT: one barrier term instead of N + 1).
    """
    lay = PlanLayout(n)
    stage = stage_function(robot, weights, dt)
    x0 = ca.SX.sym("x0", 3)
    ur = ca.SX.sym("ur", 2 * (n + 1))
    # Stage-wise layout [X_0 s_0 X_1 s_1 ... X_N] with the state X_k = (x_e, y_e, theta_e, sigma): the slack is a
    # state held constant along the horizon (sigma_{k+1} = sigma_k), so every row couples neighbours only, the
    # shape a Riccati-based QP solver (HPIPM) needs. X_0's error is fixed to the measurement by its bounds.
    w = ca.SX.sym("w", lay.nw)
    cost = 0
    g, res = [], []
    for k in range(n):
        x_k, s_k, x_k1 = w[lay.x[k]], w[lay.u[k]], w[lay.x[k + 1]]
        x_pred, q_k, r_k = stage(x_k[:3], s_k, ur[2 * k : 2 * k + 2], ur[2 * k + 2 : 2 * k + 4])
        cost += q_k
        res.append(r_k)
        # Stage k's rows: the gap to X_{k+1}, then (32) at node k (none at node 0, the measurement).
        g.append(ca.vertcat(x_pred, x_k[3]) - x_k1)
        if k >= 1:
            g.append(ca.sumsqr(x_k[:2]) - x_k[3])
    x_end = w[lay.x[n]]
    # (32) and (33) at the last node share a row: both bound ||xi_e(t+T)||^2 - sigma, and eps < rho.
    g.append(ca.sumsqr(x_end[:2]) - x_end[3])
    sigma = x_end[3]
    quadratic = weights.terminal * ca.sumsqr(x_end[:2]) + slack_weight * sigma + sigma**2
    cost += quadratic

    lbg, ubg = np.zeros(lay.ng), np.zeros(lay.ng)
    node = np.arange(1, n + 1)
    # (32) at t + k dt: ||xi_e|| <= rho T / (k dt) = rho N / k; (33) at the last node (eps < rho: it binds).
    state_bound = (rho * n / node) ** 2
    state_bound[-1] = min(state_bound[-1], epsilon**2)
    lbg[lay.row] = -np.inf
    ubg[lay.row] = np.inf if terminal_constraint == "none" else state_bound
    lbx, ubx = np.full(lay.nw, -np.inf), np.full(lay.nw, np.inf)
    lbx[lay.u], ubx[lay.u] = -1.0, 1.0
    bounded = lay.sigma if slack_bound_every_node else lay.sigma[-1:]
    lbx[bounded] = 0.0
    ubx[bounded] = np.inf if terminal_constraint == "soft" else 0.0

    # Cold-start guess: roll law (28) forward (scaled radially into the square; only an initial guess).
    x_cur = x0
    guess = [x_cur, ca.DM(0.0)]
    for k in range(n):
        ur_k = ur[2 * k : 2 * k + 2]
        v_l, w_l = terminal_control(x_cur[0], x_cur[1], x_cur[2], ur_k[0], ur_k[1], robot.d, k1, k2, ca)
        s_l = ca.vertcat(*velocity_to_diamond(v_l, w_l, robot))
        s_l = s_l / ca.fmax(1.0, ca.mmax(ca.fabs(s_l)))
        x_cur, _, _ = stage(x_cur, s_l, ur_k, ur[2 * k + 2 : 2 * k + 4])
        guess += [s_l, x_cur, ca.DM(0.0)]
    cold_guess = ca.Function("cold_guess", [x0, ur], [ca.vertcat(*guess)]).expand()
    return Problem(
        layout=lay,
        w=w,
        p=ca.vertcat(x0, ur),
        f=cost,
        g=ca.vertcat(*g),
        residuals=ca.vertcat(*res),
        exact_quadratic=quadratic,
        lbx=lbx,
        ubx=ubx,
        lbg=lbg,
        ubg=ubg,
        cold_guess=cold_guess,
    )


def interpolation_matrix(src_times: np.ndarray, dst_times: np.ndarray) -> np.ndarray:
    """Matrix ``M`` with ``M @ f(src_times) = interp(dst_times)`` (linear, held at the ends)."""
    eye = np.eye(len(src_times))
    return np.stack([np.interp(dst_times, src_times, eye[:, j]) for j in range(len(src_times))], axis=1)


def shift_matrices(layout: PlanLayout, fraction: float) -> tuple[ca.DM, ca.DM]:
    """Sparse maps of a primal (and bound-multiplier) vector and of the constraint multipliers onto their warm
    starts one control step ``h = fraction dt`` later: node and stage values interpolated at ``+h``, held at the
    end."""
    n = layout.n
    node_shift = interpolation_matrix(np.arange(n + 1, dtype=float), np.arange(n + 1) + fraction)
    stage_shift = interpolation_matrix(np.arange(n, dtype=float), np.arange(n) + fraction)

    def scatter(size: int, blocks: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        matrix = np.zeros((size, size))
        for index, shift in blocks:  # index: (count, width) entries of the vector, one row per node/stage
            for c in range(index.shape[1]):
                matrix[np.ix_(index[:, c], index[:, c])] = shift
        return matrix

    mw = scatter(layout.nw, [(np.array(layout.x), node_shift), (np.array(layout.u), stage_shift)])
    mg = scatter(layout.ng, [(np.array(layout.gap), stage_shift), (layout.row[:, None], node_shift[1:, 1:])])
    return ca.sparsify(ca.DM(mw)), ca.sparsify(ca.DM(mg))


@dataclass
class HorizonExpressions:
    """The problem of :func:`build_problem` again as compact MX expressions: the stages evaluated by one mapped
    call of :func:`stage_function`, so generated C code loops over the stages instead of unrolling them (its size,
    and the compiler's time, do not grow with ``N``).

    :ivar w: decision vector (MX, :class:`PlanLayout` order).
    :ivar ur: ``u_r`` at the ``N + 1`` nodes (MX).
    :ivar f: cost (26) with the slack's penalty.
    :ivar g: constraints in :class:`PlanLayout`'s order.
    :ivar residuals: stage-cost residuals, ``sum_k int L = ||r||^2``.
    :ivar exact_quadratic: the terminal and slack terms.
    :ivar cold_guess: law (28) rolled out from ``x0`` (MX symbol ``x0``), in ``w``'s order.
    :ivar x0: the measured error (MX).
    """

    w: ca.MX
    ur: ca.MX
    x0: ca.MX
    f: ca.MX
    g: ca.MX
    residuals: ca.MX
    exact_quadratic: ca.MX
    cold_guess: ca.MX


def build_horizon(
    robot: RobotParams, weights: CostWeights, n: int, dt: float, slack_weight: float, k1: float, k2: float
) -> HorizonExpressions:
    """The expressions of :func:`build_problem` (its ``f``, ``g``, residuals and cold guess, equal to them) with the
    stages as one mapped call."""
    lay = PlanLayout(n)
    stage = stage_function(robot, weights, dt)
    w, ur, x0 = ca.MX.sym("w", lay.nw), ca.MX.sym("ur", 2 * (n + 1)), ca.MX.sym("x0", 3)
    blocks = ca.reshape(w[: 6 * n], 6, n)  # column k: (X_k, s_k)
    x_end = w[6 * n :]
    urs = ca.reshape(ur, 2, n + 1)
    x_next, q, r = stage.map(n, "serial")(blocks[:3, :], blocks[4:6, :], urs[:, :n], urs[:, 1:])
    nodes = ca.horzcat(blocks[:4, 1:], x_end)  # X_1 .. X_N
    gaps = ca.vertcat(x_next, blocks[3, :]) - nodes
    rows = ca.sum1(nodes[:2, :] ** 2) - nodes[3, :]  # r_1 .. r_N
    g = ca.vertcat(gaps[:, 0], ca.vec(ca.vertcat(gaps[:, 1:], rows[:, : n - 1])), rows[:, n - 1])
    sigma = x_end[3]
    quadratic = weights.terminal * ca.sumsqr(x_end[:2]) + slack_weight * sigma + sigma**2
    f = ca.sum2(q) + quadratic

    # Cold guess: law (28) rolled out by one accumulated map (a loop in generated code).
    xs, ur0, ur1 = ca.SX.sym("x", 3), ca.SX.sym("ur0", 2), ca.SX.sym("ur1", 2)
    v_l, w_l = terminal_control(xs[0], xs[1], xs[2], ur0[0], ur0[1], robot.d, k1, k2, ca)
    s_l = ca.vertcat(*velocity_to_diamond(v_l, w_l, robot))
    s_l = s_l / ca.fmax(1.0, ca.mmax(ca.fabs(s_l)))
    x_l, _, _ = stage(xs, s_l, ur0, ur1)
    law_stage = ca.Function("law_stage", [xs, ur0, ur1], [x_l, s_l])
    states, commands = law_stage.mapaccum("law_rollout", n)(x0, urs[:, :n], urs[:, 1:])
    all_states = ca.horzcat(x0, states)  # 3 x (N + 1)
    guess = ca.vertcat(ca.vec(ca.vertcat(all_states[:, :n], ca.MX.zeros(1, n), commands)), all_states[:, n], 0)
    return HorizonExpressions(
        w=w, ur=ur, x0=x0, f=f, g=g, residuals=ca.vec(r), exact_quadratic=quadratic, cold_guess=guess
    )
