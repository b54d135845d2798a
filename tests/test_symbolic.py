"""The public symbolic model equals the numeric model it is built from, at random points."""

import math

import casadi as ca
import numpy as np
import pytest

from wmr_gym import symbolic
from wmr_gym.model import (
    CostWeights,
    RobotParams,
    diamond_to_velocity,
    error_dynamics,
    kinematic_error_control,
    kinematics,
    stage_cost,
    tracking_error,
    velocity_rate,
)

ROBOT = RobotParams(m=5.0, L=0.25, r=0.08, d=0.2, I0=2.0, a=2.5)  # not the default: the constants must reach
WEIGHTS = CostWeights(P=(0.3, 0.7), R=(0.2, 0.9))
RNG = np.random.default_rng(0)
POINTS = 20


def _f(value):
    return np.asarray(ca.DM(value)).ravel()


def test_names_and_shapes_are_as_documented():
    m = symbolic.symbolic_model(0.1, ROBOT, WEIGHTS)
    expected = {
        "wmr_dynamics": (["q", "eta", "tau", "varpi"], [3, 2, 2, 2], ["q_dot", "eta_dot"], [3, 2]),
        "wmr_dynamics_step": (["q", "eta", "tau", "varpi"], [3, 2, 2, 2], ["q_next", "eta_next"], [3, 2]),
        "wmr_tracking_error": (["q", "q_r"], [3, 3], ["q_e"], [3]),
        "wmr_error_dynamics": (["q_e", "u", "u_r"], [3, 2, 2], ["q_e_dot"], [3]),
        "wmr_stage_cost": (["q_e", "u", "u_r"], [3, 2, 2], ["L"], [1]),
        "wmr_error_step": (["q_e", "u", "u_r0", "u_r1"], [3, 2, 2, 2], ["q_e_next", "cost"], [3, 1]),
    }
    for f in m:
        names_in, sizes_in, names_out, sizes_out = expected[f.name()]
        assert f.name_in() == names_in and f.name_out() == names_out
        assert [f.size1_in(i) for i in range(f.n_in())] == sizes_in
        assert [f.size1_out(i) for i in range(f.n_out())] == sizes_out


def test_dynamics_equal_kinematics_1_and_dynamics_7():
    f = symbolic.dynamics(ROBOT)
    for _ in range(POINTS):
        q, eta, tau, varpi = RNG.normal(size=3), RNG.normal(size=2), 10 * RNG.normal(size=2), RNG.normal(size=2)
        q_dot, eta_dot = f(q, eta, tau, varpi)
        assert _f(q_dot) == pytest.approx(kinematics(q[2], eta[0], eta[1], ROBOT.d, math), rel=1e-14, abs=1e-15)
        assert _f(eta_dot) == pytest.approx(velocity_rate(*tau, *varpi, ROBOT), rel=1e-14, abs=1e-15)


def test_dynamics_step_is_fourth_order():
    f, step = symbolic.dynamics(ROBOT), symbolic.dynamics_step(0.05, ROBOT)
    q, eta, tau, varpi = np.array([0.5, -1.0, 0.3]), np.array([1.0, 0.8]), np.array([2.0, -1.0]), np.zeros(2)
    # A fine explicit Euler integration of the same rate is the reference.
    x, n = np.concatenate([q, eta]), 20000
    for _ in range(n):
        q_dot, eta_dot = f(x[:3], x[3:], tau, varpi)
        x = x + 0.05 / n * np.concatenate([_f(q_dot), _f(eta_dot)])
    q_next, eta_next = step(q, eta, tau, varpi)
    assert np.concatenate([_f(q_next), _f(eta_next)]) == pytest.approx(x, abs=1e-5)


def test_tracking_error_equals_2_3():
    f = symbolic.tracking_error()
    for _ in range(POINTS):
        q, q_r = RNG.normal(size=3), RNG.normal(size=3)
        assert _f(f(q, q_r)) == pytest.approx(tracking_error(*q, *q_r, math), rel=1e-14, abs=1e-15)


@pytest.mark.parametrize("command", symbolic.COMMANDS)
def test_error_dynamics_and_stage_cost_equal_the_numeric_model(command):
    f = symbolic.error_dynamics(ROBOT, command)
    cost = symbolic.stage_cost(ROBOT, WEIGHTS, command)
    for _ in range(POINTS):
        q_e, u, u_r = RNG.normal(size=3), RNG.uniform(-1, 1, size=2), RNG.normal(size=2)
        v_c, w_c = diamond_to_velocity(u[0], u[1], ROBOT) if command == "normalized" else u
        expected = error_dynamics(*q_e, v_c, w_c, *u_r, ROBOT.d, math)
        assert _f(f(q_e, u, u_r)) == pytest.approx(expected, rel=1e-14, abs=1e-15)
        u_e = kinematic_error_control(q_e[2], v_c, w_c, *u_r, ROBOT.d, math)
        assert float(cost(q_e, u, u_r)) == pytest.approx(
            stage_cost(q_e[0], q_e[1], *u_e, WEIGHTS.P, WEIGHTS.R), rel=1e-14
        )


def _rk4_numeric(q_e, v_c, w_c, ur0, ur1, dt):
    def rate(x, ur):
        dx = np.array(error_dynamics(*x, v_c, w_c, *ur, ROBOT.d, math))
        u_e = kinematic_error_control(x[2], v_c, w_c, *ur, ROBOT.d, math)
        return dx, stage_cost(x[0], x[1], *u_e, WEIGHTS.P, WEIGHTS.R)

    urm = 0.5 * (ur0 + ur1)
    k1, c1 = rate(q_e, ur0)
    k2, c2 = rate(q_e + 0.5 * dt * k1, urm)
    k3, c3 = rate(q_e + 0.5 * dt * k2, urm)
    k4, c4 = rate(q_e + dt * k3, ur1)
    return q_e + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), dt / 6 * (c1 + 2 * c2 + 2 * c3 + c4)


@pytest.mark.parametrize("command", symbolic.COMMANDS)
def test_error_step_is_rk4_of_the_numeric_error_dynamics(command):
    step = symbolic.error_step(0.1, ROBOT, WEIGHTS, command)
    for _ in range(POINTS):
        q_e, u = RNG.normal(size=3), RNG.uniform(-1, 1, size=2)
        ur0, ur1 = RNG.normal(size=2), RNG.normal(size=2)
        v_c, w_c = diamond_to_velocity(u[0], u[1], ROBOT) if command == "normalized" else u
        x_next, cost = step(q_e, u, ur0, ur1)
        x_expected, cost_expected = _rk4_numeric(q_e, v_c, w_c, ur0, ur1, 0.1)
        assert _f(x_next) == pytest.approx(x_expected, rel=1e-13, abs=1e-14)
        assert float(cost) == pytest.approx(cost_expected, rel=1e-13)


def test_error_step_takes_mx_and_differentiates():
    step = symbolic.error_step(0.1, ROBOT, command="normalized")
    x, s = ca.MX.sym("x", 3), ca.MX.sym("s", 2)
    x_next, cost = step(x, s, ca.DM([1.0, 0.0]), ca.DM([1.0, 0.1]))
    jac = ca.Function("step_jacobian", [x, s], [ca.jacobian(x_next, ca.vertcat(x, s)), ca.gradient(cost, s)])
    a, g = jac([0.1, -0.2, 0.05], [0.3, 0.1])
    assert a.shape == (3, 5) and np.all(np.isfinite(np.asarray(a))) and g.shape == (2, 1)
    # Keyword call with the documented names.
    out = step(q_e=[0.0, 0.0, 0.0], u=[0.0, 0.0], u_r0=[0.0, 0.0], u_r1=[0.0, 0.0])
    assert float(out["cost"]) == 0.0 and _f(out["q_e_next"]) == pytest.approx([0, 0, 0])


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: symbolic.error_step(0.0), "dt must be a finite positive number"),
        (lambda: symbolic.error_step(True), "dt must be a finite positive number"),
        (lambda: symbolic.error_dynamics(command="speed"), "command='speed' is not known"),
        (lambda: symbolic.stage_cost(robot="paper"), "robot must be a wmr_gym.RobotParams"),
        (lambda: symbolic.stage_cost(weights=(0.1, 0.1)), "weights must be a wmr_gym.CostWeights"),
    ],
)
def test_bad_arguments_raise_value_errors_naming_them(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_error_step_residuals_square_to_the_cost():
    step = symbolic.error_step(0.1, ROBOT, WEIGHTS, "normalized", residuals=True)
    assert step.name_out() == ["q_e_next", "cost", "r"] and step.size1_out(2) == 16
    plain = symbolic.error_step(0.1, ROBOT, WEIGHTS, "normalized")
    for _ in range(POINTS):
        args = [RNG.normal(size=3), RNG.uniform(-1, 1, size=2), RNG.normal(size=2), RNG.normal(size=2)]
        x_next, cost, r = step(*args)
        assert float(cost) == pytest.approx(float(ca.sumsqr(r)), rel=1e-13)
        assert _f(x_next).tolist() == _f(plain(*args)[0]).tolist() and float(cost) == float(plain(*args)[1])
    # The first RK4 point's residual is sqrt(dt/6) sqrt(W) (x_e, y_e, u_e1, u_e2) at the start.
    q_e, s = np.array([0.2, -0.1, 0.3]), np.array([0.4, 0.1])
    v_c, w_c = diamond_to_velocity(*s, ROBOT)
    u_e = kinematic_error_control(q_e[2], v_c, w_c, 1.0, 0.2, ROBOT.d, math)
    z = np.array([q_e[0], q_e[1], *u_e]) * np.sqrt([*WEIGHTS.P, *WEIGHTS.R]) * math.sqrt(0.1 / 6)
    assert _f(step(q_e, s, [1.0, 0.2], [1.0, 0.2])[2])[:4] == pytest.approx(z, rel=1e-14)
