"""Terminal controller (28) as a policy: the law by hand, the projection onto the diamond, the predict surface."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import wmr_gym  # noqa: F401  (registers WMRTrack-v0)
from baselines.terminal_controller import TerminalControllerPolicy, terminal_action, terminal_control
from wmr_gym.model import RobotParams, constraint_value, diamond_to_velocity, project_onto_diamond
from wmr_gym.observation import ObservationLayout

ROBOT = RobotParams()
LAYOUT = ObservationLayout(preview_steps=3, preview_dt=0.1)


def observation(x_e: float, y_e: float, theta_e: float, v_r: float, w_r: float) -> np.ndarray:
    obs = np.zeros(LAYOUT.size, dtype=np.float32)
    obs[:8] = (x_e, y_e, math.sin(theta_e), math.cos(theta_e), 0.0, 0.0, v_r, w_r)
    obs[LAYOUT.preview] = np.tile((v_r, w_r), LAYOUT.preview_steps)
    return obs


def test_law_28_by_hand() -> None:
    x_e, y_e, th, v_r, w_r, d = 0.2, -0.1, 0.3, 1.0, 0.5, 0.25
    v, w = terminal_control(x_e, y_e, th, v_r, w_r, d)
    assert v == pytest.approx(1.5 * 0.2 + 1.0 * math.cos(0.3) - 0.25 * 0.5 * math.sin(0.3), abs=1e-15)
    assert w == pytest.approx((1.5 * -0.1 + 1.0 * math.sin(0.3) + 0.25 * 0.5 * math.cos(0.3)) / 0.25, abs=1e-14)


def test_policy_inside_the_diamond_is_the_law() -> None:
    policy = TerminalControllerPolicy(ROBOT, LAYOUT)
    action, state = policy.predict(observation(0.2, -0.1, 0.3, 1.0, 0.5))
    assert action.shape == (2,) and action.dtype == np.float32 and state is None
    v, w = diamond_to_velocity(float(action[0]), float(action[1]), ROBOT)
    v_hand = 1.5 * 0.2 + math.cos(0.3) - 0.25 * 0.5 * math.sin(0.3)
    w_hand = (1.5 * -0.1 + math.sin(0.3) + 0.25 * 0.5 * math.cos(0.3)) / 0.25
    assert (v, w) == pytest.approx((v_hand, w_hand), abs=1e-5)  # float32 action


def test_policy_outside_the_diamond_is_projected() -> None:
    policy = TerminalControllerPolicy(ROBOT, LAYOUT)
    action, _ = policy.predict(observation(3.0, 2.0, 1.0, 1.0, 0.75))
    v, w = diamond_to_velocity(float(action[0]), float(action[1]), ROBOT)
    raw = terminal_control(3.0, 2.0, 1.0, 1.0, 0.75, ROBOT.d)
    assert constraint_value(*raw, ROBOT) > 1.0
    assert constraint_value(v, w, ROBOT) <= 1.0 + 1e-9
    assert (v, w) == pytest.approx(project_onto_diamond(*raw, ROBOT), abs=1e-5)


def test_batch_matches_single_and_stays_in_the_square() -> None:
    rng = np.random.default_rng(1)
    obs = np.stack(
        [observation(*rng.uniform(-4, 4, 2), rng.uniform(-3, 3), *rng.uniform(-1.5, 1.5, 2)) for _ in range(16)]
    )
    policy = TerminalControllerPolicy(ROBOT, LAYOUT)
    batch, _ = policy.predict(obs)
    assert batch.shape == (16, 2) and batch.dtype == np.float32
    assert np.all(np.abs(batch) <= 1.0)
    for i in range(16):
        np.testing.assert_array_equal(policy.predict(obs[i])[0], batch[i])
    np.testing.assert_allclose(
        terminal_action(obs[:, 0], obs[:, 1], np.arctan2(obs[:, 2], obs[:, 3]), obs[:, 6], obs[:, 7], ROBOT),
        batch,
        atol=1e-6,
    )


def test_bad_inputs() -> None:
    policy = TerminalControllerPolicy(ROBOT, LAYOUT)
    with pytest.raises(ValueError, match="observation must have shape"):
        policy.predict(np.zeros(LAYOUT.size + 1))
    with pytest.raises(ValueError, match="k1"):
        TerminalControllerPolicy(ROBOT, LAYOUT, k1=-1.0)
    with pytest.raises(ValueError, match="layout"):
        TerminalControllerPolicy(ROBOT, "layout")  # type: ignore[arg-type]


def test_from_env_and_a_short_rollout_that_closes_the_gap() -> None:
    from baselines.rollout import rollout

    env = gym.make("WMRTrack-v0", scenario="circle", duration=3.0)
    traj = rollout(TerminalControllerPolicy.from_env(env), env, seed=0)
    error = np.hypot(traj.tracking_error[:, 0], traj.tracking_error[:, 1])
    assert error[-1] < 0.2 * error[0]  # from 3.6 m to well under a metre in 3 s
    assert np.all(traj.constraint_value <= 1.0 + 1e-9)
    env.close()


def test_law_28_is_generic_over_ops() -> None:
    """Floats, numpy arrays and CasADi symbols give the same law, built on the model's error controller (5)."""
    import casadi as ca

    from wmr_gym.model import SCALAR_OPS, kinematic_error_control

    args = (0.2, -0.1, 0.3, 1.0, 0.5)
    by_float = terminal_control(*args, ROBOT.d, ops=SCALAR_OPS)
    by_numpy = terminal_control(*(np.array([a]) for a in args), ROBOT.d)
    sym = ca.SX.sym("q", 5)
    law = ca.Function("law", [sym], [ca.vertcat(*terminal_control(*ca.vertsplit(sym), ROBOT.d, 2.0, 0.5, ca))])
    by_casadi = np.asarray(law(ca.DM(args))).ravel()
    np.testing.assert_allclose(by_float, np.ravel(by_numpy), atol=1e-15)
    np.testing.assert_allclose(terminal_control(*args, ROBOT.d, 2.0, 0.5), by_casadi, atol=1e-14)
    # (28) makes the kinematic error controller (5) equal (-k1 x_e, -k2 y_e).
    u_e = kinematic_error_control(0.3, *by_float, 1.0, 0.5, ROBOT.d, SCALAR_OPS)
    assert u_e == pytest.approx((-1.5 * 0.2, -1.5 * -0.1), abs=1e-14)


@pytest.mark.parametrize(
    "bad, needle",
    [
        (np.zeros(LAYOUT.size, dtype=complex), "observation"),
        (["0.1"] * LAYOUT.size, "observation"),
        ("abc", "observation"),
        ({"x": 1}, "observation"),
        (np.array([True] * LAYOUT.size), "observation"),
        (np.full(LAYOUT.size, np.nan), "non-finite"),
    ],
)
def test_predict_rejects_what_is_not_an_observation(bad, needle) -> None:
    with pytest.raises(ValueError, match=needle):
        TerminalControllerPolicy(ROBOT, LAYOUT).predict(bad)


@pytest.mark.parametrize("bad", [["yes"], [2], ["True"], [True, False]])
def test_predict_rejects_a_bad_episode_start(bad) -> None:
    with pytest.raises(ValueError, match="episode_start"):
        TerminalControllerPolicy(ROBOT, LAYOUT).predict(observation(0.1, 0, 0, 1, 0), episode_start=bad)


@pytest.mark.parametrize("k", [True, "1.5", 1 + 0j, float("inf"), 0.0, None])
def test_gains_are_checked_like_every_argument(k) -> None:
    with pytest.raises(ValueError, match="k1"):
        TerminalControllerPolicy(ROBOT, LAYOUT, k1=k)


def test_policy_pickles_and_acts_the_same() -> None:
    import pickle

    policy = TerminalControllerPolicy(ROBOT, LAYOUT, k1=1.2)
    copy = pickle.loads(pickle.dumps(policy))
    obs = np.stack([observation(0.3, -0.2, 0.4, 1.0, 0.2), observation(0.0, 0.1, -0.2, 0.5, -0.1)])
    np.testing.assert_array_equal(copy.predict(obs)[0], policy.predict(obs)[0])
    assert copy.k1 == 1.2


def test_feedforward_is_the_reference_velocity_and_batches() -> None:
    from baselines.policies import make_baseline
    from wmr_gym.model import velocity_to_diamond

    env = gym.make("WMRTrack-v0", scenario="random", preview_steps=LAYOUT.preview_steps, preview_dt=0.1)
    policy = make_baseline("feedforward", env)
    obs = np.stack([observation(0.5, 0.5, 1.0, 0.8, 0.2), observation(-1.0, 0.0, 0.0, 0.3, -0.4)])
    batch, _ = policy.predict(obs)
    for i in range(2):
        expected = np.array(velocity_to_diamond(float(obs[i, 6]), float(obs[i, 7]), ROBOT), dtype=np.float32)
        np.testing.assert_allclose(policy.predict(obs[i])[0], expected, atol=1e-6)
        np.testing.assert_array_equal(policy.predict(obs[i])[0], batch[i])


def test_feedforward_action_one_is_predict_on_one_observation() -> None:
    """FeedForwardPolicy.action_one (floats, a control loop's step) equals predict, inside and outside the diamond."""
    import gymnasium as gym

    from baselines.terminal_controller import FeedForwardPolicy

    env = gym.make("WMRTrack-v0", scenario="random", disturbance="random")
    policy = FeedForwardPolicy.from_env(env)
    layout = env.unwrapped.observation_layout
    obs, _ = env.reset(seed=2)
    for v_r, w_r in [(0.7, 0.3), (-1.2, 5.0), (2.9, 11.0), (0.0, 0.0), (-3.0, -12.0)]:
        o = obs.copy()
        o[layout.reference_velocity] = v_r, w_r
        i = layout.reference_velocity.start  # the observation's float32 values, as a control loop reads them
        np.testing.assert_array_equal(policy.action_one(float(o[i]), float(o[i + 1])), policy.predict(o)[0])
