"""ADRC+MPC with a command-rate governor (baselines.rate_governor)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import wmr_gym  # noqa: F401
from baselines.policies import make_baseline
from baselines.rate_governor import RateGovernedMPCPolicy, command_rate_limits
from wmr_gym.model import RobotParams, diamond_to_velocity


def test_the_rate_limits_are_half_of_what_the_torque_accelerates_by_in_a_step() -> None:
    # Hand-computed for the paper's robot at 2 N m a wheel: force 2 x 2 / 0.1 = 40 N on 4 kg is 10 m/s^2; moment
    # 2 x 0.3 x 2 / 0.1 = 12 N m on I0 - m d^2 = 2.25 kg m^2 is 5.33 rad/s^2; half of each over 10 ms.
    limits = command_rate_limits(2.0, RobotParams(), 0.01, 0.5)
    np.testing.assert_allclose(limits, [0.05, 0.5 * 0.01 * 12 / 2.25])


def test_the_command_moves_at_most_the_limits_and_follows_the_plan_within_them() -> None:
    env = gym.make("WMRTrack-v0", scenario="regulation", torque_limit=2.0)
    policy = make_baseline("adrc-mpc-governor", env)
    plain = make_baseline("adrc-mpc", env)
    robot = env.unwrapped.robot
    obs, _ = env.reset(seed=0)
    last = np.zeros(2)
    within = 0
    for t in range(1500):
        action, _ = policy.predict(obs, episode_start=t == 0)
        planned, _ = plain.predict(obs, episode_start=t == 0)
        command = np.array(diamond_to_velocity(float(action[0]), float(action[1]), robot))
        wanted = np.array(diamond_to_velocity(float(planned[0]), float(planned[1]), robot))
        assert np.all(np.abs(command - last) <= policy.rate_limits + 1e-6)
        if np.all(np.abs(wanted - last) < policy.rate_limits - 1e-6):
            np.testing.assert_allclose(command, wanted, atol=1e-5)
            within += 1
        last = command
        obs, *_ = env.step(action)
    assert within > 300  # once the start is past, the plan's steps fit


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"torque_limit": -1.0}, "torque_limit"),
        ({"torque_limit": "2"}, "torque_limit"),
        ({"headroom": 0.0}, "headroom"),
    ],
)
def test_bad_settings_are_refused_by_name(kwargs, match) -> None:
    settings = {"torque_limit": 2.0, "headroom": 0.5, **kwargs}
    with pytest.raises(ValueError, match=match):
        RateGovernedMPCPolicy(None, settings["torque_limit"], RobotParams(), 0.01, settings["headroom"])


def test_with_the_command_history_the_limit_holds_against_the_command_given() -> None:
    # Another controller drove (a DAgger student): the governor moves from the command the robot was given.
    env = gym.make("WMRTrack-v0", scenario="random", torque_limit=2.0, command_history=1)
    robot = env.unwrapped.robot
    obs, _ = env.reset(seed=2)
    given = np.array([0.4, -0.3], np.float32)
    for _ in range(3):
        obs, *_ = env.step(given)
    policy = make_baseline("adrc-mpc-governor", env)
    action, _ = policy.predict(obs, episode_start=True)
    last = np.array(diamond_to_velocity(float(given[0]), float(given[1]), robot))
    command = np.array(diamond_to_velocity(float(action[0]), float(action[1]), robot))
    assert np.all(np.abs(command - last) <= policy.rate_limits + 1e-6)
    assert np.any(np.abs(command) > policy.rate_limits)  # not from the stop command


def test_the_aware_baseline_is_the_three_nested() -> None:
    from baselines.delay_compensation import DelayCompensatedMPCPolicy
    from baselines.mpc import ADRCMPCPolicy
    from baselines.pose_filter import FilteredMPCPolicy

    kwargs = dict(action_delay=2, observation_noise=0.02, torque_limit=4.0, command_history=2, duration=0.3)
    env = gym.make("WMRTrack-v0", scenario="random", disturbance="random", **kwargs)
    base = env.unwrapped
    aware = make_baseline("adrc-mpc-aware", env)
    governed = RateGovernedMPCPolicy(
        ADRCMPCPolicy.from_env(env), 4.0, base.robot, base.control_dt, layout=base.observation_layout
    )
    delayed = DelayCompensatedMPCPolicy(governed, 2, base.robot, base.observation_layout, base.control_dt)
    nested = FilteredMPCPolicy(delayed, [0.02, 0.02, 0.02], base.robot, base.observation_layout, base.control_dt)
    obs, _ = env.reset(seed=3)
    for t in range(30):
        x, _ = aware.predict(obs, episode_start=t == 0)
        np.testing.assert_array_equal(x, nested.predict(obs, episode_start=t == 0)[0])
        obs, *_ = env.step(x)


def test_without_a_command_history_the_aware_baseline_remembers_the_commands_it_gave() -> None:
    # The governor sits inside the delay's prediction, so the commands taken as in flight are the governed ones.
    env = gym.make("WMRTrack-v0", scenario="regulation", action_delay=3, torque_limit=2.0, duration=0.5)
    aware = make_baseline("adrc-mpc-aware", env)
    delayed = aware.mpc
    obs, _ = env.reset(seed=0)
    given = []
    for t in range(20):
        action, _ = aware.predict(obs, episode_start=t == 0)
        given.append(action)
        obs, *_ = env.step(action)
    np.testing.assert_allclose(delayed.commands_in_flight[0], np.array(given[-3:]), atol=1e-6)
    assert delayed.history_needed == 3 and aware.history_needed == 3


def test_moving_from_the_measured_velocity_reads_it_from_the_observation_alone() -> None:
    """With move_from="velocity" the command is the plan clipped to the rate limits around the measured (v, w):
    a function of the observation, whatever was given before, and no command history is needed."""
    env = gym.make("WMRTrack-v0", scenario="regulation", torque_limit=2.0)
    policy = RateGovernedMPCPolicy.from_env(env, headroom=1.0, move_from="velocity")
    plain = make_baseline("adrc-mpc", env)
    robot = env.unwrapped.robot
    layout = env.unwrapped.observation_layout
    assert policy.history_needed == 0
    obs, _ = env.reset(seed=0)
    for t in range(200):
        action, _ = policy.predict(obs, episode_start=t == 0)
        planned, _ = plain.predict(obs, episode_start=t == 0)
        measured = obs[layout.velocity].astype(np.float64)
        wanted = np.array(diamond_to_velocity(float(planned[0]), float(planned[1]), robot))
        expected = measured + np.clip(wanted - measured, -policy.rate_limits, policy.rate_limits)
        command = np.array(diamond_to_velocity(float(action[0]), float(action[1]), robot))
        np.testing.assert_allclose(command, expected, atol=1e-5)
        obs, *_ = env.step(action)
    with pytest.raises(ValueError, match="move_from"):
        RateGovernedMPCPolicy(None, 2.0, RobotParams(), 0.01, move_from="plan")
    with pytest.raises(ValueError, match="layout"):
        RateGovernedMPCPolicy(None, 2.0, RobotParams(), 0.01, move_from="velocity")
