"""The model's pure functions against hand-computed cases and properties."""

import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from wmr_gym.model import (
    SCALAR_OPS,
    CostWeights,
    RobotParams,
    constraint_value,
    diamond_to_velocity,
    disturbance_acceleration,
    error_dynamics,
    generalized_forces,
    kinematics,
    pose_step,
    project_onto_diamond,
    tracking_error,
    velocity_to_diamond,
    wheel_torques,
    wrap_angle,
    wrap_angle_scalar,
)

ROBOT = RobotParams()
unit = st.floats(-1.0, 1.0, allow_nan=False)


def test_paper_parameters():
    assert (ROBOT.m, ROBOT.L, ROBOT.r, ROBOT.d, ROBOT.I0, ROBOT.a) == (4.0, 0.3, 0.1, 0.25, 2.5, 3.0)
    assert ROBOT.b == 12.0
    assert ROBOT.reduced_inertia == pytest.approx(2.25)
    assert ROBOT.rho == pytest.approx(3 * 12 / math.sqrt(9 + 144))


@pytest.mark.parametrize("kwargs", [{"m": -1}, {"d": 0.0}, {"a": float("nan")}, {"I0": 0.2}, {"m": True}, {"L": "1"}])
def test_robot_params_reject_nonsense(kwargs):
    with pytest.raises(ValueError, match="RobotParams"):
        RobotParams(**kwargs)


def test_robot_params_take_numpy_scalars():
    assert RobotParams(m=np.float32(4.0), a=np.int64(3)).b == 12.0


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: __import__("wmr_gym").ADRCGains(delta=0.0), "ADRCGains.delta must be a finite positive number"),
        (lambda: __import__("wmr_gym").ADRCGains(sigma=1.5), r"ADRCGains.sigma must be in \(0, 1\]"),
        (lambda: __import__("wmr_gym").ADRCGains(k_tau=(20.0,)), "ADRCGains.k_tau must be two gains"),
        (lambda: __import__("wmr_gym").PIGains(ki=(1.0, -1.0)), r"PIGains.ki\[1\] must be a finite positive number"),
    ],
)
def test_servo_gains_reject_nonsense(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_cost_weights_reject_nonsense():
    with pytest.raises(ValueError, match="CostWeights.P"):
        CostWeights(P=(0.1, -1.0))


@given(unit, unit)
def test_every_action_lands_in_the_diamond_and_round_trips(s1, s2):
    v, w = diamond_to_velocity(s1, s2, ROBOT)
    assert constraint_value(v, w, ROBOT) == pytest.approx(max(abs(s1), abs(s2)), abs=1e-12)
    assert constraint_value(v, w, ROBOT) <= 1 + 1e-12
    back = velocity_to_diamond(v, w, ROBOT)
    assert back == pytest.approx((s1, s2), abs=1e-12)


def test_corners_of_the_square_reach_the_corners_of_the_diamond():
    corners = {diamond_to_velocity(s1, s2, ROBOT) for s1, s2 in [(1, 1), (-1, -1), (1, -1), (-1, 1)]}
    assert corners == {(3.0, 0.0), (-3.0, 0.0), (0.0, 12.0), (0.0, -12.0)}


@given(st.floats(-20, 20), st.floats(-60, 60))
def test_projection_onto_the_diamond_is_the_nearest_point(v, w):
    pv, pw = project_onto_diamond(v, w, ROBOT)
    assert constraint_value(pv, pw, ROBOT) <= 1 + 1e-9
    if constraint_value(v, w, ROBOT) <= 1:
        assert (pv, pw) == (v, w)
    # No point of the diamond's boundary is nearer (dense sample of the four edges).
    t = np.linspace(0, 1, 2001)
    edge = np.concatenate([np.stack([sv * ROBOT.a * (1 - t), sw * ROBOT.b * t], 1) for sv in (-1, 1) for sw in (-1, 1)])
    best = np.min(np.hypot(edge[:, 0] - v, edge[:, 1] - w))
    assert math.hypot(pv - v, pw - w) <= best + 1e-6


def test_torque_maps_invert_each_other():
    tau1, tau2 = generalized_forces(1.5, -0.7, ROBOT)
    assert (tau1, tau2) == pytest.approx(((1.5 - 0.7) / 0.1, 0.3 * (1.5 + 0.7) / 0.1))
    assert wheel_torques(tau1, tau2, ROBOT) == pytest.approx((1.5, -0.7))


def test_tracking_error_by_hand():
    # Robot at (1, 2) heading pi/2, reference at (2, 2): the reference is 1 m to the robot's right.
    x_e, y_e, th_e = tracking_error(1.0, 2.0, math.pi / 2, 2.0, 2.0, math.pi, np)
    assert (x_e, y_e, th_e) == pytest.approx((0.0, -1.0, math.pi / 2), abs=1e-12)
    # The circle scenario's start: (3, -2, pi) against (0, 0, pi/4).
    assert tracking_error(3.0, -2.0, math.pi, 0.0, 0.0, math.pi / 4, np)[:2] == pytest.approx((3.0, -2.0))


@pytest.mark.parametrize(
    "angle, wrapped",
    [
        (math.pi, math.pi),
        (-math.pi, math.pi),
        (3 * math.pi / 2, -math.pi / 2),
        (-3 * math.pi / 2, math.pi / 2),
        (7.0, 7.0 - 2 * math.pi),
        (0.0, 0.0),
        (math.pi + 1e-9, -math.pi + 1e-9),
        (-math.pi - 1e-9, math.pi - 1e-9),
    ],
)
def test_heading_error_wraps_to_minus_pi_pi(angle, wrapped):
    assert wrap_angle(angle) == pytest.approx(wrapped, abs=1e-12)
    assert wrap_angle_scalar(angle) == pytest.approx(wrapped, abs=1e-12)
    assert -math.pi < wrap_angle_scalar(angle) <= math.pi


def test_error_dynamics_match_the_derivative_of_the_error():
    """(4)-(5) plus theta_e: d/dt of (2)-(3) along kinematics (1) for robot and reference."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        q, qr = rng.normal(size=3), rng.normal(size=3)
        vc, wc, vr, wr = rng.normal(size=4)
        h = 1e-6
        dq = np.array(kinematics(q[2], vc, wc, ROBOT.d))
        dqr = np.array(kinematics(qr[2], vr, wr, ROBOT.d))
        e1 = np.array(tracking_error(*(q + h * dq), *(qr + h * dqr)))
        e0 = np.array(tracking_error(*(q - h * dq), *(qr - h * dqr)))
        numeric = (e1 - e0) / (2 * h)
        analytic = error_dynamics(*tracking_error(*q, *qr), vc, wc, vr, wr, ROBOT.d)
        assert numeric == pytest.approx(analytic, abs=1e-6)


def test_pose_step_is_exact_for_a_constant_command():
    v, w, dt = 1.2, 0.8, 0.37
    x, y, th = pose_step(0.3, -0.4, 0.5, v, w, dt, ROBOT.d, SCALAR_OPS)
    # Fine Euler integration of (1) as the reference answer.
    n = 200_000
    q = np.array([0.3, -0.4, 0.5])
    for _ in range(0, n, 1000):
        for _ in range(1000):
            q = q + (dt / n) * np.array(kinematics(q[2], v, w, ROBOT.d, SCALAR_OPS))
    assert (x, y, th) == pytest.approx(tuple(q), abs=1e-5)
    assert pose_step(0.3, -0.4, 0.5, v, w, dt, ROBOT.d, np) == pytest.approx((x, y, th), abs=1e-14)


def test_disturbance_acceleration_follows_equation_6():
    """varpi = -M~^-1 S^T g, checked against the matrices of (6)-(7)."""
    theta, g = 0.7, np.array([0.3, -1.1, 0.4])
    S = np.array([[math.cos(theta), -ROBOT.d * math.sin(theta)], [math.sin(theta), ROBOT.d * math.cos(theta)], [0, 1]])
    M = np.diag([ROBOT.m, ROBOT.reduced_inertia])
    expected = -np.linalg.solve(M, S.T @ g)
    assert disturbance_acceleration(theta, *g, ROBOT) == pytest.approx(tuple(expected))


@given(st.floats(-5, 5), st.sampled_from([0.25, 0.5, 0.75, 1.0]), st.sampled_from([0.001, 0.01, 0.1]))
def test_fal_and_its_inlined_copies_agree_with_the_papers_two_branches(e, sigma, delta):
    """fal of the notation section; the ESO and NLSEF inline it for speed, so they are checked against it."""
    from wmr_gym.servo import ExtendedStateObserver, NonlinearStateErrorFeedback, fal

    branch = e / delta ** (1 - sigma) if abs(e) <= delta else abs(e) ** sigma * math.copysign(1.0, e)
    assert fal(e, sigma, delta, SCALAR_OPS) == pytest.approx(branch, rel=1e-12, abs=1e-15)
    assert NonlinearStateErrorFeedback(2.0, 0.5, sigma, delta, SCALAR_OPS)(e, 0.0, 0.0) == pytest.approx(
        2.0 * branch, rel=1e-12, abs=1e-15
    )
    eso = ExtendedStateObserver(30.0, 255.0, 0.25, sigma, delta, SCALAR_OPS)
    eso.z1 = e
    eso.update(0.0, 0.0, 1e-3)
    assert eso.z2 == pytest.approx(-1e-3 * 255.0 * branch, rel=1e-12, abs=1e-15)


# --- disturbances: strict inputs, pickling --------------------------------------------------------------------

import pickle  # noqa: E402

from wmr_gym.disturbances import (  # noqa: E402
    DISTURBANCES,
    NoDisturbance,
    PaperDisturbance,
    RandomDisturbance,
    make_disturbance,
)


@pytest.mark.parametrize(
    "spec, match",
    [
        (["paper"], "disturbance must be one of"),
        ({"paper": 1}, "disturbance must be one of"),
        (3, "disturbance must be one of"),
        (True, "disturbance must be one of"),
        (None, "disturbance must be one of"),
        (PaperDisturbance, "disturbance must be one of"),
        ("Paper", "disturbance='Paper' is not known; valid choices"),
    ],
)
def test_make_disturbance_refuses_anything_but_a_name_or_a_disturbance(spec, match):
    with pytest.raises(ValueError, match=match):
        make_disturbance(spec)


@pytest.mark.parametrize("scale", [True, -1.0, float("nan"), float("inf"), [1.0], "1", 1j])
def test_random_disturbance_scale_is_checked(scale):
    with pytest.raises(ValueError, match="RandomDisturbance scale must be a finite number >= 0"):
        RandomDisturbance(scale)


@pytest.mark.parametrize("name", list(DISTURBANCES))
def test_disturbances_pickle_into_the_same_forces(name):
    disturbance = make_disturbance(name)
    params = disturbance.sample_parameters(np.random.default_rng(3))
    clone = pickle.loads(pickle.dumps(disturbance))
    assert type(clone) is type(disturbance) and repr(clone) == repr(disturbance)
    assert np.array_equal(clone.sample_parameters(np.random.default_rng(3)), params)
    for t in (0.0, 5.0, 12.0):
        assert clone.force(t, 0.3, 1.0, 0.5, params, SCALAR_OPS) == disturbance.force(
            t, 0.3, 1.0, 0.5, params, SCALAR_OPS
        )
    assert repr(RandomDisturbance(0.5)) == "RandomDisturbance(scale=0.5)"
    assert isinstance(make_disturbance(NoDisturbance()), NoDisturbance)


def test_clip_torque_clips_floats_and_arrays_alike_and_keeps_nan():
    from wmr_gym.model import clip_scalar, clip_torque

    values = [-5.0, -2.0, 0.5, 2.0, 7.0]
    expected = [-2.0, -2.0, 0.5, 2.0, 2.0]
    assert [clip_torque(v, 2.0, SCALAR_OPS) for v in values] == expected
    assert [clip_scalar(v, -2.0, 2.0) for v in values] == expected  # the plant's inlined form
    assert clip_torque(np.array(values), 2.0, np).tolist() == expected
    assert math.isnan(clip_torque(math.nan, 2.0, SCALAR_OPS)) and np.isnan(clip_torque(np.array([np.nan]), 2.0, np))[0]
