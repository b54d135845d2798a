"""The env's API: registration, the checkers, spaces, info, bad input, determinism, rendering."""

import math
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

from wmr_gym import SCENARIOS, SERVOS, WMRTrackEnv
from wmr_gym.model import RobotParams, velocity_to_diamond

INFO_KEYS = {
    "t",
    "pose",
    "reference_pose",
    "tracking_error",
    "command",
    "constraint_value",
    "velocity",
    "wheel_torques",
    "disturbance",
}


def test_registered_with_and_without_import():
    env = gym.make("WMRTrack-v0")
    assert isinstance(env.unwrapped, WMRTrackEnv)
    # Without the import: a fresh interpreter that never imports wmr_gym itself.
    code = (
        "import gymnasium as gym; env = gym.make('wmr_gym:WMRTrack-v0', scenario='regulation'); "
        "print(type(env.unwrapped).__name__, env.unwrapped.scenario.name)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["WMRTrackEnv", "regulation"]


def test_human_rendering_paces_one_frame_per_control_step():
    assert WMRTrackEnv().metadata["render_fps"] == 100
    assert WMRTrackEnv(control_dt=0.05).metadata["render_fps"] == 20


def test_the_step_that_ends_an_episode_keeps_its_observation_in_the_space():
    class Shove:  # a huge push along x: the velocity leaves 10 a within one step
        def sample_parameters(self, np_random):
            return np.zeros(0)

        def force(self, t, theta, v_c, w_c, params, ops):
            return 1e5 + 0.0 * t, 0.0 * t, 0.0 * t

    env = WMRTrackEnv(scenario="regulation", disturbance=Shove(), inner_loop="pi", initial_pose=(0, 0, 0))
    env.reset(seed=0)
    obs, _, terminated, _, info = env.step(np.zeros(2, np.float32))
    assert terminated and abs(info["velocity"][0]) > 30
    assert env.observation_space.contains(obs)


@pytest.mark.parametrize("scenario", list(SCENARIOS))
@pytest.mark.parametrize("inner_loop", list(SERVOS))
def test_checkers_pass_without_warnings(scenario, inner_loop):
    from gymnasium.utils.env_checker import check_env as gym_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(WMRTrackEnv(scenario=scenario, inner_loop=inner_loop), skip_render_check=True)
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_checker.check_env(WMRTrackEnv(scenario=scenario, inner_loop=inner_loop), warn=True)


def test_checker_passes_in_velocity_mode():
    """Physical units are not a normalized Box, which the checker recommends; nothing else may warn."""
    from gymnasium.utils.env_checker import check_env as gym_check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gym_check_env(WMRTrackEnv(action_mode="velocity"), skip_render_check=True)
    assert [str(w.message) for w in caught if "symmetric and normalized" not in str(w.message)] == []


def test_spaces_and_observation_layout():
    env = WMRTrackEnv(preview_steps=5, preview_dt=0.2)
    assert env.action_space == gym.spaces.Box(-1, 1, (2,), np.float32)
    layout = env.observation_layout
    assert env.observation_space.shape == (layout.size,) == (18,)
    obs, info = env.reset(seed=0)
    fields = layout.unpack(obs)
    assert fields["tracking_error"] == pytest.approx(info["tracking_error"][:2], abs=1e-6)
    assert fields["theta_e"] == pytest.approx(info["tracking_error"][2], abs=1e-6)
    assert fields["reference_velocity"] == pytest.approx([1.0, 0.75])
    assert fields["preview"].shape == (5, 2)
    # The circle's w_r ramps down over [17, 18] s: check the preview against the formula at t + k * 0.2.
    for _ in range(1650):
        obs, *_ = env.step(np.zeros(2, np.float32))
    preview = layout.unpack(obs)["preview"]
    t = 16.5 + 0.2 * np.arange(1, 6)
    assert preview[:, 1] == pytest.approx(0.75 * np.clip(18 - t, 0, 1), abs=1e-6)
    assert layout.field_names()[:8] == ["x_e", "y_e", "sin_theta_e", "cos_theta_e", "v", "w", "v_r", "w_r"]


def test_info_has_every_key_with_physical_units():
    env = WMRTrackEnv()
    _, info = env.reset(seed=0)
    assert INFO_KEYS | {"disturbance_estimate"} <= set(info)
    a = np.array(velocity_to_diamond(1.0, 2.0, env.robot), np.float32)
    _, _, _, _, info = env.step(a)
    assert info["t"] == pytest.approx(0.01)
    assert info["command"] == pytest.approx([1.0, 2.0], abs=1e-6)
    assert info["constraint_value"] == pytest.approx(1 / 3 + 2 / 12, abs=1e-6)
    assert info["pose"].shape == info["reference_pose"].shape == info["tracking_error"].shape == (3,)
    assert not info["action_clipped"]
    assert "disturbance_estimate" not in WMRTrackEnv(inner_loop="pi").reset(seed=0)[1]


def test_reward_is_minus_the_integrated_stage_cost():
    env = WMRTrackEnv(scenario="regulation", disturbance="none", inner_loop="ideal", initial_pose=(1.0, 0.0, 0.0))
    env.reset(seed=0)
    _, reward, *_ = env.step(np.zeros(2, np.float32))
    # Zero command, zero reference velocity: u_e = 0, xi_e = (-1, 0) throughout the step.
    assert reward == pytest.approx(-0.01 * 0.1 * 1.0)


def test_out_of_range_actions_are_clipped_and_flagged():
    env = WMRTrackEnv()
    env.reset(seed=0)
    *_, info = env.step(np.array([1.5, -3.0], np.float32))
    assert info["action_clipped"]
    assert info["constraint_value"] == pytest.approx(1.0)


def test_velocity_mode_projects_onto_the_diamond_and_flags_it():
    env = WMRTrackEnv(action_mode="velocity")
    env.reset(seed=0)
    *_, info = env.step(np.array([1.0, 2.0], np.float32))
    assert not info["command_projected"]
    assert info["command"] == pytest.approx([1.0, 2.0], abs=1e-6)
    *_, info = env.step(np.array([3.0, 12.0], np.float32))
    assert info["command_projected"]
    assert info["constraint_value"] == pytest.approx(1.0)
    # Nearest point of the edge v/3 + w/12 = 1, along its normal (4, 1): (3, 12) - 12/17 (4, 1).
    assert info["command"] == pytest.approx([3 / 17, 192 / 17], abs=1e-5)


def test_truncated_at_the_duration():
    env = WMRTrackEnv(scenario="regulation", duration=0.05)
    env.reset(seed=0)
    flags = [env.step(np.zeros(2, np.float32))[2:4] for _ in range(5)]
    assert flags == [(False, False)] * 4 + [(False, True)]
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, np.float32))


def test_terminated_beyond_the_error_bound_with_a_penalty_for_the_time_left():
    env = WMRTrackEnv(
        scenario="regulation",
        inner_loop="ideal",
        disturbance="none",
        initial_pose=(0, 0, 0),
        max_tracking_error=0.05,
        duration=10.0,
    )
    env.reset(seed=0)
    for _ in range(1, 100):
        _, reward, terminated, truncated, info = env.step(np.array([1.0, 1.0], np.float32))
        if terminated:
            break
    assert terminated and not truncated
    assert np.hypot(*info["tracking_error"][:2]) > 0.05
    left = 10.0 - info["t"]
    assert reward < -0.1 * 0.05**2 * left


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"scenario": "mars"}, "scenario='mars' is not known; valid choices: .*circle"),
        ({"disturbance": "wind"}, "disturbance='wind' is not known; valid choices: .*paper"),
        ({"disturbance": 3}, "disturbance must be one of"),
        ({"inner_loop": "pid"}, "inner_loop='pid' is not known; valid choices: .*adrc"),
        ({"action_mode": "torque"}, "action_mode='torque' is not known"),
        ({"render_mode": "ascii"}, "render_mode='ascii' is not known"),
        ({"inner_dt": 0.003}, "inner_dt=0.003 must divide control_dt=0.01"),
        ({"control_dt": -0.01}, "control_dt must be a finite positive number"),
        ({"inner_dt": float("nan")}, "inner_dt must be a finite positive number"),
        ({"preview_dt": 0.015}, "control_dt=0.01 must divide preview_dt=0.015"),
        ({"preview_dt": 0.001}, "control_dt=0.01 > preview_dt=0.001: preview_dt must be at least control_dt"),
        ({"control_dt": 1}, "control_dt=1 > preview_dt=0.1"),
        (
            {"control_dt": 2, "preview_dt": 2},
            "control_dt=2 with inner_dt=0.001 would need 2000 inner steps per control",
        ),
        ({"preview_steps": 0}, "preview_steps must be a whole number >= 1"),
        ({"preview_steps": 2.5}, "preview_steps must be a whole number >= 1"),
        ({"duration": 0}, "duration must be a finite positive number"),
        ({"initial_pose": (1, 2)}, "initial_pose must be three finite numbers"),
        ({"initial_pose": (1, 2, np.inf)}, "initial_pose must be three finite numbers"),
        ({"initial_pose_noise": -1}, "initial_pose_noise must be"),
        ({"initial_pose_noise": [0.1, 0.2]}, "initial_pose_noise must be three finite numbers .* or one for all"),
        ({"duration": 0.025}, "duration=0.025 must be a whole number of control steps"),
        ({"initial_velocity": (1, 2, 3)}, "initial_velocity must be two finite numbers"),
        ({"robot": {"m": 4}}, "robot must be a wmr_gym.RobotParams"),
        ({"reward_weights": (0.1, 0.2)}, "reward_weights must be a wmr_gym.CostWeights"),
        ({"max_tracking_error": 0}, "max_tracking_error must be a finite positive number"),
    ],
)
def test_bad_arguments_raise_clear_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        WMRTrackEnv(**kwargs)


@pytest.mark.parametrize(
    "action, match",
    [
        (np.array([np.nan, 0.0]), "action must be finite"),
        (np.array([0.0, np.inf]), "action must be finite"),
        (np.zeros(3), r"action must have shape \(2,\)"),
        (np.zeros((2, 2)), r"action must have shape \(2,\)"),
        (np.zeros((1, 2)), r"action must have shape \(2,\)"),
    ],
)
def test_bad_actions_raise_clear_errors(action, match):
    env = WMRTrackEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def _rollout(env, seed, steps=300):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    out = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        out.append(np.concatenate([obs, [reward], info["pose"], info["disturbance"]]))
        if terminated or truncated:
            break
    return np.concatenate(out)


def test_same_seed_same_trajectory_to_the_last_bit():
    kwargs = dict(scenario="random", disturbance="random", initial_pose_noise=0.3)
    a = _rollout(WMRTrackEnv(**kwargs), seed=7)
    b = _rollout(WMRTrackEnv(**kwargs), seed=7)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, _rollout(WMRTrackEnv(**kwargs), seed=8))


def test_reset_re_initialises_everything():
    env = WMRTrackEnv(scenario="random", disturbance="random", initial_pose_noise=0.3)
    first = _rollout(env, seed=3)
    _rollout(env, seed=4)
    assert np.array_equal(_rollout(env, seed=3), first)
    # An unseeded reset after a seeded one continues the generator: a new draw, not a replay.
    assert not np.array_equal(_rollout(env, seed=None), first)


def test_servo_state_does_not_leak_between_episodes():
    env = WMRTrackEnv(scenario="regulation")
    _, info = env.reset(seed=0)
    for _ in range(500):
        env.step(np.array([0.5, 0.2], np.float32))
    _, info_again = env.reset(seed=0)
    assert np.array_equal(info_again["disturbance_estimate"], info["disturbance_estimate"])
    assert np.array_equal(info_again["pose"], info["pose"])


def test_rgb_array_render_draws_the_scene():
    env = gym.make("WMRTrack-v0", render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    for _ in range(20):
        env.step(np.array([0.5, 0.0], np.float32))
    frame = env.render()
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8
    assert frame.std() > 0 and not np.array_equal(first, frame)
    env.close()


def test_non_rendering_env_keeps_no_trail():
    env = WMRTrackEnv()
    env.reset(seed=0)
    for _ in range(10):
        env.step(np.zeros(2, np.float32))
    assert env.render_frame().trail == []


def test_custom_robot_changes_the_diamond():
    env = WMRTrackEnv(robot=RobotParams(a=2.0, d=0.5))
    env.reset(seed=0)
    *_, info = env.step(np.array([1.0, -1.0], np.float32))
    assert info["command"] == pytest.approx([0.0, 4.0])


def test_user_disturbance_object():
    class Push:
        def sample_parameters(self, np_random):
            return np.array([np_random.uniform(1.0, 2.0)])

        def force(self, t, theta, v_c, w_c, params, ops):
            return params[0], 0.0 * t, 0.0 * t

    env = WMRTrackEnv(scenario="regulation", disturbance=Push(), initial_pose=(0, 0, 0))
    _, info = env.reset(seed=0)
    *_, info = env.step(np.zeros(2, np.float32))
    assert info["disturbance"][0] < -0.25  # a push along +x decelerates in (6)'s sign convention
    assert math.isfinite(info["disturbance"][1])


@pytest.mark.parametrize("value", [float("nan"), 1e308 * 1e10])
def test_a_diverging_state_terminates_the_episode_with_a_finite_observation(value):
    class Diverging:
        def sample_parameters(self, np_random):
            return np.zeros(0)

        def force(self, t, theta, v_c, w_c, params, ops):
            return value, 0.0 * t, 0.0 * t

    env = WMRTrackEnv(disturbance=Diverging())
    env.reset(seed=0)
    obs, reward, terminated, truncated, _ = env.step(np.zeros(2, np.float32))
    assert terminated and not truncated
    assert env.observation_space.contains(obs) and math.isfinite(reward) and reward < 0


def test_docstring_example_runs():
    import doctest

    import wmr_gym.env

    assert doctest.testmod(wmr_gym.env).failed == 0


# --- the compiled inner loop (wmr_gym.kernel) against plant.advance on floats ---------------------------------

_EVERY_OPTION = dict(
    robot_randomization={"m": 0.3, "I0": 0.3, "r": 0.1, "d": 0.1, "L": 0.1},
    observation_noise=[0.02, 0.02, 0.01, 0.05, 0.05],
    servo_noise=0.02,
    action_delay=2,
    torque_limit=(4.0, 5.0),
)


def _run_backends(monkeypatch, steps, **kwargs):
    """The same episodes, actions and seeds on the compiled and on the float physics; the two runs' outputs."""
    pytest.importorskip("numba")
    envs = {}
    for flag in ("1", "0"):
        monkeypatch.setenv("WMR_GYM_NUMBA", flag)
        envs[flag] = WMRTrackEnv(**kwargs)
    assert (envs["1"].physics_backend, envs["0"].physics_backend) == ("numba", "python")
    runs = {}
    for flag, env in envs.items():
        rng = np.random.default_rng(3)
        out = [env.reset(seed=3)]
        for _ in range(steps):
            step = env.step(rng.uniform(-1.2, 1.2, 2).astype(np.float32))
            out.append(step)
            if step[2] or step[3]:
                out.append(env.reset())
        runs[flag] = out
    return runs["1"], runs["0"]


def _assert_close(a, b, where):
    if isinstance(a, dict):
        assert set(a) == set(b), where
        for key in a:
            _assert_close(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_close(x, y, f"{where}[{i}]")
    else:
        x, y = np.asarray(a), np.asarray(b)
        assert x.dtype == y.dtype and x.shape == y.shape, where
        np.testing.assert_allclose(x.astype(float), y.astype(float), rtol=1e-9, atol=1e-11, err_msg=where)


@pytest.mark.parametrize("inner_loop", ["adrc", "pi"])
@pytest.mark.parametrize("disturbance", ["paper", "none", "random"])
def test_compiled_and_float_physics_agree(monkeypatch, inner_loop, disturbance):
    fast, slow = _run_backends(
        monkeypatch,
        60,
        scenario="random",
        inner_loop=inner_loop,
        disturbance=disturbance,
        duration=0.25,
        initial_pose_noise=0.2,
    )
    _assert_close(fast, slow, f"{inner_loop}, {disturbance}")


@pytest.mark.parametrize("inner_loop", ["adrc", "pi"])
def test_compiled_and_float_physics_agree_with_every_option(monkeypatch, inner_loop):
    fast, slow = _run_backends(
        monkeypatch,
        300,
        scenario="random",
        inner_loop=inner_loop,
        disturbance="random",
        duration=1.5,
        initial_pose_noise=0.2,
        plant_robot=RobotParams(m=5.0, I0=2.2),
        **_EVERY_OPTION,
    )
    _assert_close(fast, slow, inner_loop)
    assert any(step[4]["torque_saturated"] for step in fast if len(step) == 5)


def test_compiled_physics_pickles_and_continues_alike():
    import pickle

    env = WMRTrackEnv(scenario="circle", **_EVERY_OPTION)
    env.reset(seed=1)
    for _ in range(20):
        env.step(np.array([0.3, -0.2], np.float32))
    copy = pickle.loads(pickle.dumps(env))
    assert copy.physics_backend == env.physics_backend
    for _ in range(20):
        a = np.array([0.1, 0.4], np.float32)
        x, y = env.step(a), copy.step(a)
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1] == y[1]


def test_ideal_servo_and_user_disturbances_keep_the_float_physics():
    class Push:
        def sample_parameters(self, np_random):
            return np.zeros(0)

        def force(self, t, theta, v_c, w_c, params, ops):
            return 0.0 * t, 0.0 * t, 0.0 * t

    assert WMRTrackEnv(disturbance=Push()).physics_backend == "python"
    assert WMRTrackEnv(inner_loop="ideal").physics_backend == "python"


def test_command_history_appends_the_last_commands_given() -> None:
    """The observation option command_history = K: the env's observation, then the last K commands given, oldest
    first, as normalized actions (clipped; the projected command's in velocity mode; before the delay), zero at
    reset; off (0) it is the paper's observation."""
    import gymnasium as gym

    from baselines.mpc import ADRCMPCPolicy
    from wmr_gym.model import diamond_to_velocity, project_onto_diamond, velocity_to_diamond

    kwargs = dict(scenario="random", disturbance="random", action_delay=2)
    plain = gym.make("WMRTrack-v0", **kwargs)
    env = gym.make("WMRTrack-v0", command_history=3, **kwargs)
    layout = env.unwrapped.observation_layout
    assert layout.size == plain.unwrapped.observation_layout.size + 6 == env.observation_space.shape[0]
    assert layout.field_names()[-2:] == ["s1[-1]", "s2[-1]"]
    a, _ = plain.reset(seed=3)
    b, _ = env.reset(seed=3)
    np.testing.assert_array_equal(b[: a.size], a)
    assert not b[layout.commands].any()
    mpc = ADRCMPCPolicy.from_env(env)
    assert np.array_equal(mpc.predict(b)[0], ADRCMPCPolicy.from_env(plain).predict(a)[0])  # it reads its fields
    actions = np.random.default_rng(1).uniform(-1.3, 1.3, (12, 2)).astype(np.float32)
    for t, action in enumerate(actions):
        a, *_ = plain.step(action)
        b, *_ = env.step(action)
        np.testing.assert_array_equal(b[: a.size], a)
        given = np.clip(actions[max(0, t - 2) : t + 1], -1, 1)
        expected = np.zeros((3, 2), np.float32)
        expected[3 - len(given) :] = given
        np.testing.assert_allclose(layout.unpack(b)["commands"], expected, atol=1e-6)
        assert env.observation_space.contains(b)
    b, _ = env.reset(seed=4)
    assert not b[layout.commands].any()
    velocity = gym.make("WMRTrack-v0", command_history=1, action_mode="velocity")
    velocity.reset(seed=0)
    obs, *_ = velocity.step(np.array([3.0, 12.0], np.float32))  # outside the diamond: projected
    robot = velocity.unwrapped.robot
    v, w = project_onto_diamond(3.0, 12.0, robot)
    np.testing.assert_allclose(obs[-2:], velocity_to_diamond(v, w, robot), atol=1e-6)
    np.testing.assert_allclose(diamond_to_velocity(*obs[-2:], robot), (v, w), atol=1e-5)
    with pytest.raises(ValueError, match="command_history"):
        gym.make("WMRTrack-v0", command_history=-1)


def test_observe_torque_limit_appends_the_inverse_of_the_smaller_wheels_limit() -> None:
    """The observation option observe_torque_limit: the observation (with any command history), then 1 / tau_max
    of the smaller wheel's limit, 0 without one, every step; off it is the paper's observation."""
    import gymnasium as gym

    kwargs = dict(scenario="random", disturbance="random", torque_limit=(4.0, 2.5), command_history=2)
    plain = gym.make("WMRTrack-v0", **kwargs)
    env = gym.make("WMRTrack-v0", observe_torque_limit=True, **kwargs)
    layout = env.unwrapped.observation_layout
    assert layout.size == plain.unwrapped.observation_layout.size + 1 == env.observation_space.shape[0]
    assert layout.field_names()[-3:] == ["s1[-1]", "s2[-1]", "1/tau_max"]
    a, _ = plain.reset(seed=5)
    b, _ = env.reset(seed=5)
    for t in range(20):
        np.testing.assert_array_equal(b[: a.size], a)
        assert b[-1] == np.float32(1 / 2.5) and layout.unpack(b)["inverse_torque_limit"] == b[-1]
        assert env.observation_space.contains(b)
        action = np.float32([0.3, -0.8 + 0.1 * t])
        a, *_ = plain.step(action)
        b, *_ = env.step(action)
    free = gym.make("WMRTrack-v0", observe_torque_limit=True)
    obs, _ = free.reset(seed=0)
    assert obs[-1] == 0.0 and free.observation_space.high[-1] == 1.0
    weak = gym.make("WMRTrack-v0", observe_torque_limit=True, torque_limit=0.5)
    assert weak.reset(seed=0)[0][-1] == 2.0 == weak.observation_space.high[-1]
    with pytest.raises(ValueError, match="observe_torque_limit must be True or False"):
        gym.make("WMRTrack-v0", observe_torque_limit="yes")
