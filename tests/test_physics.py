"""Physics checks with known answers: kinematics, references, the ADRC servo against the paper's disturbance."""

import math

import numpy as np
import pytest

from wmr_gym import SCENARIOS, WMRTrackEnv
from wmr_gym.model import RobotParams, kinematics, velocity_to_diamond
from wmr_gym.references import (
    LANE_CHANGE_SPEED,
    figure_eight_path,
    integrate_reference,
    lane_change_path,
    parking_path,
    parking_velocity,
    PARKING_END,
)

ROBOT = RobotParams()


def _hold(env, v_c, w_c, steps):
    action = np.array(velocity_to_diamond(v_c, w_c, env.robot), np.float32)
    return [env.step(action)[4] for _ in range(steps)]


def test_ideal_servo_traces_the_circle_of_kinematics_1():
    """A constant (v, w) moves o on a circle of radius sqrt((v/w)^2 + d^2) about the axle's turning centre."""
    env = WMRTrackEnv(scenario="regulation", disturbance="none", inner_loop="ideal", initial_pose=(1.0, 2.0, 0.3),
                      max_tracking_error=100.0)
    env.reset(seed=0)
    infos = _hold(env, 1.2, 0.8, 1000)
    v, w = infos[0]["command"]  # the float32 action's exact image
    poses = np.array([info["pose"] for info in infos])
    axle = np.array([1.0, 2.0]) - ROBOT.d * np.array([math.cos(0.3), math.sin(0.3)])
    centre = axle + (v / w) * np.array([-math.sin(0.3), math.cos(0.3)])
    radius = np.hypot(poses[:, 0] - centre[0], poses[:, 1] - centre[1])
    assert radius == pytest.approx(math.hypot(v / w, ROBOT.d), abs=1e-9)
    assert poses[-1, 2] == pytest.approx(0.3 + w * 10.0, abs=1e-9)


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_reference_velocities_integrate_to_the_reference_poses(name):
    """q_r' = S(q_r) u_r along every scenario's tabulated reference (central differences)."""
    scenario = SCENARIOS[name]
    episode = scenario.draw(np.random.default_rng(0))
    ref = integrate_reference(episode.profile, episode.reference_start, scenario.duration, 0.01, ROBOT.d)
    q, u = ref.pose, ref.velocity
    numeric = (q[2:] - q[:-2]) / 0.02
    rate = np.stack(kinematics(q[1:-1, 2], u[1:-1, 0], u[1:-1, 1], ROBOT.d), axis=1)
    smooth = np.ones(len(rate), bool)
    if name == "parallel_parking":  # u_r jumps to 0 at the end of the manoeuvre
        t = ref.times[1:-1]
        smooth = np.abs(t - PARKING_END) > 0.02
    if name == "circle":
        t = ref.times[1:-1]
        smooth = (np.abs(t - 17) > 0.02) & (np.abs(t - 18) > 0.02)
    assert np.max(np.abs(numeric - rate)[smooth]) < 1e-3
    assert np.array_equal(q[0], episode.reference_start)


def _offset_path(x, y, theta, theta0):
    """The mass centre's path: the formula's path plus d (cos theta - cos theta0, sin theta - sin theta0)."""
    return x + ROBOT.d * (np.cos(theta) - math.cos(theta0)), y + ROBOT.d * (np.sin(theta) - math.sin(theta0))


def test_parallel_parking_reference_matches_the_papers_formulas():
    episode = SCENARIOS["parallel_parking"].draw(np.random.default_rng(0))
    ref = integrate_reference(episode.profile, episode.reference_start, PARKING_END - 0.01, 0.01, ROBOT.d)
    x, y, theta = parking_path(ref.times)
    assert ref.pose[:, 2] == pytest.approx(theta, abs=1e-6)
    ox, oy = _offset_path(x, y, theta, math.pi)
    assert ref.pose[:, 0] == pytest.approx(ox, abs=1e-5)
    assert ref.pose[:, 1] == pytest.approx(oy, abs=1e-5)
    # Ends at the origin facing pi (theta_r kept continuous), and v_r jumps to 0 after.
    at_end = integrate_reference(episode.profile, episode.reference_start, PARKING_END, PARKING_END / 1000, ROBOT.d)
    assert at_end.pose[-1] == pytest.approx([0.0, 0.0, math.pi], abs=1e-6)
    assert parking_velocity(np.array([PARKING_END + 0.1]))[0][0] == 0.0


def test_double_lane_change_reference_matches_the_papers_formulas():
    episode = SCENARIOS["double_lane_change"].draw(np.random.default_rng(0))
    ref = integrate_reference(episode.profile, episode.reference_start, 100.0, 0.01, ROBOT.d)
    x = LANE_CHANGE_SPEED * ref.times
    y, dy, _ = lane_change_path(x)
    theta = np.arctan(dy)
    assert ref.pose[:, 2] == pytest.approx(theta, abs=1e-6)
    ox, oy = _offset_path(x, y, theta, theta[0])
    assert ref.pose[:, 0] == pytest.approx(ox, abs=1e-5)
    assert ref.pose[:, 1] == pytest.approx(oy, abs=1e-5)
    assert y[-1] == pytest.approx(4.05 - 5.7, abs=0.02)


def test_figure_eight_reference_matches_its_formula():
    episode = SCENARIOS["figure_eight"].draw(np.random.default_rng(0))
    ref = integrate_reference(episode.profile, episode.reference_start, 30.0, 0.01, ROBOT.d)
    x, dx, dy, _, _ = figure_eight_path(ref.times)
    y = 3.0 * np.sin(2 * math.pi * ref.times / 30) * np.cos(2 * math.pi * ref.times / 30)
    theta = np.unwrap(np.arctan2(dy, dx))
    assert ref.pose[:, 2] == pytest.approx(theta, abs=1e-6)
    ox, oy = _offset_path(x, y, theta, theta[0])
    assert ref.pose[:, 0] == pytest.approx(ox, abs=1e-5)
    assert ref.pose[:, 1] == pytest.approx(oy, abs=1e-5)


@pytest.mark.parametrize("robot", [ROBOT, RobotParams(a=1.2), RobotParams(a=5.0, d=0.5)])
def test_random_references_stay_inside_the_diamond_with_margin(robot):
    for seed in range(50):
        episode = SCENARIOS["random"].draw(np.random.default_rng(seed), robot)
        v, w = episode.profile(np.linspace(0, 60, 3001))
        assert np.all(v >= 0) and np.all(v < robot.a / math.sqrt(2))
        assert np.max(np.abs(v) / robot.a + np.abs(w) / robot.b) <= 0.6 + 1e-12


def test_a_reference_outside_the_diamond_is_refused_at_reset():
    # The circle's (v_r, w_r) = (1, 0.75) needs |v_r|/a + |w_r|/b = 1.024 > 1 on this robot.
    env = WMRTrackEnv(scenario="circle", robot=RobotParams(a=1.05, d=0.1))
    with pytest.raises(ValueError, match="outside the robot's diamond"):
        env.reset(seed=0)


def _servo_run(inner_loop, steps=2000, command=(1.0, 0.5)):
    env = WMRTrackEnv(scenario="regulation", inner_loop=inner_loop, disturbance="paper", initial_pose=(0, 0, 0),
                      max_tracking_error=100.0)
    env.reset(seed=0)
    infos = _hold(env, *command, steps)
    t = np.array([i["t"] for i in infos])
    error = np.abs(np.array([i["velocity"] - i["command"] for i in infos]))
    return t, error, infos


def test_adrc_tracks_a_constant_command_under_the_papers_disturbance():
    """Documented bound (README): within 2e-3 from 1 s on, 1e-3 from 11 s on; 0.03 just after the 10 s step."""
    t, error, _ = _servo_run("adrc")
    assert np.max(error[(t > 1) & (t < 10)]) < 2e-3
    assert np.max(error[(t >= 10) & (t < 11)]) < 0.035
    assert np.max(error[t >= 11]) < 1e-3


def test_eso_estimate_follows_the_true_disturbance():
    t, _, infos = _servo_run("adrc")
    true = np.array([i["disturbance"] for i in infos])
    estimate = np.array([i["disturbance_estimate"] for i in infos])
    late = t > 1
    assert np.median(np.abs(estimate - true)[late], axis=0).max() < 0.02
    # The estimate tracks a signal that moves by several m/s^2 over the run, not a constant.
    assert np.ptp(true[late, 0]) > 1.0
    assert np.corrcoef(estimate[late, 0], true[late, 0])[0, 1] > 0.99


def test_pi_servo_does_visibly_worse_on_the_disturbance():
    t, adrc, _ = _servo_run("adrc")
    _, pi, _ = _servo_run("pi")
    late = t > 1
    assert np.mean(pi[late, 0]) > 5 * np.mean(adrc[late, 0])
