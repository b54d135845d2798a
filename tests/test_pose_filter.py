"""ADRC+MPC with a pose filter (baselines.pose_filter)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import wmr_gym  # noqa: F401
from baselines.pose_filter import FilteredMPCPolicy, steady_state_gain


def test_the_steady_state_gain_solves_the_riccati_equation_of_a_random_walk() -> None:
    # Hand-computed: q = r = 1 gives P = (1 + sqrt 5) / 2, the golden ratio, and K = P / (P + 1).
    golden = (1 + math.sqrt(5)) / 2
    assert steady_state_gain(1.0, 1.0) == pytest.approx(golden / (golden + 1))
    # P is the fixed point of predict-then-correct: P = P r / (P + r) + q.
    q, r = 1e-3**2, 0.05**2
    k = steady_state_gain(0.05, 1e-3)
    p = k * r / (1 - k)
    assert p == pytest.approx(p * r / (p + r) + q)
    assert steady_state_gain(0.0, 1e-3) == 1.0


def test_the_estimate_is_closer_to_the_true_error_than_the_measurement() -> None:
    env = gym.make("WMRTrack-v0", scenario="random", disturbance="random", observation_noise=(0.05, 0.05, 0.05, 0, 0))
    policy = FilteredMPCPolicy.from_env(env)
    assert 0 < policy.gain[0] < 0.1 and policy.gain[0] == policy.gain[1]
    obs, info = env.reset(seed=3)
    raw, filtered = [], []
    for t in range(600):
        estimate = policy.filtered(obs, episode_start=t == 0)
        if t >= 100:  # past the filter's settling
            truth = np.asarray(info["tracking_error"], dtype=float)
            raw.append(obs[:2] - truth[:2])
            filtered.append(estimate[:2] - truth[:2])
        action, _ = policy.mpc.predict(estimate, episode_start=t == 0)
        obs, _, terminated, truncated, info = env.step(action)
        assert not (terminated or truncated)
    rms_raw, rms_filtered = np.sqrt(np.mean(np.square(raw))), np.sqrt(np.mean(np.square(filtered)))
    assert rms_raw > 0.04 and rms_filtered < rms_raw / 3


def test_an_episode_start_restarts_the_estimate_at_the_measurement() -> None:
    env = gym.make("WMRTrack-v0", scenario="random", observation_noise=0.05)
    policy = FilteredMPCPolicy.from_env(env)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(policy.filtered(obs, episode_start=True), obs.astype(np.float64))
    obs, *_ = env.step(np.zeros(2, np.float32))
    assert not np.array_equal(policy.filtered(obs), obs.astype(np.float64))
    np.testing.assert_array_equal(policy.filtered(obs, episode_start=True), obs.astype(np.float64))


@pytest.mark.parametrize(
    "kwargs, match", [({"pose_noise": [0.1, -1, 0]}, "pose_noise"), ({"process_noise": 0.0}, "process_noise")]
)
def test_bad_settings_are_refused_by_name(kwargs, match) -> None:
    env = gym.make("WMRTrack-v0")
    base = env.unwrapped
    settings = {"pose_noise": [0, 0, 0], "process_noise": 1e-3, **kwargs}
    with pytest.raises(ValueError, match=match):
        FilteredMPCPolicy(
            None, settings["pose_noise"], base.robot, base.observation_layout, 0.01, settings["process_noise"]
        )
