"""ADRC+MPC with delay compensation (baselines.delay_compensation)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import wmr_gym  # noqa: F401
from baselines.delay_compensation import DelayCompensatedMPCPolicy, predict_observation
from baselines.mpc import ADRCMPCPolicy
from wmr_gym.model import RobotParams, velocity_to_diamond
from wmr_gym.observation import ObservationLayout

ROBOT = RobotParams()
LAYOUT = ObservationLayout(30, 0.1)
H = 0.01


def straight_observation(x_e: float = 0.0, y_e: float = 0.0, v_r: float = 1.0) -> np.ndarray:
    obs = np.zeros(LAYOUT.size)
    obs[LAYOUT.tracking_error] = x_e, y_e
    obs[LAYOUT.heading_error] = 0.0, 1.0
    obs[LAYOUT.reference_velocity] = v_r, 0.0
    obs[LAYOUT.preview] = np.tile([v_r, 0.0], LAYOUT.preview_steps)
    return obs


def normalized(v: float, w: float) -> list[float]:
    return [float(c) for c in velocity_to_diamond(v, w, ROBOT)]


def test_no_commands_in_flight_is_the_observation_itself() -> None:
    obs = straight_observation(0.3, -0.2)
    np.testing.assert_array_equal(predict_observation(obs, np.zeros((0, 2)), ROBOT, LAYOUT, H), obs)


def test_a_robot_that_stops_falls_behind_a_reference_by_v_r_k_h() -> None:
    # Hand-computed: a straight reference at 1 m/s, the robot on it and stopped for 5 steps: the reference moves
    # 5 h v_r = 0.05 m ahead along the robot's x axis, no lateral or heading error.
    ahead = predict_observation(straight_observation(), np.zeros((5, 2)), ROBOT, LAYOUT, H)
    np.testing.assert_allclose(ahead[LAYOUT.tracking_error], [0.05, 0.0], atol=1e-12)
    np.testing.assert_allclose(ahead[LAYOUT.heading_error], [0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(ahead[LAYOUT.velocity], [0.0, 0.0])
    # Following the reference's own command keeps the error where it is.
    same = predict_observation(straight_observation(0.1), np.tile(normalized(1.0, 0.0), (5, 1)), ROBOT, LAYOUT, H)
    np.testing.assert_allclose(same[LAYOUT.tracking_error], [0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(same[LAYOUT.velocity], [1.0, 0.0], atol=1e-12)


def test_the_preview_moves_k_h_ahead() -> None:
    obs = straight_observation()
    obs[LAYOUT.reference_velocity] = 0.0, 0.0
    obs[LAYOUT.preview] = np.repeat(np.arange(1, LAYOUT.preview_steps + 1) * 0.1, 2)  # v_r = w_r = t
    ahead = predict_observation(obs, np.zeros((5, 2)), ROBOT, LAYOUT, H)
    np.testing.assert_allclose(ahead[LAYOUT.reference_velocity], [0.05, 0.05], atol=1e-12)
    preview = ahead[LAYOUT.preview].reshape(-1, 2)
    np.testing.assert_allclose(preview[:-1, 0], np.arange(1, LAYOUT.preview_steps) * 0.1 + 0.05, atol=1e-12)
    assert preview[-1, 0] == pytest.approx(3.0)  # held at the preview's end


def test_with_a_known_history_it_is_the_plain_mpc_from_the_propagated_state() -> None:
    env = gym.make("WMRTrack-v0", scenario="random", disturbance="random", action_delay=3)
    obs, _ = env.reset(seed=4)
    policy = DelayCompensatedMPCPolicy.from_env(env)
    assert policy.delay == 3
    history = np.array([normalized(0.5, 0.1), normalized(0.6, -0.2), normalized(0.7, 0.0)])
    policy.reset(1)
    policy.commands_in_flight[0] = history
    action, _ = policy.predict(obs)
    plain = ADRCMPCPolicy.from_env(env)
    expected, _ = plain.predict(
        predict_observation(
            obs, history, env.unwrapped.robot, env.unwrapped.observation_layout, env.unwrapped.control_dt
        )
    )
    np.testing.assert_array_equal(action, expected)
    np.testing.assert_allclose(policy.commands_in_flight[0], [*history[1:], action])
    # A new episode starts with the stop command in flight.
    policy.predict(obs, episode_start=True)
    np.testing.assert_array_equal(policy.commands_in_flight[0, :2], np.zeros((2, 2)))


def test_with_the_command_history_it_reads_the_commands_in_flight_from_the_observation() -> None:
    # Another controller drives (a DAgger student): the commands in flight are the ones the robot was given, which
    # the observation's command history holds, not the policy's own.
    env = gym.make("WMRTrack-v0", scenario="random", disturbance="random", action_delay=3, command_history=4)
    obs, _ = env.reset(seed=4)
    given = [np.array(normalized(0.2 * k, 0.1 * (-1) ** k), np.float32) for k in range(1, 7)]
    for action in given:
        obs, *_ = env.step(action)
    policy = DelayCompensatedMPCPolicy.from_env(env)
    action, _ = policy.predict(obs, episode_start=True)  # a restart mid-episode forgets nothing the robot has
    plain = ADRCMPCPolicy.from_env(env)
    layout = env.unwrapped.observation_layout
    expected, _ = plain.predict(
        predict_observation(obs, np.array(given[-3:]), env.unwrapped.robot, layout, env.unwrapped.control_dt),
        episode_start=True,
    )
    np.testing.assert_array_equal(action, expected)


def test_bad_delay_is_refused() -> None:
    env = gym.make("WMRTrack-v0")
    with pytest.raises(ValueError, match="delay"):
        DelayCompensatedMPCPolicy(ADRCMPCPolicy.from_env(env), -1, ROBOT, LAYOUT, H)
