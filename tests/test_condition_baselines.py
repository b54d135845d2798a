"""What every condition-aware ADRC+MPC (adrc-mpc-delay, -filter, -governor, -aware) shares: the plain MPC without
its condition, and a batch that acts as each env alone."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import wmr_gym  # noqa: F401
from baselines.policies import make_baseline

CASES = [
    ("adrc-mpc-delay", {"action_delay": 2}),
    ("adrc-mpc-filter", {"observation_noise": 0.03}),
    ("adrc-mpc-governor", {"torque_limit": 3.0}),
    ("adrc-mpc-aware", {"action_delay": 2, "observation_noise": 0.03, "torque_limit": 3.0}),
]


@pytest.mark.parametrize("name", [name for name, _ in CASES])
def test_without_its_condition_it_is_the_plain_mpc_action_for_action(name: str) -> None:
    env = gym.make("WMRTrack-v0", scenario="random", disturbance="random", duration=0.5)
    a, b = make_baseline(name, env), make_baseline("adrc-mpc", env)
    obs, _ = env.reset(seed=1)
    for t in range(50):
        x, _ = a.predict(obs, episode_start=t == 0)
        np.testing.assert_array_equal(x, b.predict(obs, episode_start=t == 0)[0])
        obs, *_ = env.step(x)


@pytest.mark.parametrize("name, kwargs", CASES)
def test_a_batch_equals_each_env_alone(name: str, kwargs: dict) -> None:
    venv = gym.make_vec(
        "WMRTrack-v0",
        num_envs=3,
        vectorization_mode="vector_entry_point",
        scenario="random",
        disturbance="random",
        duration=0.3,
        **kwargs,
    )
    obs, _ = venv.reset(seed=10)
    batch = make_baseline(name, venv)
    singles = [make_baseline(name, venv) for _ in range(3)]
    for t in range(20):
        actions, _ = batch.predict(obs, episode_start=np.full(3, t == 0))
        for i, single in enumerate(singles):
            own, _ = single.predict(obs[i], episode_start=t == 0)
            np.testing.assert_allclose(actions[i], own, atol=1e-6)
        obs, *_ = venv.step(actions)
