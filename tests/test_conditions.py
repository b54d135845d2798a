"""The robustness conditions of WMRTrack-v0 (model mismatch, noise, delay, torque limits) as the env applies
them: off means absent, known answers, statistics of the noise, the draws, bad input and the checkers."""

import warnings

import numpy as np
import pytest

from wmr_gym import WMRTrackEnv
from wmr_gym.model import RobotParams
from wmr_gym.rules import RANDOMIZED_PARAMETERS

EVERY_OPTION = dict(
    robot_randomization=0.2,
    observation_noise=[0.02, 0.02, 0.01, 0.05, 0.05],
    servo_noise=0.02,
    action_delay=2,
    torque_limit=6.0,
)


def _run(env, actions, seed=0):
    obs, info = env.reset(seed=seed)
    out = [(obs, 0.0, info["pose"])]
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        out.append((obs, reward, info["pose"]))
        if terminated or truncated:
            break
    return out


def test_every_option_at_its_off_value_is_the_paper_plant_bit_for_bit():
    off = dict(
        plant_robot=None,
        robot_randomization=0.0,
        observation_noise=0.0,
        servo_noise=[0.0, 0.0],
        action_delay=0,
        torque_limit=None,
        command_history=0,
    )
    actions = np.random.default_rng(0).uniform(-1, 1, (400, 2)).astype(np.float32)
    for scenario in ("circle", "random"):
        a = _run(WMRTrackEnv(scenario=scenario, disturbance="random", **off), actions)
        b = _run(WMRTrackEnv(scenario=scenario, disturbance="random"), actions)
        assert len(a) == len(b)
        for x, y in zip(a, b):
            for u, v in zip(x, y):
                assert np.array_equal(u, v)


@pytest.mark.parametrize("delay", [1, 3, 5])
def test_a_delay_of_k_steps_shifts_the_ideal_robots_path_by_k_steps(delay):
    kwargs = dict(scenario="random", disturbance="none", inner_loop="ideal", duration=2.0)
    actions = np.random.default_rng(1).uniform(-1, 1, (150, 2)).astype(np.float32)
    now = [p for _, _, p in _run(WMRTrackEnv(**kwargs), actions)]
    late = [p for _, _, p in _run(WMRTrackEnv(action_delay=delay, **kwargs), actions)]
    # The first k steps apply the stop command: the robot waits where it starts.
    for k in range(delay + 1):
        assert np.array_equal(late[k], now[0])
    for k in range(len(now) - delay):
        assert np.array_equal(late[k + delay], now[k])


def test_the_torque_limit_holds_and_is_flagged():
    env = WMRTrackEnv(scenario="circle", torque_limit=(3.0, 4.0))
    env.reset(seed=0)
    flagged = 0
    for _ in range(300):
        _, _, _, _, info = env.step(np.array([1.0, 0.3], np.float32))
        torque = np.abs(info["wheel_torques"])
        assert torque[0] <= 3.0 + 1e-12 and torque[1] <= 4.0 + 1e-12
        flagged += info["torque_saturated"]
    assert flagged > 10  # a full-speed start from rest saturates
    free = WMRTrackEnv(scenario="circle")
    free.reset(seed=0)
    _, _, _, _, info = free.step(np.array([1.0, 0.3], np.float32))
    assert np.abs(info["wheel_torques"]).max() > 4.0 and not info["torque_saturated"]


def test_observation_noise_has_the_asked_spread_and_leaves_the_reward_alone():
    sigma = np.array([0.03, 0.03, 0.02, 0.05, 0.08])
    # On the reference and told to hold still: the error is tiny, so the pose noise shows in x_e, y_e as it is.
    kwargs = dict(scenario="regulation", disturbance="none", initial_pose=(0.0, 0.0, 0.0), duration=20.0)
    actions = np.zeros((2000, 2), np.float32)
    clean, noisy = WMRTrackEnv(**kwargs), WMRTrackEnv(observation_noise=sigma, **kwargs)
    a, b = _run(clean, actions), _run(noisy, actions)
    diff = np.array([nb[0][:6] - ca[0][:6] for ca, nb in zip(a, b)], dtype=float)
    spread = diff.std(axis=0)
    # x_e, y_e, sin theta_e (~ theta noise), v, w; 2001 samples: a tolerance of 10 % is 4.5 standard errors.
    np.testing.assert_allclose(spread[[0, 1, 2, 4, 5]], sigma[[0, 1, 2, 3, 4]], rtol=0.1)
    assert np.abs(diff.mean(axis=0)[[0, 1, 4, 5]]).max() < 0.2 * sigma.min()
    assert [r for _, r, _ in a] == [r for _, r, _ in b]
    assert all(np.array_equal(x[2], y[2]) for x, y in zip(a, b))


def test_servo_noise_moves_the_robot_through_the_servo_only():
    kwargs = dict(scenario="circle", duration=3.0)
    actions = np.full((300, 2), 0.3, np.float32)
    clean = _run(WMRTrackEnv(**kwargs), actions)
    noisy = _run(WMRTrackEnv(servo_noise=0.05, **kwargs), actions)
    gap = max(np.abs(x[2] - y[2]).max() for x, y in zip(clean, noisy))
    assert 1e-6 < gap < 0.05  # the ESO filters encoder noise: the path moves, a little


def test_randomized_plants_stay_in_range_differ_between_episodes_and_repeat_under_a_seed():
    spreads = {"m": 0.5, "I0": 0.3, "r": 0.1, "d": 0.1, "L": 0.2}
    base = RobotParams(m=4.5)
    env = WMRTrackEnv(plant_robot=base, robot_randomization=spreads, duration=0.05)
    draws = []
    for episode in range(40):
        _, info = env.reset(seed=7 if episode == 0 else None)
        draws.append(info["plant_robot"])
    draws = np.array(draws)
    nominal = np.array([getattr(base, name) for name in RANDOMIZED_PARAMETERS])
    width = np.array([spreads[name] for name in RANDOMIZED_PARAMETERS])
    assert np.all(draws >= nominal * (1 - width)) and np.all(draws <= nominal * (1 + width))
    assert len({tuple(d) for d in draws}) == 40
    assert np.all(draws.max(axis=0) - draws.min(axis=0) > nominal * width)  # they fill the range
    _, again = env.reset(seed=7)
    assert np.array_equal(again["plant_robot"], draws[0])
    # The nominal robot is what the action map, bounds and reward use; the true plant is only in info.
    assert env.unwrapped.robot == RobotParams()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"robot_randomization": -0.1}, r"robot_randomization must be a relative spread"),
        ({"robot_randomization": 0.95}, r"robot_randomization must be a relative spread .* in \[0.0, 0.9\]"),
        ({"robot_randomization": {"mass": 0.1}}, r"robot_randomization has unknown parameter\(s\) \['mass'\]"),
        ({"robot_randomization": {"m": float("nan")}}, r"robot_randomization\['m'\] must be"),
        ({"robot_randomization": {"m": 0.9, "I0": 0.9}}, r"robot_randomization=.* can draw I0 <= m d\^2"),
        ({"robot_randomization": True}, r"robot_randomization must be"),
        ({"plant_robot": "heavy"}, r"plant_robot must be None, a wmr_gym.RobotParams or a mapping of its fields"),
        ({"observation_noise": -0.01}, r"observation_noise must be five finite numbers"),
        ({"observation_noise": [0.1, 0.1]}, r"observation_noise must be five finite numbers"),
        ({"observation_noise": float("nan")}, r"observation_noise must be five"),
        ({"servo_noise": [0.1, 0.1, 0.1]}, r"servo_noise must be two finite numbers"),
        ({"action_delay": 1.5}, r"action_delay must be a whole number >= 0"),
        ({"action_delay": -1}, r"action_delay must be a whole number >= 0"),
        ({"action_delay": True}, r"action_delay must be a whole number"),
        ({"torque_limit": 0.0}, r"torque_limit must be None or positive"),
        ({"torque_limit": -2.0}, r"torque_limit must be two finite numbers"),
        ({"torque_limit": [1.0, float("nan")]}, r"torque_limit must be two finite numbers"),
        ({"torque_limit": "5"}, r"torque_limit must be two finite numbers"),
    ],
)
def test_bad_robustness_arguments_raise_value_errors_naming_them(kwargs, match):
    with pytest.raises(ValueError, match=match):
        WMRTrackEnv(**kwargs)


def test_checkers_pass_with_every_option_on():
    from gymnasium.utils.env_checker import check_env as gym_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(WMRTrackEnv(scenario="random", **EVERY_OPTION), skip_render_check=True)
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_checker.check_env(WMRTrackEnv(scenario="random", **EVERY_OPTION))


def test_noisy_observations_stay_in_the_observation_space():
    env = WMRTrackEnv(scenario="random", observation_noise=[0.5, 0.5, 0.3, 1.0, 2.0], duration=5.0)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    for _ in range(500):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
        if terminated or truncated:
            break


def test_plant_robot_takes_a_mapping_of_robot_params_fields():
    """What a TOML, YAML or JSON config can hold: the named fields set, the others nominal; bad keys and values
    raise naming plant_robot."""
    from wmr_gym import RobotParams, WMRTrackEnv

    env = WMRTrackEnv(plant_robot={"m": 4.6, "I0": 2.875})
    assert env.settings.plant_robot == RobotParams(m=4.6, I0=2.875)
    for bad in ({"mass": 3.0}, {"m": -1.0}, {"m": "heavy"}):
        with pytest.raises(ValueError, match="plant_robot"):
            WMRTrackEnv(plant_robot=bad)
