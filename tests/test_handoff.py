"""The hand-off from ADRC+MPC to a learned policy (agents.handoff): one switch an episode, per robot, at the
hand-off distance; an episode's start hands the robot back to the MPC."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agents.handoff import HANDOFF_DISTANCE, HandoffPolicy
from wmr_gym.observation import ObservationLayout

LAYOUT = ObservationLayout(preview_steps=30, preview_dt=0.1)


class Constant:
    """A policy commanding ``value`` on every robot, counting its calls."""

    def __init__(self, value: float) -> None:
        self.value, self.calls = value, 0

    def predict(self, obs: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True) -> Any:
        self.calls += 1
        obs = np.asarray(obs)
        return np.full(obs.shape[:-1] + (2,), self.value, dtype=np.float32), state


def observations(*errors: float) -> np.ndarray:
    layout = LAYOUT
    obs = np.zeros((len(errors), layout.size), dtype=np.float32)
    obs[:, 0] = errors  # x_e: the distance, y_e = 0
    return obs


def test_each_robot_switches_once_when_it_first_comes_within_the_distance() -> None:
    mpc, net = Constant(-1.0), Constant(1.0)
    policy = HandoffPolicy(mpc, net, HANDOFF_DISTANCE, LAYOUT)
    start = np.array([True, True])
    assert policy.predict(observations(2.0, 0.5), episode_start=start)[0][:, 0].tolist() == [-1.0, 1.0]
    assert policy.predict(observations(0.99, 3.0))[0][:, 0].tolist() == [1.0, 1.0]  # robot 1 does not go back
    calls = mpc.calls
    assert policy.predict(observations(2.0, 2.0))[0][:, 0].tolist() == [1.0, 1.0]
    assert mpc.calls == calls  # every robot handed off: the MPC is not run
    # A new episode on robot 0 gives it back to the MPC until it comes within the distance again.
    actions = policy.predict(observations(2.0, 2.0), episode_start=np.array([True, False]))[0]
    assert actions[:, 0].tolist() == [-1.0, 1.0] and mpc.calls == calls + 1


def test_a_single_robot_gets_an_action_of_its_own_shape_and_a_bad_distance_is_named() -> None:
    policy = HandoffPolicy(Constant(-1.0), Constant(1.0), 1.0, LAYOUT)
    action, _ = policy.predict(observations(3.0)[0], episode_start=True)
    assert action.shape == (2,) and action.tolist() == [-1.0, -1.0]
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="distance"):
            HandoffPolicy(Constant(0.0), Constant(0.0), bad, LAYOUT)


def test_a_shipped_agent_after_the_handoff_drives_as_the_mpc_far_off_and_as_itself_near() -> None:
    import gymnasium as gym

    from agents.benchmark import MODELS_DIR
    from agents.suite import build_policy
    from baselines.policies import make_baseline

    agent = MODELS_DIR / "dagger-mpc-anchored-moving" / "seed4"
    env = gym.make("WMRTrack-v0", scenario="regulation", disturbance="none", duration=0.2)  # starts 3 m off
    obs, _ = env.reset(seed=0)
    handoff = build_policy(f"{agent}+handoff", env)
    mpc, net = make_baseline("adrc-mpc", env), build_policy(str(agent), env)
    np.testing.assert_array_equal(handoff.predict(obs, episode_start=True)[0], mpc.predict(obs, episode_start=True)[0])
    near = obs.copy()
    near[:2] = [0.3, -0.2]
    np.testing.assert_array_equal(handoff.predict(near)[0], net.predict(near)[0])
