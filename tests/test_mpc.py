"""The MPC outer loop (26)-(33): a known optimum, the fallback, batching, SB3 compatibility, bad inputs.

Speed is measured by ``benchmarks/mpc_solve_time.py``, never here.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import wmr_gym  # noqa: F401  (registers WMRTrack-v0)
from baselines.mpc import ADRCMPCPolicy, MPCConfig
from baselines.terminal_controller import terminal_action
from wmr_gym.model import RobotParams, constraint_value, diamond_to_velocity, velocity_to_diamond
from wmr_gym.observation import ObservationLayout

ROBOT = RobotParams()
LAYOUT = ObservationLayout(preview_steps=30, preview_dt=0.1)


def observation(x_e: float, y_e: float, theta_e: float, v_r: float, w_r: float,
                layout: ObservationLayout = LAYOUT) -> np.ndarray:
    obs = np.zeros(layout.size, dtype=np.float32)
    obs[:8] = (x_e, y_e, math.sin(theta_e), math.cos(theta_e), v_r, w_r, v_r, w_r)
    obs[layout.preview] = np.tile((v_r, w_r), layout.preview_steps)
    return obs


@pytest.fixture(scope="module")
def sqp() -> ADRCMPCPolicy:
    return ADRCMPCPolicy(ROBOT, LAYOUT, 0.01)


@pytest.fixture(scope="module")
def ipopt() -> ADRCMPCPolicy:
    return ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(solver="ipopt"))


# --- the known answer ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("solver", ["sqp", "ipopt"])
@pytest.mark.parametrize("v_r, w_r", [(1.0, 0.75), (0.5, -0.3), (0.0, 0.0)])
def test_zero_error_optimum_is_the_reference(solver: str, v_r: float, w_r: float, request) -> None:
    """On the reference with constant u_r, u_c = u_r gives L = 0 and xi_e = 0 along the horizon: J = 0."""
    policy = request.getfixturevalue(solver)
    atol = 1e-6 if solver == "sqp" else 1e-4  # an interior point stops a little inside the optimum
    for episode_start in (True, False):  # cold start, then a warm-started solve
        action, _ = policy.predict(observation(0.0, 0.0, 0.0, v_r, w_r), episode_start=np.array([episode_start]))
        np.testing.assert_allclose(action, velocity_to_diamond(v_r, w_r, ROBOT), atol=atol)
        st = policy.last_stats[0]
        assert not st.fallback and st.success
        assert st.cost == pytest.approx(0.0, abs=atol)
        np.testing.assert_allclose(st.states, 0.0, atol=atol)
        np.testing.assert_allclose(st.commands, np.tile((v_r, w_r), (30, 1)), atol=10 * atol)
        assert st.times.shape == (31,) and st.times[-1] == pytest.approx(3.0)


def test_sqp_and_ipopt_agree_on_a_transient(sqp: ADRCMPCPolicy, ipopt: ADRCMPCPolicy) -> None:
    """Off the reference both converge to the same optimum (the SQP's cold solve iterates to convergence)."""
    obs = observation(0.5, -0.3, 0.2, 1.0, 0.5)
    a_sqp, _ = sqp.predict(obs, episode_start=np.array([True]))
    a_ipopt, _ = ipopt.predict(obs, episode_start=np.array([True]))
    assert not sqp.last_stats[0].fallback and not ipopt.last_stats[0].fallback
    np.testing.assert_allclose(a_sqp, a_ipopt, atol=1e-4)
    # IPOPT relaxes the slack's bound sigma >= 0 by 1e-8, worth 1e-5 of the penalty 1e3 sigma.
    assert sqp.last_stats[0].cost == pytest.approx(ipopt.last_stats[0].cost, abs=3e-5)
    # The plan honours the terminal constraint (33).
    assert np.hypot(*ipopt.last_stats[0].states[-1, :2]) <= ipopt.epsilon + 1e-6


def test_epsilon_from_theorem_4(sqp: ADRCMPCPolicy) -> None:
    assert sqp.rho == pytest.approx(ROBOT.rho)
    assert sqp.epsilon == pytest.approx(ROBOT.rho * math.exp(-2 * 1.5 * 0.01))
    assert sqp.epsilon < sqp.rho and 2 * 1.5 * 0.01 >= math.log(sqp.rho / sqp.epsilon) - 1e-12


def test_interpolated_preview_grid() -> None:
    """A finer prediction grid than the preview is filled by interpolation (here 60 x 0.05 s from 30 x 0.1 s)."""
    policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(horizon_steps=60, horizon_dt=0.05))
    action, _ = policy.predict(observation(0.0, 0.0, 0.0, 1.0, 0.75))
    np.testing.assert_allclose(action, velocity_to_diamond(1.0, 0.75, ROBOT), atol=1e-6)
    assert policy.last_stats[0].states.shape == (61, 3)


# --- the fallback ------------------------------------------------------------------------------------------------


def test_fallback_on_time_budget_overrun() -> None:
    policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(time_budget=1e-9))
    obs = observation(1.0, 2.0, 0.5, 1.0, 0.75)
    for _ in range(3):
        action, _ = policy.predict(obs)
        st = policy.last_stats[0]
        assert st.fallback and not st.success and "time budget" in st.status and math.isnan(st.cost)
        np.testing.assert_allclose(action, terminal_action(1.0, 2.0, 0.5, 1.0, 0.75, ROBOT), atol=1e-6)
        assert constraint_value(*diamond_to_velocity(*action.astype(float), ROBOT), ROBOT) <= 1.0 + 1e-9
    assert policy.solves == 3 and policy.fallbacks == 3 and policy.fallback_rate == 1.0


@pytest.mark.parametrize("solver", ["sqp", "ipopt"])
def test_fallback_on_an_infeasible_problem(solver: str) -> None:
    """A hard terminal set of 1 mm, 9 m behind a reference that runs away: no command reaches it."""
    config = MPCConfig(solver=solver, terminal_constraint="hard", epsilon=1e-3, cold_max_iter=20, max_iter=20)
    policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=config)
    action, _ = policy.predict(observation(9.0, 0.0, 0.0, 1.0, 0.0))
    st = policy.last_stats[0]
    assert st.fallback and policy.fallbacks == 1, st
    assert np.all(np.abs(action) <= 1.0)
    np.testing.assert_allclose(action, terminal_action(9.0, 0.0, 0.0, 1.0, 0.0, ROBOT), atol=1e-6)


def test_soft_terminal_constraint_stays_solvable() -> None:
    """The same start with the default soft (33): a plan, with the slack reporting the violation."""
    config = MPCConfig(epsilon=1e-3)
    policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=config)
    policy.predict(observation(9.0, 0.0, 0.0, 1.0, 0.0))
    st = policy.last_stats[0]
    assert not st.fallback and st.slack > 0 and policy.slack_active == 1


# --- the predict surface ------------------------------------------------------------------------------------------


def test_batched_predict_equals_per_env_predict() -> None:
    envs = [gym.make("WMRTrack-v0", scenario=s, duration=0.5) for s in ("circle", "parallel_parking")]
    batch_policy = ADRCMPCPolicy.from_env(envs[0])
    singles = [ADRCMPCPolicy.from_env(env) for env in envs]
    obs = np.stack([env.reset(seed=0)[0] for env in envs])
    starts = np.ones(2, dtype=bool)
    for _ in range(20):
        actions, _ = batch_policy.predict(obs, episode_start=starts)
        assert actions.shape == (2, 2) and actions.dtype == np.float32
        for i, policy in enumerate(singles):
            single, _ = policy.predict(obs[i], episode_start=starts[i:i + 1])
            assert single.shape == (2,)
            np.testing.assert_allclose(actions[i], single, atol=1e-7)
            assert batch_policy.last_stats[i].iterations == policy.last_stats[0].iterations
        obs = np.stack([env.step(a)[0] for env, a in zip(envs, actions)])
        starts[:] = False
    assert batch_policy.solves == 40 and batch_policy.fallbacks == 0


def test_episode_start_resets_the_warm_start(sqp: ADRCMPCPolicy) -> None:
    obs = np.stack([observation(0.3, 0.1, 0.0, 1.0, 0.0)] * 2)
    sqp.predict(obs, episode_start=np.array([True, True]))
    sqp.predict(obs)
    assert [st.cold_start for st in sqp.last_stats] == [False, False]
    sqp.predict(obs, episode_start=np.array([False, True]))
    assert [st.cold_start for st in sqp.last_stats] == [False, True]


def test_evaluate_policy_runs_unchanged() -> None:
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv

    vec_env = make_vec_env("WMRTrack-v0", n_envs=2, vec_env_cls=DummyVecEnv,
                           env_kwargs={"scenario": "circle", "duration": 0.2})
    policy = ADRCMPCPolicy.from_env(vec_env.envs[0])
    mean, std = evaluate_policy(policy, vec_env, n_eval_episodes=4)
    assert math.isfinite(mean) and math.isfinite(std)
    assert policy.fallbacks == 0 and policy.solves >= 40
    vec_env.close()


def test_short_closed_loop_stays_in_the_diamond() -> None:
    env = gym.make("WMRTrack-v0", scenario="circle", duration=1.0)
    policy = ADRCMPCPolicy.from_env(env)
    obs, info = env.reset(seed=0)
    start_error = np.hypot(*info["tracking_error"][:2])
    done = False
    while not done:
        action, _ = policy.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        assert info["constraint_value"] <= 1.0 + 1e-9
        done = terminated or truncated
    assert np.hypot(*info["tracking_error"][:2]) < start_error
    assert policy.fallbacks == 0


# --- bad inputs --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs, match", [
    ({"solver": "osqp"}, "solver='osqp'.*valid choices"),
    ({"horizon_steps": 0}, "horizon_steps"),
    ({"horizon_dt": -0.1}, "horizon_dt"),
    ({"terminal_constraint": "maybe"}, "terminal_constraint.*valid choices"),
    ({"max_iter": 0}, "max_iter"),
    ({"time_budget": 0.0}, "time_budget"),
])
def test_bad_config(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MPCConfig(**kwargs)


def test_bad_epsilon() -> None:
    with pytest.raises(ValueError, match="epsilon"):
        ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(epsilon=3.0))


def test_bad_observation(sqp: ADRCMPCPolicy) -> None:
    with pytest.raises(ValueError, match="observation must have shape"):
        sqp.predict(np.zeros(LAYOUT.size - 2))
    with pytest.raises(ValueError, match="observation must have shape"):
        sqp.predict(np.zeros((2, 3, LAYOUT.size)))
    with pytest.raises(ValueError, match="episode_start"):
        sqp.predict(np.zeros((2, LAYOUT.size)), episode_start=np.array([True, False, True]))


def test_preview_shorter_than_the_horizon() -> None:
    env = gym.make("WMRTrack-v0", preview_steps=10, preview_dt=0.1)
    with pytest.raises(ValueError, match="preview_steps.*horizon_steps"):
        ADRCMPCPolicy.from_env(env)
    env.close()


def test_warns_without_adrc() -> None:
    env = gym.make("WMRTrack-v0", inner_loop="ideal")
    with pytest.warns(UserWarning, match="inner loop is 'ideal'"):
        ADRCMPCPolicy.from_env(env)
    env.close()
