"""The rollout records what the env reports; the metrics compute what they say on known trajectories."""

import math

import gymnasium as gym
import numpy as np
import pytest

import wmr_gym  # noqa: F401
from baselines.metrics import episode_metrics, max_error_after, sum_squared_error, summarize
from baselines.rollout import Trajectory, rollout


class ConstantPolicy:
    """A fixed normalized action, batched like SB3's predict."""

    def __init__(self, action):
        self.action = np.asarray(action, np.float32)
        self.calls = 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.calls += 1
        obs = np.asarray(observation)
        return (self.action if obs.ndim == 1 else np.tile(self.action, (len(obs), 1))), state


def _trajectory(errors, dt=0.01):
    errors = np.asarray(errors, float)
    n = len(errors) - 1
    zeros3, zeros2 = np.zeros((n + 1, 3)), np.zeros((n + 1, 2))
    return Trajectory(
        t=np.arange(n + 1) * dt,
        pose=zeros3,
        reference_pose=zeros3,
        tracking_error=errors,
        velocity=zeros2,
        wheel_torques=np.ones((n + 1, 2)),
        disturbance=zeros2,
        disturbance_estimate=zeros2,
        command=np.zeros((n, 2)),
        constraint_value=np.full(n, 0.5),
        reward=-np.ones(n),
        compute_time=np.full(n, 1e-3),
        fallback=np.array([True] + [False] * (n - 1)),
        solver_iterations=np.ones(n, int),
        terminated=False,
        scenario="s",
        policy="p",
        seed=0,
        control_dt=dt,
    )


def test_rollout_records_every_step_of_the_episode():
    env = gym.make("WMRTrack-v0", scenario="regulation", duration=0.5)
    policy = ConstantPolicy([0.2, 0.1])
    traj = rollout(policy, env, seed=3)
    assert traj.steps == policy.calls == 50
    assert traj.t.shape == (51,) and traj.t[-1] == pytest.approx(0.5)
    assert traj.pose.shape == traj.tracking_error.shape == (51, 3)
    assert traj.command.shape == (50, 2)
    v_c, w_c = wmr_gym.diamond_to_velocity(np.float32(0.2), np.float32(0.1), env.unwrapped.robot)
    assert traj.command[0] == pytest.approx([v_c, w_c])
    assert not traj.terminated and traj.scenario == "regulation" and traj.policy == "ConstantPolicy"
    again = rollout(policy, env, seed=3)
    assert np.array_equal(again.pose, traj.pose)


def test_rollout_rejects_what_is_not_a_policy_or_a_single_env():
    env = gym.make("WMRTrack-v0")
    with pytest.raises(ValueError, match="predict"):
        rollout(object(), env)
    vec = gym.vector.SyncVectorEnv([lambda: gym.make("WMRTrack-v0")])
    with pytest.raises(ValueError, match="one env"):
        rollout(ConstantPolicy([0, 0]), vec)


def test_sse_is_the_sum_over_control_steps_of_each_squared_component():
    traj = _trajectory([[1, 0, 0], [0.5, -2, 0.1], [0, 0, -0.1]])
    assert sum_squared_error(traj) == pytest.approx([1.25, 4.0, 0.02])


def test_episode_metrics_by_hand():
    errors = np.zeros((1001, 3))
    errors[:500] = [0.3, 0.4, 0.2]  # |xi_e| = 0.5 for the first 5 s
    errors[700] = [0.0, 0.01, -0.05]
    row = episode_metrics(_trajectory(errors), settling_time=6.0)
    assert row["sse_x_e"] == pytest.approx(500 * 0.09)
    assert row["rmse_y_e"] == pytest.approx(math.sqrt((500 * 0.16 + 1e-4) / 1001))
    assert row["iae_theta_e"] == pytest.approx((500 * 0.2 + 0.05) * 0.01)
    assert row["max_position_error_after"] == pytest.approx(0.01)
    assert row["max_heading_error_after"] == pytest.approx(0.05)
    assert row["fallbacks"] == 1 and row["return"] == -1000
    assert row["control_effort"] == pytest.approx(2 * 1000 * 0.01)
    assert row["compute_ms_median"] == pytest.approx(1.0)
    assert all(math.isnan(x) for x in max_error_after(_trajectory(errors), settling_time=100.0))


def test_summarize_gives_mean_and_std_over_seeds():
    rows = [{"policy": "p", "scenario": "s", "seed": i, "return": r, "terminated": False} for i, r in enumerate([1, 3])]
    (summary,) = summarize(rows)
    assert summary["episodes"] == 2
    assert summary["return_mean"] == 2.0 and summary["return_std"] == 1.0
    assert "seed_mean" not in summary and "terminated_mean" not in summary
