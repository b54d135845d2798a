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
    """A policy commanding ``value`` on every robot, recording the starts it was given and its resets."""

    def __init__(self, value: float) -> None:
        self.value = value
        self.starts: list[list[bool] | None] = []
        self.resets: list[int | None] = []

    def predict(self, obs: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True) -> Any:
        self.starts.append(None if episode_start is None else np.asarray(episode_start, dtype=bool).tolist())
        obs = np.asarray(obs)
        return np.full(obs.shape[:-1] + (2,), self.value, dtype=np.float32), state

    def reset(self, n_envs: int | None = None) -> None:
        self.resets.append(n_envs)


def observations(*errors: tuple[float, float]) -> np.ndarray:
    obs = np.zeros((len(errors), LAYOUT.size), dtype=np.float32)
    obs[:, :2] = errors
    return obs


def test_each_robot_switches_once_when_it_first_comes_within_the_distance() -> None:
    mpc, net = Constant(-1.0), Constant(1.0)
    policy = HandoffPolicy(mpc, net, HANDOFF_DISTANCE, LAYOUT)
    start = np.array([True, True, True])
    # The distance is the norm of (x_e, y_e), whatever their signs: 1.13 m off is still the MPC's, 1 m is not.
    actions = policy.predict(observations((-0.8, 0.8), (0.0, -1.0), (-2.0, 0.0)), episode_start=start)[0]
    assert actions[:, 0].tolist() == [-1.0, 1.0, -1.0]
    assert mpc.starts[-1] == net.starts[-1] == [True, True, True]  # both see the episode's start
    actions = policy.predict(observations((0.5, 0.5), (3.0, 0.0), (2.0, 0.0)), episode_start=np.zeros(3, bool))[0]
    assert actions[:, 0].tolist() == [1.0, 1.0, -1.0]  # robot 1 does not go back
    policy.predict(observations((0.0, 0.2), (3.0, 0.0), (2.0, 0.0)))
    calls = len(mpc.starts)
    assert policy.predict(observations((2.0, 0.0), (2.0, 0.0), (0.5, 0.0)))[0][:, 0].tolist() == [1.0, 1.0, 1.0]
    assert len(mpc.starts) == calls  # every robot handed off: the MPC is not run
    assert policy.last_stats == [None, None, None]
    # A new episode on robot 0 gives it back to the MPC, which starts every robot afresh after the step it missed.
    actions = policy.predict(observations((2.0, 0.0), (2.0, 0.0), (2.0, 0.0)), episode_start=np.array([1, 0, 0]))[0]
    assert actions[:, 0].tolist() == [-1.0, 1.0, 1.0] and mpc.starts[-1] == [True, True, True]
    assert net.starts[-1] == [True, False, False]
    policy.predict(observations((2.0, 0.0), (2.0, 0.0), (2.0, 0.0)), episode_start=np.zeros(3, bool))
    assert mpc.starts[-1] == [False, False, False]


def test_reset_gives_every_robot_back_to_the_mpc_and_resets_both_policies() -> None:
    mpc, net = Constant(-1.0), Constant(1.0)
    policy = HandoffPolicy(mpc, net, 1.0, LAYOUT)
    policy.predict(observations((0.1, 0.0), (0.1, 0.0)), episode_start=np.ones(2, bool))
    policy.reset(2)
    assert mpc.resets == net.resets == [2]
    assert policy.predict(observations((2.0, 0.0), (0.1, 0.0)))[0][:, 0].tolist() == [-1.0, 1.0]


def test_a_single_robot_gets_an_action_of_its_own_shape_and_bad_arguments_are_named() -> None:
    policy = HandoffPolicy(Constant(-1.0), Constant(1.0), 1.0, LAYOUT)
    action, _ = policy.predict(observations((3.0, 0.0))[0], episode_start=True)
    assert action.shape == (2,) and action.tolist() == [-1.0, -1.0]
    action, _ = policy.predict(observations((0.5, 0.0))[0], episode_start=False)
    assert action.shape == (2,) and action.tolist() == [1.0, 1.0]
    with pytest.raises(ValueError, match="episode_start"):
        policy.predict(observations((3.0, 0.0), (3.0, 0.0)), episode_start=[True])
    for bad in (0.0, -1.0, float("nan"), "1"):
        with pytest.raises(ValueError, match="distance"):
            HandoffPolicy(Constant(0.0), Constant(0.0), bad, LAYOUT)


def test_a_shipped_agent_after_the_handoff_is_the_aware_mpc_far_off_and_the_aware_agent_near() -> None:
    import gymnasium as gym

    from agents.benchmark import MODELS_DIR
    from agents.suite import build_policy

    agent = MODELS_DIR / "dagger-mpc-anchored-moving" / "seed4"
    # Conditions on, so the compensations are not the identity: the MPC must sit inside them, as in adrc-mpc-aware.
    env = gym.make("WMRTrack-v0", scenario="regulation", disturbance="none", torque_limit=4.0, action_delay=2)
    obs, _ = env.reset(seed=0)  # 3 m off
    handoff, aware = build_policy(f"{agent}+handoff", env), build_policy("adrc-mpc-aware", env)
    for _ in range(3):
        expected = aware.predict(obs, episode_start=False)[0]
        np.testing.assert_array_equal(handoff.predict(obs, episode_start=False)[0], expected)
        obs = env.step(expected)[0]
    near = obs.copy()
    near[:2] = [0.3, -0.2]
    handoff, agent_aware = build_policy(f"{agent}+handoff", env), build_policy(f"{agent}+aware", env)
    np.testing.assert_array_equal(
        handoff.predict(near, episode_start=True)[0], agent_aware.predict(near, episode_start=True)[0]
    )


def standing(*errors: tuple[float, float], moving: tuple[bool, ...] = ()) -> np.ndarray:
    """Observations at these errors of a reference that stands still, or (``moving[i]``) one that moves on late in
    the preview only."""
    obs = observations(*errors)
    for i, moves in enumerate(moving):
        if moves:
            obs[i, LAYOUT.preview.stop - 2] = 0.3  # v_r at the preview's last point
    return obs


def test_the_park_takes_a_robot_near_a_standing_reference_and_keeps_it_while_it_stands() -> None:
    from agents.handoff import PARK_DISTANCE, ParkPolicy

    net, mpc = Constant(1.0), Constant(-1.0)
    policy = ParkPolicy(net, mpc, PARK_DISTANCE, LAYOUT)
    start = np.ones(3, dtype=bool)
    # 2.5 m off: the network; 1.9 m off a standing reference: the MPC; 1.9 m off one that moves later: the network.
    obs = standing((2.5, 0.0), (1.9, 0.0), (1.9, 0.0), moving=(False, False, True))
    assert policy.predict(obs, episode_start=start)[0][:, 0].tolist() == [1.0, -1.0, 1.0]
    assert mpc.starts[-1] == net.starts[-1] == [True, True, True]  # both run, both see the start
    # Robot 1 swings out to 2.5 m: still parking while its reference stands; robot 0 comes within 2 m.
    obs = standing((1.0, 1.0), (2.5, 0.0), (0.5, 0.0), moving=(False, False, True))
    assert policy.predict(obs, episode_start=np.zeros(3, bool))[0][:, 0].tolist() == [-1.0, -1.0, 1.0]
    # Robot 1's reference moves on: the network again; a new episode gives robot 0 back to the network too.
    obs = standing((3.0, 0.0), (0.1, 0.0), (0.5, 0.0), moving=(False, True, True))
    assert policy.predict(obs, episode_start=np.array([1, 0, 0]))[0][:, 0].tolist() == [1.0, 1.0, 1.0]
    assert policy.last_stats == [None, None, None]  # no robot parked this step
    policy.reset(3)
    assert mpc.resets[-1] == net.resets[-1] == 3 and policy.parking is None


def test_a_reference_stands_still_only_if_it_does_over_the_whole_preview() -> None:
    from agents.handoff import reference_stands_still

    obs = standing((0.5, 0.0), (0.5, 0.0), (0.5, 0.0), moving=(False, True, False))
    obs[2, LAYOUT.reference_velocity.start + 1] = 0.01  # w_r now: turning on the spot is not standing still
    assert reference_stands_still(obs.astype(np.float64), LAYOUT).tolist() == [True, False, False]


def test_an_agent_with_the_park_runs_an_episode_through_the_suite() -> None:
    from agents.benchmark import MODELS_DIR, evaluate
    from agents.suite import PolicySpec, SuiteItem

    item = SuiteItem("regulation", "regulation", "random", (700,), {"duration": 3.0, "action_delay": 1})
    rows, _ = evaluate(PolicySpec(f"{MODELS_DIR}/dagger-mpc-small/seed0+park"), item)
    aware, _ = evaluate(PolicySpec(f"{MODELS_DIR}/dagger-mpc-small/seed0+aware"), item)
    assert rows[0]["steps"] == 300 and not rows[0]["terminated"]
    # The regulation starts 3 m off a standing reference: the network drives at first, then the MPC parks, so the
    # episode is neither the network's own nor the plain MPC's.
    assert rows[0]["return"] != aware[0]["return"]
    # A reference that moves throughout: the network drives every step, as it does inside the compensations alone.
    moving = SuiteItem("random", "random", "random", (700,), {"duration": 3.0, "action_delay": 1})
    rows, _ = evaluate(PolicySpec(f"{MODELS_DIR}/dagger-mpc-small/seed0+park"), moving)
    aware, _ = evaluate(PolicySpec(f"{MODELS_DIR}/dagger-mpc-small/seed0+aware"), moving)
    assert rows[0]["return"] == aware[0]["return"]
