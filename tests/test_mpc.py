"""The MPC outer loop (26)-(33): a known optimum, the fallback, batching, SB3 compatibility, bad inputs.

Speed is measured by ``benchmarks/mpc_solve_time.py``, never here.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import wmr_gym  # noqa: F401  (registers WMRTrack-v0)
from baselines.mpc import ADRCMPCPolicy, MPCConfig, terminal_radius
from baselines.mpc_problem import shift_matrices
from baselines.terminal_controller import terminal_action
from wmr_gym.model import RobotParams, constraint_value, diamond_to_velocity, velocity_to_diamond
from wmr_gym.observation import ObservationLayout

ROBOT = RobotParams()
LAYOUT = ObservationLayout(preview_steps=30, preview_dt=0.1)


def observation(
    x_e: float, y_e: float, theta_e: float, v_r: float, w_r: float, layout: ObservationLayout = LAYOUT
) -> np.ndarray:
    obs = np.zeros(layout.size, dtype=np.float32)
    obs[:8] = (x_e, y_e, math.sin(theta_e), math.cos(theta_e), v_r, w_r, v_r, w_r)
    obs[layout.preview] = np.tile((v_r, w_r), layout.preview_steps)
    return obs


@pytest.fixture(scope="module")
def rti() -> ADRCMPCPolicy:
    return ADRCMPCPolicy(ROBOT, LAYOUT, 0.01)


@pytest.fixture(scope="module")
def sqp() -> ADRCMPCPolicy:
    return ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(solver="sqp-rti"))


@pytest.fixture(scope="module")
def ipopt() -> ADRCMPCPolicy:
    return ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(solver="ipopt"))


# --- the known answer ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("solver", ["rti", "sqp", "ipopt"])
@pytest.mark.parametrize("v_r, w_r", [(1.0, 0.75), (0.5, -0.3), (0.0, 0.0)])
def test_zero_error_optimum_is_the_reference(solver: str, v_r: float, w_r: float, request) -> None:
    """On the reference with constant u_r, u_c = u_r gives L = 0 and xi_e = 0 along the horizon: J = 0."""
    policy = request.getfixturevalue(solver)
    atol = 1e-4 if solver == "ipopt" else 1e-6  # an interior point stops a little inside the optimum
    for episode_start in (True, False):  # cold start, then a warm-started solve
        action, _ = policy.predict(observation(0.0, 0.0, 0.0, v_r, w_r), episode_start=np.array([episode_start]))
        np.testing.assert_allclose(action, velocity_to_diamond(v_r, w_r, ROBOT), atol=atol)
        st = policy.last_stats[0]
        assert not st.fallback and st.success
        assert st.cost == pytest.approx(0.0, abs=atol)
        np.testing.assert_allclose(st.states, 0.0, atol=atol)
        np.testing.assert_allclose(st.commands, np.tile((v_r, w_r), (30, 1)), atol=10 * atol)
        assert st.times.shape == (31,) and st.times[-1] == pytest.approx(3.0)


@pytest.mark.parametrize("solver", ["rti", "sqp"])
def test_cold_solves_and_ipopt_agree_on_a_transient(solver: str, ipopt: ADRCMPCPolicy, request) -> None:
    """Off the reference the cold solves (which iterate to convergence) find IPOPT's optimum."""
    policy = request.getfixturevalue(solver)
    obs = observation(0.5, -0.3, 0.2, 1.0, 0.5)
    a_sqp, _ = policy.predict(obs, episode_start=np.array([True]))
    a_ipopt, _ = ipopt.predict(obs, episode_start=np.array([True]))
    assert not policy.last_stats[0].fallback and not ipopt.last_stats[0].fallback
    np.testing.assert_allclose(a_sqp, a_ipopt, atol=1e-4)
    # IPOPT relaxes the slack's bound sigma >= 0 by 1e-8, worth 1e-5 of the penalty 1e3 sigma.
    assert policy.last_stats[0].cost == pytest.approx(ipopt.last_stats[0].cost, abs=3e-5)
    # The plan honours the terminal constraint (33).
    assert np.hypot(*ipopt.last_stats[0].states[-1, :2]) <= ipopt.epsilon + 1e-6


def test_epsilon_from_theorems_3_and_4(rti: ADRCMPCPolicy) -> None:
    """The default eps is the smallest both conditions allow: Theorem 3's eps >= rho (T - h)/T and Theorem 4's,
    corrected, k h >= ln(rho / eps); on the paper's settings Theorem 3's is the larger."""
    rho, T, h, k = ROBOT.rho, 3.0, 0.01, 1.5
    assert rti.rho == pytest.approx(ROBOT.rho) and rho == pytest.approx(36 / math.sqrt(153))
    assert rti.epsilon == pytest.approx(rho * (T - h) / T) == pytest.approx(2.9007, abs=1e-4)
    assert rti.epsilon < rti.rho and k * h >= math.log(rti.rho / rti.epsilon) - 1e-12
    assert rho * math.exp(-k * h) == pytest.approx(2.8671, abs=1e-4)
    assert rho * math.exp(-k * h) < rti.epsilon
    # The printed condition (2 k h) would allow 2.8244 m, which Theorem 3 does not.
    assert rho * math.exp(-2 * k * h) < rho * (T - h) / T
    # Below T = h / (1 - e^(-k h)) (0.67 s here) Theorem 4's bound is the larger one.
    assert terminal_radius(rho, 0.5, h, k) == pytest.approx(rho * math.exp(-k * h))


def test_interpolated_preview_grid() -> None:
    """A finer prediction grid than the preview is filled by interpolation (here 60 x 0.05 s from 30 x 0.1 s)."""
    policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(horizon_steps=60, horizon_dt=0.05))
    action, _ = policy.predict(observation(0.0, 0.0, 0.0, 1.0, 0.75))
    np.testing.assert_allclose(action, velocity_to_diamond(1.0, 0.75, ROBOT), atol=1e-6)
    assert policy.last_stats[0].states.shape == (61, 3)


# --- the stage-wise layout: plan decoding, warm-start shift, QP solvers -----------------------------------------


def _rk4_rollout(x0: np.ndarray, commands: np.ndarray, v_r: float, w_r: float, dt: float) -> np.ndarray:
    from wmr_gym.model import error_dynamics

    def rate(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array(error_dynamics(*x, u[0], u[1], v_r, w_r, ROBOT.d, math))

    xs = [np.asarray(x0, dtype=float)]
    for u in commands:
        x = xs[-1]
        k1 = rate(x, u)
        k2 = rate(x + 0.5 * dt * k1, u)
        k3 = rate(x + 0.5 * dt * k2, u)
        k4 = rate(x + dt * k3, u)
        xs.append(x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))
    return np.array(xs)


@pytest.mark.parametrize("solver", ["rti", "sqp"])
def test_plan_decodes_to_the_model_rollout(solver: str, request) -> None:
    """states/commands read the right entries of the stage-wise vector: the states are RK4 of (4)-(5) under the
    commands (the cold solve converges, so the shooting gaps are closed)."""
    policy = request.getfixturevalue(solver)
    policy.predict(observation(0.5, -0.3, 0.2, 1.0, 0.5), episode_start=np.array([True]))
    st = policy.last_stats[0]
    assert st.states.shape == (31, 3) and st.commands.shape == (30, 2)
    np.testing.assert_allclose(st.states[0], (0.5, -0.3, 0.2), atol=1e-6)  # float32 observation
    np.testing.assert_allclose(st.states, _rk4_rollout(st.states[0], st.commands, 1.0, 0.5, 0.1), atol=1e-8)
    assert np.all(constraint_value(st.commands[:, 0], st.commands[:, 1], ROBOT) <= 1.0 + 1e-9)


@pytest.mark.parametrize("horizon_dt", [0.1, 0.01])
def test_warm_start_shift_moves_the_plan_by_h(horizon_dt: float) -> None:
    """The shift maps node/stage values to t + h (interpolated on the 0.1 s grid, exactly one stage when dt = h),
    held at the end; the slack stays a constant state; multipliers move the same way."""
    policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(horizon_steps=30, horizon_dt=horizon_dt))
    policy.predict(observation(0.5, -0.3, 0.2, 1.0, 0.5), episode_start=np.array([True]))
    lay = policy.backend.problem.layout
    rng = np.random.default_rng(0)
    w, lam_g = rng.normal(size=lay.nw), rng.normal(size=lay.ng)
    w[lay.sigma] = 0.7
    mw, mg = (np.asarray(m) for m in shift_matrices(lay, policy.control_dt / horizon_dt))
    ws, gs = mw @ w, mg @ lam_g
    nodes, stages, f = np.arange(31.0), np.arange(30.0), 0.01 / horizon_dt
    for c in range(4):
        np.testing.assert_allclose(ws[lay.x[:, c]], np.interp(nodes + f, nodes, w[lay.x[:, c]]), atol=1e-12)
    for c in range(2):
        np.testing.assert_allclose(ws[lay.u[:, c]], np.interp(stages + f, stages, w[lay.u[:, c]]), atol=1e-12)
    np.testing.assert_allclose(ws[lay.sigma], 0.7, atol=1e-12)
    for c in range(4):
        np.testing.assert_allclose(gs[lay.gap[:, c]], np.interp(stages + f, stages, lam_g[lay.gap[:, c]]), atol=1e-12)
    np.testing.assert_allclose(gs[lay.row], np.interp(nodes[1:] + f, nodes[1:], lam_g[lay.row]), atol=1e-12)
    if horizon_dt == 0.01:  # dt = h: a pure shift by one stage
        np.testing.assert_array_equal(ws[lay.u[:-1]], w[lay.u[1:]])


@pytest.mark.parametrize("solver", ["rti", "sqp"])
def test_hpipm_and_qrqp_agree_in_closed_loop(solver: str) -> None:
    """The two QP solvers give the same commands along a short closed loop (cold, then RTI steps; the cold solve
    iterated tightly, so both start from the same optimum)."""
    env = gym.make("WMRTrack-v0", scenario="circle", duration=0.3)
    policies = [ADRCMPCPolicy.from_env(env, qpsol=q, solver=solver, tol=1e-10) for q in ("hpipm", "qrqp")]
    assert [p.qpsol for p in policies] == ["hpipm", "qrqp"]
    obs, _ = env.reset(seed=0)
    done = False
    while not done:
        a_hpipm, _ = policies[0].predict(obs)
        a_qrqp, _ = policies[1].predict(obs)
        np.testing.assert_allclose(a_hpipm, a_qrqp, atol=1e-6)
        np.testing.assert_allclose(policies[0].last_stats[0].states, policies[1].last_stats[0].states, atol=1e-6)
        obs, _, terminated, truncated, _ = env.step(a_hpipm)
        done = terminated or truncated
    assert policies[0].fallbacks == policies[1].fallbacks == 0
    assert MPCConfig().resolved_qpsol == "hpipm"
    env.close()


# --- the fallback ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("solver", ["rti", "sqp"])
def test_fallback_on_time_budget_overrun(solver: str) -> None:
    policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(solver=solver, time_budget=1e-9))
    obs = observation(1.0, 2.0, 0.5, 1.0, 0.75)
    for _ in range(3):
        action, _ = policy.predict(obs)
        st = policy.last_stats[0]
        assert st.fallback and not st.success and "time budget" in st.status and math.isnan(st.cost)
        np.testing.assert_allclose(action, terminal_action(1.0, 2.0, 0.5, 1.0, 0.75, ROBOT), atol=1e-6)
        assert constraint_value(*diamond_to_velocity(*action.astype(float), ROBOT), ROBOT) <= 1.0 + 1e-9
    assert policy.solves == 3 and policy.fallbacks == 3 and policy.fallback_rate == 1.0


@pytest.mark.parametrize("solver", ["rti", "sqp", "ipopt"])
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
    policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(epsilon=1e-3))
    policy.predict(observation(9.0, 0.0, 0.0, 1.0, 0.0))
    st = policy.last_stats[0]
    assert not st.fallback and st.slack > 0 and policy.slack_active == 1


# --- the predict surface ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("solver", ["rti", "sqp"])
def test_batched_predict_equals_per_env_predict(solver: str) -> None:
    envs = [gym.make("WMRTrack-v0", scenario=s, duration=0.5) for s in ("circle", "parallel_parking")]
    batch_policy = ADRCMPCPolicy.from_env(envs[0], batch="loop", solver=solver)
    singles = [ADRCMPCPolicy.from_env(env, solver=solver) for env in envs]
    obs = np.stack([env.reset(seed=0)[0] for env in envs])
    starts = np.ones(2, dtype=bool)
    for _ in range(20):
        actions, _ = batch_policy.predict(obs, episode_start=starts)
        assert actions.shape == (2, 2) and actions.dtype == np.float32
        for i, policy in enumerate(singles):
            single, _ = policy.predict(obs[i], episode_start=starts[i : i + 1])
            assert single.shape == (2,)
            np.testing.assert_allclose(actions[i], single, atol=1e-7)
            assert batch_policy.last_stats[i].iterations == policy.last_stats[0].iterations
        obs = np.stack([env.step(a)[0] for env, a in zip(envs, actions)])
        starts[:] = False
    assert batch_policy.solves == 40 and batch_policy.fallbacks == 0


@pytest.mark.parametrize("solver", ["rti", "sqp"])
def test_mapped_batch_equals_per_env_predict(solver: str) -> None:
    """batch="map": one mapped CasADi call for the batch gives the per-env loop's commands, plans and counters,
    with per-env warm starts (one env restarts its episode half-way). The RTI's map reports the loop's statistics;
    sqpmethod's cannot (no solver status from inside a map)."""
    scenarios = ("circle", "parallel_parking", "regulation")
    envs = [gym.make("WMRTrack-v0", scenario=s, duration=0.5) for s in scenarios]
    mapped = ADRCMPCPolicy.from_env(envs[0], batch="map", solver=solver)
    singles = [ADRCMPCPolicy.from_env(env, solver=solver) for env in envs]
    obs = np.stack([env.reset(seed=0)[0] for env in envs])
    starts = np.ones(3, dtype=bool)
    for step in range(20):
        if step == 10:
            obs[1] = envs[1].reset(seed=1)[0]
            starts[1] = True
        actions, _ = mapped.predict(obs, episode_start=starts)
        assert actions.shape == (3, 2) and actions.dtype == np.float32
        for i, policy in enumerate(singles):
            single, _ = policy.predict(obs[i], episode_start=starts[i : i + 1])
            np.testing.assert_allclose(actions[i], single, atol=1e-7)
            st, ref = mapped.last_stats[i], policy.last_stats[0]
            assert st.cold_start == ref.cold_start == bool(starts[i])
            if solver == "rti":
                assert (st.fallback, st.iterations, st.status) == (ref.fallback, ref.iterations, ref.status)
                np.testing.assert_allclose(
                    (st.qp_primal, st.qp_dual, st.step), (ref.qp_primal, ref.qp_dual, ref.step), rtol=1e-6, atol=1e-10
                )
            else:
                assert st.fallback == ref.fallback and st.iterations == -1 and st.status == "mapped"
            assert st.cost == pytest.approx(ref.cost, abs=1e-9)
            np.testing.assert_allclose(st.states, ref.states, atol=1e-9)
            np.testing.assert_allclose(st.commands, ref.commands, atol=1e-9)
        obs = np.stack([env.step(a)[0] for env, a in zip(envs, actions)])
        starts[:] = False
    assert mapped.solves == 60 and mapped.fallbacks == 0
    if solver == "sqp":
        assert list(mapped.backend._mapped) == [3]  # built once for the batch size
    # A single observation goes through the same mapped path (a batch of one) for sqpmethod, the per-env call for
    # the RTI.
    action, _ = mapped.predict(obs[0])
    assert action.shape == (2,) and mapped.solves == 61


@pytest.mark.parametrize("solver", ["rti", "sqp"])
def test_mapped_batch_falls_back_per_env(solver: str) -> None:
    """In one mapped call an infeasible hard problem falls back to (28) while its neighbour keeps its plan."""
    config = MPCConfig(
        terminal_constraint="hard", epsilon=1e-3, cold_max_iter=20, max_iter=20, batch="map", solver=solver
    )
    policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=config)
    obs = np.stack([observation(9.0, 0.0, 0.0, 1.0, 0.0), observation(0.0, 0.0, 0.0, 1.0, 0.75)])
    actions, _ = policy.predict(obs)
    assert [st.fallback for st in policy.last_stats] == [True, False]
    assert "fallback" in policy.last_stats[0].status and math.isnan(policy.last_stats[0].cost)
    np.testing.assert_allclose(actions[0], terminal_action(9.0, 0.0, 0.0, 1.0, 0.0, ROBOT), atol=1e-6)
    np.testing.assert_allclose(actions[1], velocity_to_diamond(1.0, 0.75, ROBOT), atol=1e-6)
    assert policy.fallbacks == 1 and policy.solves == 2


def test_episode_start_resets_the_warm_start(rti: ADRCMPCPolicy) -> None:
    obs = np.stack([observation(0.3, 0.1, 0.0, 1.0, 0.0)] * 2)
    rti.predict(obs, episode_start=np.array([True, True]))
    rti.predict(obs)
    assert [st.cold_start for st in rti.last_stats] == [False, False]
    rti.predict(obs, episode_start=np.array([False, True]))
    assert [st.cold_start for st in rti.last_stats] == [False, True]
    rti.predict(obs, episode_start=[0, 1])  # 0/1 are bools too
    assert [st.cold_start for st in rti.last_stats] == [False, True]


def test_evaluate_policy_runs_unchanged() -> None:
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv

    vec_env = make_vec_env(
        "WMRTrack-v0", n_envs=2, vec_env_cls=DummyVecEnv, env_kwargs={"scenario": "circle", "duration": 0.2}
    )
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


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"solver": "osqp"}, "solver='osqp'.*valid choices"),
        ({"horizon_steps": 0}, "horizon_steps"),
        ({"horizon_dt": -0.1}, "horizon_dt"),
        ({"terminal_constraint": "maybe"}, "terminal_constraint.*valid choices"),
        ({"max_iter": 0}, "max_iter"),
        ({"time_budget": 0.0}, "time_budget"),
        ({"qpsol": "osqp"}, "qpsol='osqp'.*valid choices"),
        ({"batch": "vector"}, "batch='vector'.*valid choices"),
        ({"batch_threads": 0}, "batch_threads"),
        ({"tol": True}, "MPCConfig.tol"),
        ({"horizon_steps": True}, "MPCConfig.horizon_steps"),
        ({"horizon_steps": 30.0}, "MPCConfig.horizon_steps"),
        ({"horizon_dt": "0.1"}, "MPCConfig.horizon_dt"),
        ({"max_iter": False}, "MPCConfig.max_iter"),
        ({"k1": complex(1, 1)}, "MPCConfig.k1"),
        ({"slack_weight": float("nan")}, "MPCConfig.slack_weight"),
        ({"codegen": "yes"}, "codegen='yes'.*valid choices"),
        ({"solver": ["rti"]}, "MPCConfig.solver"),
        ({"qp_tol": -1.0}, "MPCConfig.qp_tol"),
    ],
)
def test_bad_config(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MPCConfig(**kwargs)


def test_bad_epsilon() -> None:
    with pytest.raises(ValueError, match="epsilon"):
        ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(epsilon=3.0))


def test_bad_observation(rti: ADRCMPCPolicy) -> None:
    with pytest.raises(ValueError, match="observation must have shape"):
        rti.predict(np.zeros(LAYOUT.size - 2))
    with pytest.raises(ValueError, match="observation must have shape"):
        rti.predict(np.zeros((2, 3, LAYOUT.size)))
    with pytest.raises(ValueError, match="episode_start"):
        rti.predict(np.zeros((2, LAYOUT.size)), episode_start=np.array([True, False, True]))
    good = observation(0.1, 0.2, 0.0, 1.0, 0.0)
    for bad in (good.astype(complex) + 1j, [str(x) for x in good], "abc", None, {"a": 1}, good.astype(object)):
        with pytest.raises(ValueError, match="observation"):
            rti.predict(bad)
    for start in (["yes"], "yes", [2], [object()]):
        with pytest.raises(ValueError, match="episode_start"):
            rti.predict(good, episode_start=start)


def test_bad_policy_arguments() -> None:
    with pytest.raises(ValueError, match="control_dt"):
        ADRCMPCPolicy(ROBOT, LAYOUT, True)
    with pytest.raises(ValueError, match="control_dt"):
        ADRCMPCPolicy(ROBOT, LAYOUT, "0.01")
    with pytest.raises(ValueError, match="robot"):
        ADRCMPCPolicy("robot", LAYOUT, 0.01)
    with pytest.raises(ValueError, match="config"):
        ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config={"solver": "rti"})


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


def test_from_env_refuses_what_it_cannot_honour():
    import gymnasium as gym

    from baselines.terminal_controller import TerminalControllerPolicy

    velocity_env = gym.make("WMRTrack-v0", action_mode="velocity")
    with pytest.raises(ValueError, match="action_mode='velocity'"):
        ADRCMPCPolicy.from_env(velocity_env)
    with pytest.raises(ValueError, match="action_mode='velocity'"):
        TerminalControllerPolicy.from_env(velocity_env)
    with pytest.raises(ValueError, match=r"unknown MPCConfig field\(s\) \['horizon'\]; valid choices"):
        ADRCMPCPolicy.from_env(gym.make("WMRTrack-v0"), horizon=3.0)


def test_from_env_takes_the_native_vector_env():
    import gymnasium as gym

    vec = gym.make_vec("WMRTrack-v0", num_envs=3, vectorization_mode="vector_entry_point", duration=0.05)
    policy = ADRCMPCPolicy.from_env(vec)
    obs, _ = vec.reset(seed=0)
    actions, _ = policy.predict(obs)
    assert actions.shape == (3, 2) and np.all(np.abs(actions) <= 1)
