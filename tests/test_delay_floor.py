"""What a command delay costs any controller (agents.delay_floor)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import wmr_gym  # noqa: F401
from agents.delay_floor import StoppedStartMPC, markdown, measure
from agents.suite import SuiteItem
from baselines.policies import make_baseline


def test_the_stopped_start_gives_the_stop_command_first_then_the_mpcs() -> None:
    env = gym.make("WMRTrack-v0", scenario="regulation", duration=0.1)
    stopped, plain = StoppedStartMPC(env.unwrapped, 3), make_baseline("adrc-mpc", env.unwrapped)
    obs, _ = env.reset(seed=0)
    for t in range(6):
        action, _ = stopped.predict(obs, episode_start=t == 0)
        expected, _ = plain.predict(obs, episode_start=t == 0)
        np.testing.assert_array_equal(action, np.zeros(2) if t < 3 else expected)
        obs, *_ = env.step(action)


def test_a_row_holds_the_half_recovery_line_between_the_costs() -> None:
    suite = [SuiteItem("regulation", "regulation", "paper", (0,), {"duration": 3.0})]
    (row,) = measure((2,), suite)
    assert row["delay"] == 2 and row["delayed"] > row["nominal"]
    assert row["half_recovery"] == pytest.approx((row["delayed"] + row["nominal"]) / 2)
    assert row["stopped_start"] > row["nominal"]
    table = markdown([row], 1)
    assert table.count("\n| 2 |") == 1 and "% |" in table
