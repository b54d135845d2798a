"""Physics checks with known answers: kinematics, references, the ADRC servo against the paper's disturbance."""

import math

import numpy as np
import pytest

from wmr_gym import SCENARIOS, WMRTrackEnv
from wmr_gym.model import RobotParams, kinematics, velocity_to_diamond
from wmr_gym.references import (
    LANE_CHANGE_SPEED,
    PARKING_END,
    figure_eight_path,
    integrate_reference,
    lane_change_path,
    parking_path,
    parking_velocity,
)

ROBOT = RobotParams()


def _hold(env, v_c, w_c, steps):
    action = np.array(velocity_to_diamond(v_c, w_c, env.robot), np.float32)
    return [env.step(action)[4] for _ in range(steps)]


def test_ideal_servo_traces_the_circle_of_kinematics_1():
    """A constant (v, w) moves o on a circle of radius sqrt((v/w)^2 + d^2) about the axle's turning centre."""
    env = WMRTrackEnv(
        scenario="regulation",
        disturbance="none",
        inner_loop="ideal",
        initial_pose=(1.0, 2.0, 0.3),
        max_tracking_error=100.0,
    )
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
    env = WMRTrackEnv(
        scenario="regulation",
        inner_loop=inner_loop,
        disturbance="paper",
        initial_pose=(0, 0, 0),
        max_tracking_error=100.0,
    )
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


# --- the plant's options (model mismatch, torque limit, servo noise), at the plant's level -------------------

from wmr_gym import disturbances, kernel, servo as servo_module  # noqa: E402
from wmr_gym.model import SCALAR_OPS, generalized_forces  # noqa: E402
from wmr_gym.plant import PlantParams, PlantState, advance, plant_params, stack_plant_params  # noqa: E402

#: Reference trajectories (recorded without any of the options): 12 s of a varying command under the paper's
#: disturbance from the circle's start, final (x, y, theta, v, w, tau1, tau2, varpi1, varpi2). ADRC's was
#: recorded again when fal's sigma = 0.5 gain became ``1 / sqrt`` instead of ``** -0.5`` (wmr_gym.servo); the
#: recording before that, :data:`RECORDED_POW`, is the same to 1e-15.
RECORDED = {
    "adrc": (
        -5.42600363374143,
        -3.5955787702079047,
        4.042783860516592,
        0.7216679737903763,
        -0.38474953327539807,
        -4.105404094968079,
        3.7504147339568465,
        1.3514562016345875,
        -1.780514324418931,
    ),
    "pi": (
        -5.494380255079828,
        -3.763805239526494,
        4.062352138581427,
        0.730964692364796,
        -0.38721096618597456,
        -3.881918878733563,
        3.486766269023715,
        1.348110921176326,
        -1.7922552215862178,
    ),
    "ideal": (
        -5.488347742645492,
        -3.767241534456641,
        4.0629279344069005,
        0.7275077557380961,
        -0.3849703410708316,
        0.0,
        0.0,
        1.3473563121182863,
        -1.7946742027949607,
    ),
}

RECORDED_POW = (
    -5.426003633741431,
    -3.5955787702079047,
    4.042783860516592,
    0.7216679737903764,
    -0.38474953327539807,
    -4.1054040949680815,
    3.7504147339568465,
    1.3514562016345875,
    -1.780514324418931,
)


def test_the_square_root_gain_moves_adrc_by_rounding_only():
    state, _ = _float_run("adrc")
    got = (state.x, state.y, state.theta, state.v, state.w, state.tau1, state.tau2, state.varpi1, state.varpi2)
    assert got == pytest.approx(RECORDED_POW, rel=1e-14, abs=1e-15)


def _command(t):
    return 1.0 + 0.5 * math.sin(t), 0.75 * math.cos(0.7 * t)


def _float_run(name, steps=1200, **options):
    servo = servo_module.SERVOS[name](ROBOT)
    state = PlantState(x=3.0, y=-2.0, theta=math.pi, v=0.2, w=-0.1)
    servo.reset(0.2, -0.1)
    disturbance = disturbances.PaperDisturbance()
    for k in range(steps):
        t = k * 0.01
        advance(state, servo, disturbance, (), *_command(t), t, 1e-3, 10, ROBOT, SCALAR_OPS, **options)
    return state, servo


@pytest.mark.parametrize("name", list(RECORDED))
def test_every_option_off_is_bit_identical_to_the_recorded_trajectory(name):
    for options in ({}, {"plant": None, "torque_limit": None, "servo_noise": None}):
        state, _ = _float_run(name, **options)
        got = (state.x, state.y, state.theta, state.v, state.w, state.tau1, state.tau2, state.varpi1, state.varpi2)
        assert got == RECORDED[name]
        assert state.saturated is False
        assert (state.tau_l, state.tau_r) == wheel_torques_of(state.tau1, state.tau2)


def wheel_torques_of(tau1, tau2):
    from wmr_gym.model import wheel_torques

    return wheel_torques(tau1, tau2, ROBOT)


@pytest.mark.parametrize("name", ["adrc", "pi"])
def test_zero_servo_noise_is_no_noise(name):
    off, _ = _float_run(name, 300)
    zero, _ = _float_run(name, 300, servo_noise=np.zeros((10, 2)))
    assert vars(zero) == vars(off)


@pytest.mark.parametrize("name", ["adrc", "pi"])
def test_the_nominal_plant_given_explicitly_matches_the_default_to_rounding(name):
    off, _ = _float_run(name, 300)
    given, _ = _float_run(name, 300, plant=plant_params(ROBOT))
    assert [getattr(given, k) for k in "x y theta v w".split()] == pytest.approx(
        [getattr(off, k) for k in "x y theta v w".split()], abs=1e-11
    )


def test_plant_params_duck_type_the_robot_and_stack_per_lane():
    robots = [RobotParams(), RobotParams(m=5.0, I0=3.0, r=0.12, L=0.28, d=0.2)]
    p = plant_params(robots[1])
    assert p == PlantParams(5.0, 3.0 - 5.0 * 0.2**2, 0.2, 0.12, 0.28)
    assert generalized_forces(1.0, 2.0, p) == generalized_forces(1.0, 2.0, robots[1])
    lanes = stack_plant_params(robots)
    assert lanes.m.tolist() == [4.0, 5.0] and lanes.r.dtype == np.float64
    assert stack_plant_params([p, robots[0]]).L.tolist() == [0.28, 0.3]


@pytest.mark.parametrize("name", ["adrc", "pi"])
def test_torque_limit_is_never_exceeded_and_saturation_is_flagged(name):
    limit = (4.0, 3.0)
    servo = servo_module.SERVOS[name](ROBOT)
    state = PlantState()
    servo.reset(0.0, 0.0)
    flags, worst = [], [0.0, 0.0]
    for k in range(200):  # a 2 m/s, 1 rad/s step from rest: the servo asks for more than the motors give
        advance(
            state,
            servo,
            disturbances.PaperDisturbance(),
            (),
            2.0,
            1.0,
            k * 0.01,
            1e-3,
            10,
            ROBOT,
            SCALAR_OPS,
            torque_limit=limit,
        )
        worst = [max(worst[0], abs(state.tau_l)), max(worst[1], abs(state.tau_r))]
        flags.append(state.saturated)
    assert worst[0] <= limit[0] and worst[1] <= limit[1]
    assert flags[0] and worst == [4.0, 3.0]
    # A limit above anything the servo asks for changes nothing at all and flags nothing.
    free, _ = _float_run(name, 300, torque_limit=(1e6, 1e6))
    off, _ = _float_run(name, 300)
    assert vars(free) == vars(off)


def test_the_eso_sees_the_applied_torque_under_saturation_so_it_does_not_wind_up():
    servo = servo_module.ADRCServo(ROBOT)
    state = PlantState()
    servo.reset(0.0, 0.0)
    estimates, flags = [], []
    for k in range(100):  # no disturbance: the ESO, fed the clipped torque, keeps z2 = varpi = 0
        advance(
            state,
            servo,
            disturbances.NoDisturbance(),
            (),
            2.0,
            0.0,
            k * 0.01,
            1e-3,
            10,
            ROBOT,
            SCALAR_OPS,
            torque_limit=(1.0, 1.0),
        )
        estimates.append(servo.disturbance_estimate()[0])
        flags.append(state.saturated)
    assert sum(flags) >= 10
    assert max(abs(z) for z in estimates) < 1e-9
    assert state.v == pytest.approx(2.0, abs=1e-6)


def _step_response(name, true):
    servo = servo_module.SERVOS[name](ROBOT)
    state = PlantState()
    servo.reset(0.0, 0.0)
    v = []
    for k in range(1000):  # 1 s of a 1 m/s step, recorded at the inner step
        advance(
            state, servo, disturbances.NoDisturbance(), (), 1.0, 0.0, k * 1e-3, 1e-3, 1, ROBOT, SCALAR_OPS, plant=true
        )
        v.append(state.v)
    v = np.array(v)
    return (np.argmax(v >= 0.9) + 1) * 1e-3, v


def test_a_heavier_plant_slows_the_pi_servo_and_not_adrc():
    """The ESO takes the unmodelled inertia as part of the total disturbance; the PI loop's bandwidth falls
    with the mass. Measured: twice the mass and inertia leaves ADRC's 90 % rise time unchanged (within 5 %)
    and slows the PI's by 45 % or more."""
    heavy = plant_params(RobotParams(m=8.0, I0=5.0))
    rise = {}
    for name in ("adrc", "pi"):
        nominal, v_nominal = _step_response(name, None)
        slow, v_slow = _step_response(name, heavy)
        rise[name] = slow / nominal
    assert rise["adrc"] < 1.05
    assert rise["pi"] > 1.45
    assert rise["pi"] > rise["adrc"] + 0.3


def test_the_ideal_servo_moves_on_the_true_plants_offset():
    state = PlantState()
    true = plant_params(RobotParams(d=0.1, I0=2.0))
    advance(
        state,
        servo_module.IdealServo(ROBOT),
        disturbances.NoDisturbance(),
        (),
        0.0,
        1.0,
        0.0,
        1e-3,
        10,
        ROBOT,
        SCALAR_OPS,
        plant=true,
        torque_limit=(1.0, 1.0),
    )
    # Turning on the spot about the axle: o moves on a circle of radius d = 0.1, not the nominal 0.25.
    assert math.hypot(state.x + 0.1 - 0.1 * math.cos(0.01), state.y - 0.1 * math.sin(0.01)) < 1e-12
    assert state.saturated is False and state.tau_l == 0.0


def test_servo_noise_reaches_the_servo_not_the_plant():
    rng = np.random.default_rng(0)
    servo = servo_module.PIServo(ROBOT)
    state = PlantState(v=1.0)
    servo.reset(1.0, 0.0)
    noise = rng.normal(0.0, 0.05, size=(10, 2))
    advance(
        state, servo, disturbances.NoDisturbance(), (), 1.0, 0.0, 0.0, 1e-3, 10, ROBOT, SCALAR_OPS, servo_noise=noise
    )
    # The PI integral integrates the error the servo saw: the command minus the true velocity minus the noise.
    assert servo.get_state()[0] == pytest.approx(-1e-3 * noise[:, 0].sum(), abs=1e-5)
    with pytest.raises(ValueError, match="servo_noise must have shape"):
        advance(
            state,
            servo,
            disturbances.NoDisturbance(),
            (),
            1.0,
            0.0,
            0.0,
            1e-3,
            10,
            ROBOT,
            SCALAR_OPS,
            servo_noise=np.zeros((9, 2)),
        )


N_LANES = 6
LANE_ROBOTS = [
    RobotParams(
        m=4.0 * (1 + 0.1 * k),
        I0=2.5 * (1 + 0.08 * k),
        r=0.1 * (1 - 0.02 * k),
        L=0.3 * (1 + 0.03 * k),
        d=0.25 * (1 - 0.04 * k),
    )
    for k in range(N_LANES)
]
DISTURBANCES = [disturbances.PaperDisturbance(), disturbances.RandomDisturbance(), disturbances.NoDisturbance()]


def _lane_setup(name, disturbance):
    rng = np.random.default_rng(1)
    params = (
        np.stack([disturbance.sample_parameters(np.random.default_rng(k)) for k in range(N_LANES)], axis=1)
        if disturbance.sample_parameters(rng).size
        else np.zeros((0, N_LANES))
    )
    noise = rng.normal(0.0, 0.02, size=(200, N_LANES, 10, 2))
    return params, noise


def _array_run(name, disturbance, use_kernel, options):
    params, noise = _lane_setup(name, disturbance)
    servo = servo_module.SERVOS[name](ROBOT, ops=np)
    state = PlantState(*(np.zeros(N_LANES) for _ in range(9)))
    state.v[:], state.w[:] = np.linspace(0.0, 1.0, N_LANES), np.linspace(-0.5, 0.5, N_LANES)
    servo.reset(state.v.copy(), state.w.copy())
    fast = kernel.KernelPlant(servo, disturbance, ROBOT) if use_kernel else None
    t = np.zeros(N_LANES)
    sat = np.zeros(N_LANES, bool)
    for k in range(200):
        v_c, w_c = np.full(N_LANES, 1.5 + 0.5 * math.sin(0.05 * k)), np.linspace(-1.0, 1.0, N_LANES)
        kwargs = dict(options)
        if options.get("servo_noise") is not None:
            kwargs["servo_noise"] = noise[k]
        if options.get("servo_noise") == "block" and fast is not None:
            # The vector env's way: each lane reads its own row (here a different one per lane) of a block in place.
            rows = (k + np.arange(N_LANES)) % noise.shape[0]
            block = np.zeros((N_LANES, noise.shape[0], 10, 2))
            block[np.arange(N_LANES), rows] = noise[k]
            kwargs["servo_noise"], kwargs["noise_phase"] = block, rows
        if fast is not None:
            fast.advance(state, params, v_c, w_c, t, 1e-3, 10, **kwargs)
        else:
            advance(state, servo, disturbance, tuple(params), v_c, w_c, t, 1e-3, 10, ROBOT, np, **kwargs)
        sat |= state.saturated
        t = t + 0.01
    values = np.array(
        [getattr(state, f) for f in ("x", "y", "theta", "v", "w", "tau1", "tau2", "varpi1", "varpi2", "tau_l", "tau_r")]
    )
    return values, np.array(servo.get_state()), sat


OPTION_SETS = {
    "off": {},
    "plant": {"plant": stack_plant_params(LANE_ROBOTS)},
    "limit": {"torque_limit": (3.0, 2.5)},
    "noise": {"servo_noise": True},
    "all": {"plant": stack_plant_params(LANE_ROBOTS), "torque_limit": (3.0, 2.5), "servo_noise": True},
    "all, noise block": {"plant": stack_plant_params(LANE_ROBOTS), "torque_limit": (3.0, 2.5), "servo_noise": "block"},
}


@pytest.mark.skipif(not kernel.AVAILABLE, reason="numba not installed")
@pytest.mark.parametrize("options", list(OPTION_SETS))
@pytest.mark.parametrize("disturbance", DISTURBANCES, ids=lambda d: type(d).__name__)
@pytest.mark.parametrize("name", ["adrc", "pi"])
def test_kernel_and_numpy_path_agree_with_every_option(name, disturbance, options):
    slow = _array_run(name, disturbance, False, OPTION_SETS[options])
    fast = _array_run(name, disturbance, True, OPTION_SETS[options])
    assert np.allclose(fast[0], slow[0], rtol=1e-12, atol=1e-12)
    assert np.allclose(fast[1], slow[1], rtol=1e-12, atol=1e-12)
    assert np.array_equal(fast[2], slow[2])
    if options in ("limit", "all", "all, noise block"):
        assert fast[2].any()
        assert np.all(np.abs(fast[0][9]) <= 3.0) and np.all(np.abs(fast[0][10]) <= 2.5)


@pytest.mark.skipif(not kernel.AVAILABLE, reason="numba not installed")
def test_the_kernel_checks_its_inputs_again_when_they_change():
    """The state's and true plants' arrays are checked once per set of arrays; a new, wrong one is still named."""
    disturbance = disturbances.PaperDisturbance()
    servo = servo_module.SERVOS["adrc"](ROBOT, ops=np)
    state = PlantState(*(np.zeros(N_LANES) for _ in range(9)))
    servo.reset(state.v.copy(), state.w.copy())
    fast = kernel.KernelPlant(servo, disturbance, ROBOT)
    plant = stack_plant_params(LANE_ROBOTS)
    step = dict(
        params=np.zeros((0, N_LANES)),
        v_c=np.ones(N_LANES),
        w_c=np.zeros(N_LANES),
        t0=np.zeros(N_LANES),
        dt=1e-3,
        substeps=2,
    )
    fast.advance(state, plant=plant, **step)
    state.x = np.zeros(N_LANES, dtype=np.float32)
    with pytest.raises(TypeError, match="PlantState.x"):
        fast.advance(state, plant=plant, **step)
    state.x = np.zeros(N_LANES)
    with pytest.raises(ValueError, match="plant.m"):
        fast.advance(state, plant=plant._replace(m=np.ones(N_LANES + 1)), **step)
    block = np.zeros((N_LANES, 4, 2, 2))
    with pytest.raises(ValueError, match="noise_phase"):
        fast.advance(state, servo_noise=block, noise_phase=np.full(N_LANES, 4), **step)
    with pytest.raises(ValueError, match="servo_noise"):
        fast.advance(state, servo_noise=block[:, :, :1], noise_phase=np.zeros(N_LANES, int), **step)


@pytest.mark.parametrize("name", ["adrc", "pi"])
def test_lanes_of_the_array_path_equal_single_float_robots_with_every_option(name):
    disturbance = disturbances.PaperDisturbance()
    values, z, _ = _array_run(name, disturbance, False, OPTION_SETS["all"])
    _, noise = _lane_setup(name, disturbance)
    for k in (0, N_LANES - 1):
        servo = servo_module.SERVOS[name](ROBOT)
        state = PlantState(v=float(np.linspace(0.0, 1.0, N_LANES)[k]), w=float(np.linspace(-0.5, 0.5, N_LANES)[k]))
        servo.reset(state.v, state.w)
        for step in range(200):
            v_c, w_c = 1.5 + 0.5 * math.sin(0.05 * step), float(np.linspace(-1.0, 1.0, N_LANES)[k])
            advance(
                state,
                servo,
                disturbance,
                (),
                v_c,
                w_c,
                step * 0.01,
                1e-3,
                10,
                ROBOT,
                SCALAR_OPS,
                plant=plant_params(LANE_ROBOTS[k]),
                torque_limit=(3.0, 2.5),
                servo_noise=noise[step, k],
            )
        got = [
            getattr(state, f)
            for f in ("x", "y", "theta", "v", "w", "tau1", "tau2", "varpi1", "varpi2", "tau_l", "tau_r")
        ]
        assert np.allclose(got, values[:, k], rtol=1e-11, atol=1e-11)
        assert np.allclose(servo.get_state(), z[:, k], rtol=1e-11, atol=1e-11)


def test_lane_noise_draws_each_lanes_blocks_as_draw_noise_block():
    """The compiled noise blocks are rules.draw_noise_block's, bit for bit, lane by lane, and each generator ends
    where numpy's own draws leave it; lanes not asked for draw nothing."""
    if not kernel.AVAILABLE:
        pytest.skip("numba not installed")
    from wmr_gym import rules

    settings = rules.make_settings([], observation_noise=(0.01, 0.02, 0.03, 0.04, 0.05), servo_noise=(0.005, 0.006))
    gens = [np.random.default_rng(10 + i) for i in range(5)]
    noise = kernel.LaneNoise(gens, settings.observation_noise, settings.servo_noise, rules.NOISE_SIGMAS)
    observation = np.zeros((5, rules.NOISE_BLOCK, 5))
    servo_noise = np.zeros((5, rules.NOISE_BLOCK, settings.substeps, 2))
    noise.draw(np.array([0, 2, 3, 4]), observation, servo_noise)
    twins = [np.random.default_rng(10 + i) for i in range(5)]
    for i, twin in enumerate(twins):
        if i == 1:
            assert not observation[i].any() and not servo_noise[i].any()
            continue
        expected_observation, expected_servo = rules.draw_noise_block(settings, twin)
        assert np.array_equal(observation[i], expected_observation)
        assert np.array_equal(servo_noise[i], expected_servo)
    assert np.abs(servo_noise).max() <= rules.NOISE_SIGMAS * 0.006
    assert all(np.array_equal(g.random(4), t.random(4)) for g, t in zip(gens, twins))
    # A new episode's generator replaces a lane's.
    noise.set_generator(1, np.random.default_rng(99))
    noise.draw(np.array([1]), observation, None)
    assert np.array_equal(observation[1], rules.draw_noise_block(settings, np.random.default_rng(99))[0])


def test_plant_state_zeros_has_an_array_for_every_field():
    state = PlantState.zeros(3)
    assert all(isinstance(v, np.ndarray) and v.shape == (3,) for v in vars(state).values())
    assert state.saturated.dtype == bool and state.tau_l.dtype == np.float64
    assert len({id(v) for v in vars(state).values()}) == len(vars(state))  # no two fields share memory


def _env_velocity_iae(inner_loop, plant_robot):
    """``int |v_c - v| dt`` over the first second of a 1 m/s step from rest, at the control steps."""
    kwargs = {} if plant_robot is None else {"plant_robot": plant_robot}
    env = WMRTrackEnv(
        scenario="regulation",
        disturbance="none",
        inner_loop=inner_loop,
        initial_pose=(0, 0, 0),
        max_tracking_error=100.0,
        **kwargs,
    )
    env.reset(seed=0)
    v = np.array([info["velocity"][0] for info in _hold(env, 1.0, 0.0, 100)])
    return float(np.sum(np.abs(1.0 - v)) * env.control_dt)


def test_through_the_env_a_heavier_plant_slows_the_pi_servo_more_than_adrc():
    """A known answer, measured on the env: 50 % more mass and inertia than the nominal model the
    servos are tuned for. ADRC's ESO absorbs the model error and keeps its step response (velocity IAE +5 %);
    the PI loop's bandwidth falls with the mass (+45 %)."""
    heavy = RobotParams(m=6.0, I0=3.75)
    slowdown = {name: _env_velocity_iae(name, heavy) / _env_velocity_iae(name, None) for name in ("adrc", "pi")}
    assert slowdown["adrc"] < 1.1
    assert slowdown["pi"] > 1.35
