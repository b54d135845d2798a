"""The real-time iteration (baselines.mpc_rti): its QP step against sqpmethod's, its converged mode against IPOPT,
the direct HPIPM QP against CasADi's conic one, compiled against VM code, its fallback, and the policy's pickling
and process pools.

Speed is measured by ``benchmarks/mpc_solve_time.py``, never here.
"""

from __future__ import annotations

import multiprocessing
import pickle

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest

import wmr_gym  # noqa: F401  (registers WMRTrack-v0)
from baselines.mpc import ADRCMPCPolicy, MPCConfig
from baselines.mpc_codegen import find_compiler
from baselines.terminal_controller import TerminalControllerPolicy, terminal_action
from wmr_gym.model import RobotParams, constraint_value, diamond_to_velocity
from wmr_gym.observation import ObservationLayout

ROBOT = RobotParams()
LAYOUT = ObservationLayout(preview_steps=30, preview_dt=0.1)


def parameters(x_e: float, y_e: float, theta_e: float, v_r: float, w_r: float, n: int = 30) -> np.ndarray:
    return np.concatenate(([x_e, y_e, theta_e], np.tile([v_r, w_r], n + 1)))


def observation(x_e: float, y_e: float, theta_e: float, v_r: float, w_r: float) -> np.ndarray:
    obs = np.zeros(LAYOUT.size, dtype=np.float32)
    obs[:8] = (x_e, y_e, np.sin(theta_e), np.cos(theta_e), v_r, w_r, v_r, w_r)
    obs[LAYOUT.preview] = np.tile((v_r, w_r), LAYOUT.preview_steps)
    return obs


def closed_loop(policy: ADRCMPCPolicy, scenario: str = "circle", steps: int = 60) -> tuple[np.ndarray, list]:
    env = gym.make("WMRTrack-v0", scenario=scenario, duration=steps * 0.01)
    obs, _ = env.reset(seed=0)
    actions, plans = [], []
    for _ in range(steps):
        action, _ = policy.predict(obs)
        actions.append(action)
        plans.append(policy.last_stats[0].states)
        obs = env.step(action)[0]
    env.close()
    return np.array(actions), plans


def gauss_newton_sqpmethod(policy: ADRCMPCPolicy) -> ca.Function:
    """sqpmethod on the policy's NLP, with the RTI's Gauss-Newton Hessian as its Hessian of the Lagrangian, one
    iteration, full step (no line search): the reference the RTI's first QP step must equal."""
    pb = policy.backend.problem
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", pb.layout.ng)
    j_r = ca.jacobian(pb.residuals, pb.w)
    hessian = lam_f * (2 * ca.mtimes(j_r.T, j_r) + ca.hessian(pb.exact_quadratic, pb.w)[0])
    hess_lag = ca.Function("nlp_hess_l", [pb.w, pb.p, lam_f, lam_g], [hessian], ["x", "p", "lam_f", "lam_g"], ["hess"])
    qp_opts = {**pb.layout.hpipm_structure(), "hpipm": {"mode": "robust", "res_g_max": 1e-10}, "error_on_fail": False}
    return ca.nlpsol(
        "gn_sqp",
        "sqpmethod",
        pb.nlp,
        {
            "qpsol": "hpipm",
            "qpsol_options": qp_opts,
            "hess_lag": hess_lag,
            "max_iter": 1,
            "max_iter_ls": 0,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "print_time": False,
            "error_on_fail": False,
        },
    )


@pytest.fixture(scope="module")
def rti() -> ADRCMPCPolicy:
    return ADRCMPCPolicy(ROBOT, LAYOUT, 0.01)


# --- the QP step ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("start", ["cold guess", "shifted plan"])
def test_first_qp_step_equals_sqpmethods_first_iteration(rti: ADRCMPCPolicy, start: str) -> None:
    """From the same linearization point, one RTI step is sqpmethod's first iteration with the same (Gauss-Newton)
    Hessian: the same QP, solved to HPIPM's tolerance."""
    pb, machinery = rti.backend.problem, rti.backend.rti
    p = parameters(0.5, -0.3, 0.2, 1.0, 0.5)
    w_lin = np.asarray(machinery.cold(p[:3], p[3:])).ravel()
    if start == "shifted plan":
        # A plan from a previous measurement, shifted by h: X_0 is then not the new measurement.
        previous, _ = machinery.iterate(w_lin, p)
        w_lin = np.asarray(ca.mtimes(machinery._mw, previous)).ravel()
        p = parameters(0.49, -0.29, 0.19, 1.0, 0.5)
    w_rti, info = machinery.iterate(w_lin, p)
    lbx, ubx = pb.lbx.copy(), pb.ubx.copy()
    lbx[:3] = ubx[:3] = p[:3]
    solver = gauss_newton_sqpmethod(rti)
    sol = solver(x0=w_lin, p=p, lbx=lbx, ubx=ubx, lbg=pb.lbg, ubg=pb.ubg)
    assert solver.stats()["iter_count"] == 1
    step = np.asarray(sol["x"]).ravel() - w_lin
    assert np.abs(step).max() > 1e-3  # a real step, not a fixed point
    np.testing.assert_allclose(np.asarray(w_rti).ravel(), np.asarray(sol["x"]).ravel(), atol=1e-7)
    info = np.asarray(info).ravel()
    assert info[5] < 1e-9 and info[6] < 1e-9  # the QP's own residuals


def test_converged_mode_equals_ipopt() -> None:
    """MPCConfig.converged(): the same QP machinery iterated to convergence reaches IPOPT's optimum (tolerance
    1e-10), cold and after a warm shift."""
    converged = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig.converged())
    ipopt = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(solver="ipopt", tol=1e-10))
    for obs in (
        observation(0.5, -0.3, 0.2, 1.0, 0.5),
        observation(0.45, -0.25, 0.18, 1.0, 0.5),
        observation(1.5, 2.0, -0.4, 0.8, -0.2),
    ):
        a_rti, _ = converged.predict(obs)
        a_ipopt, _ = ipopt.predict(obs)
        st, ref = converged.last_stats[0], ipopt.last_stats[0]
        assert st.success and ref.success and "converged" in st.status and st.step <= 1e-8
        np.testing.assert_allclose(a_rti, a_ipopt, atol=2e-6)
        np.testing.assert_allclose(st.states, ref.states, atol=1e-5)
        # IPOPT relaxes the slack's bound sigma >= 0 by 1e-8, worth 1e-5 of the penalty 1e3 sigma.
        assert st.cost == pytest.approx(ref.cost, abs=3e-5)


def test_one_rti_step_per_control_step_by_default(rti: ADRCMPCPolicy) -> None:
    """The default takes exactly one QP step per warm control step and reports what it did."""
    rti.predict(observation(0.5, -0.3, 0.2, 1.0, 0.5), episode_start=[True])
    rti.predict(observation(0.49, -0.3, 0.2, 1.0, 0.5))
    st = rti.last_stats[0]
    assert st.iterations == 1 and st.status == "QP step accepted" and not st.cold_start
    assert st.qp_primal < 1e-8 and st.qp_dual < 1e-8 and 0 < st.step < 1.0
    assert st.infeasibility < 1e-3 and np.isfinite(st.cost)


# --- the direct HPIPM QP ---------------------------------------------------------------------------------------

needs_compiler = pytest.mark.skipif(find_compiler() is None, reason="no C compiler: only the conic QP exists here")


@pytest.fixture(scope="module")
def conic() -> ADRCMPCPolicy:
    return ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(qp_interface="conic"))


@needs_compiler
@pytest.mark.parametrize("kind", ["cold", "warm", "iterate"])
def test_direct_qp_gives_the_conic_step(rti: ADRCMPCPolicy, conic: ADRCMPCPolicy, kind: str) -> None:
    """HPIPM called with its workspace kept (baselines.hpipm_qp) solves the conic plugin's QP: the same step (to the
    last bit where it was compared) and the same step statistics, multipliers' signs included (the dual residual
    uses them)."""
    assert rti.direct_qp and not conic.direct_qp
    p = parameters(0.5, -0.3, 0.2, 1.0, 0.5)
    w_in = np.asarray(rti.backend.rti.cold(p[:3], p[3:])).ravel()
    if kind != "cold":
        w_in = np.asarray(rti.backend.rti.iterate(w_in, p)[0]).ravel()
    step = {"cold": "cold_step", "warm": "warm", "iterate": "iterate"}[kind]
    (w_d, info_d), (w_c, info_c) = (getattr(policy.backend.rti, step)(w_in, p) for policy in (rti, conic))
    np.testing.assert_allclose(np.asarray(w_d).ravel(), np.asarray(w_c).ravel(), rtol=0, atol=1e-7)
    info_d, info_c = np.asarray(info_d).ravel(), np.asarray(info_c).ravel()
    np.testing.assert_allclose(info_d, info_c, rtol=1e-7, atol=1e-12)
    assert info_d[5] < 1e-9 and info_d[6] < 1e-9  # a solved QP: the multipliers are conic's, signs included


@needs_compiler
def test_direct_qp_outputs_are_conics(rti: ADRCMPCPolicy, conic: ADRCMPCPolicy) -> None:
    """The QP Functions alone: primal solution and both multipliers equal, and an ill-posed QP (lbx > ubx) fails the
    call in both, as conic's input check does."""
    p = parameters(1.0, 2.0, 0.5, 1.0, 0.75)
    w_in = np.asarray(rti.backend.rti.cold(p[:3], p[3:])).ravel()
    names = ("w_lin", "h", "g", "a", "lba", "uba", "lbx", "ubx")
    qp_in = dict(zip(names, rti.backend.rti.linearization["cold"](w_in, p)))
    del qp_in["w_lin"]
    direct, reference = rti.backend.rti.qp(**qp_in), conic.backend.rti.qp(**qp_in)
    for key in ("x", "lam_a", "lam_x"):
        np.testing.assert_allclose(np.asarray(direct[key]), np.asarray(reference[key]), rtol=1e-9, atol=1e-9)
    assert float(direct["stats"][0]) == 0 and float(direct["stats"][1]) == conic.backend.rti.qp.stats()["iter_count"]
    bad = dict(qp_in, lbx=ca.DM(qp_in["ubx"]) + 1.0)
    for qp in (rti.backend.rti.qp, conic.backend.rti.qp):
        with pytest.raises(RuntimeError):
            qp(**bad)


@needs_compiler
def test_direct_and_conic_qp_give_the_same_closed_loop(rti: ADRCMPCPolicy, conic: ADRCMPCPolicy) -> None:
    rti.reset(1), conic.reset(1)  # module-wide policies: start both episodes cold
    a_direct, plans_direct = closed_loop(rti, steps=50)
    a_conic, plans_conic = closed_loop(conic, steps=50)
    np.testing.assert_allclose(a_direct, a_conic, rtol=0, atol=1e-6)
    for p_d, p_c in zip(plans_direct, plans_conic):
        np.testing.assert_allclose(p_d, p_c, atol=1e-7)


@needs_compiler
@pytest.mark.parametrize("threads", [1, 2])
def test_direct_qp_mapped_batch_equals_per_env(threads: int) -> None:
    """The direct QP in the mapped step (serial, and on threads: one HPIPM workspace per thread) gives the per-env
    path's commands and plans."""
    envs = [gym.make("WMRTrack-v0", scenario=s, duration=0.2) for s in ("circle", "parallel_parking", "regulation")]
    mapped = ADRCMPCPolicy.from_env(envs[0], batch="map", batch_threads=threads)
    single = ADRCMPCPolicy.from_env(envs[0])
    assert mapped.direct_qp and single.direct_qp
    obs = np.stack([env.reset(seed=0)[0] for env in envs])
    singles = [pickle.loads(pickle.dumps(single)) for _ in envs]
    for _ in range(10):
        actions, _ = mapped.predict(obs)
        for i, policy in enumerate(singles):
            np.testing.assert_allclose(actions[i], policy.predict(obs[i])[0], rtol=0, atol=1e-7)
            np.testing.assert_allclose(mapped.last_stats[i].states, policy.last_stats[0].states, atol=1e-9)
        obs = np.stack([env.step(a)[0] for env, a in zip(envs, actions)])
    assert mapped.fallbacks == 0


def test_direct_qp_that_cannot_be_built_falls_back_to_conic_and_says_so_once(monkeypatch, rti: ADRCMPCPolicy) -> None:
    import warnings

    import baselines.hpipm_qp as hpipm_qp

    monkeypatch.setattr(hpipm_qp, "find_compiler", lambda: None)
    monkeypatch.setattr(hpipm_qp, "_warned_conic", False)
    with pytest.warns(RuntimeWarning, match="needs a C compiler.*conic"):
        policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01)
    assert not policy.direct_qp and policy.compiled == rti.compiled
    rti.reset(1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ADRCMPCPolicy(ROBOT, LAYOUT, 0.01)  # a second policy: no second warning
    with pytest.raises(RuntimeError, match="needs a C compiler"):
        ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(qp_interface="direct"))
    for obs in (observation(0.5, -0.3, 0.2, 1.0, 0.5), observation(0.49, -0.3, 0.2, 1.0, 0.5)):
        a, _ = policy.predict(obs)
        b, _ = rti.predict(obs, episode_start=[policy.last_stats[0].cold_start])
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-7)
        np.testing.assert_allclose(policy.last_stats[0].states, rti.last_stats[0].states, atol=1e-7)


@needs_compiler
def test_direct_qp_policy_pickles_and_rebuilds_it() -> None:
    policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01)
    obs = observation(0.2, 0.1, 0.0, 1.0, 0.3)
    policy.predict(obs)
    clone = pickle.loads(pickle.dumps(policy))
    assert clone.direct_qp and clone.config.qp_interface == "auto"
    np.testing.assert_array_equal(clone.predict(obs)[0], policy.predict(obs)[0])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"qp_interface": "fast"}, r"qp_interface='fast'.*valid choices: \['auto', 'direct', 'conic'\]"),
        ({"qp_interface": "direct", "qpsol": "qrqp"}, "qp_interface='direct'.*qpsol"),
        ({"qp_interface": "direct", "codegen": "vm"}, "qp_interface='direct'.*codegen='vm'"),
    ],
)
def test_bad_qp_interface(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MPCConfig(**kwargs)


def test_the_vm_and_qrqp_use_the_conic_qp() -> None:
    assert not ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(codegen="vm")).direct_qp
    assert not ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(qpsol="qrqp")).direct_qp


# --- compiled code and the VM ----------------------------------------------------------------------------------


@pytest.mark.skipif(find_compiler() is None, reason="no C compiler: only the VM path exists here")
def test_generated_code_and_vm_give_the_same_plans() -> None:
    compiled = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(codegen="c"))
    vm = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(codegen="vm"))
    assert compiled.compiled and not vm.compiled
    a_c, plans_c = closed_loop(compiled, steps=40)
    a_vm, plans_vm = closed_loop(vm, steps=40)
    np.testing.assert_allclose(a_c, a_vm, atol=1e-10)
    for p_c, p_vm in zip(plans_c, plans_vm):
        np.testing.assert_allclose(p_c, p_vm, atol=1e-10)


def test_no_compiler_falls_back_to_the_vm_and_says_so_once(monkeypatch, tmp_path) -> None:
    import baselines.mpc_codegen as codegen

    monkeypatch.setenv("CC", "")
    monkeypatch.setenv("WMRTRACK_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(codegen, "_warned_no_compiler", False)
    with pytest.warns(RuntimeWarning, match="no C compiler found.*virtual machine"):
        policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01)
    assert not policy.compiled
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ADRCMPCPolicy(ROBOT, LAYOUT, 0.01)  # a second policy: no second warning
    with pytest.raises(RuntimeError, match="needs a C compiler"):
        ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(codegen="c"))
    action, _ = policy.predict(observation(0.0, 0.0, 0.0, 1.0, 0.75))
    assert policy.last_stats[0].success and list(tmp_path.iterdir()) == []


@pytest.mark.skipif(find_compiler() is None, reason="no C compiler")
def test_compiled_code_is_cached_by_a_hash_of_the_problem(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("WMRTRACK_CACHE_DIR", str(tmp_path))
    ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(codegen="c"))
    libraries = sorted(tmp_path.glob("*.so"))
    # The linearization's library and the direct QP's.
    assert len(libraries) == 2 and len(list(tmp_path.glob("*_qp_direct_*.so"))) == 1
    # Bounds (epsilon, hard or soft (33)) are inputs of the compiled code: the same libraries serve them.
    ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(codegen="c", epsilon=1.0, terminal_constraint="hard"))
    assert sorted(tmp_path.glob("*.so")) == libraries
    # Another grid is another problem.
    ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(codegen="c", horizon_steps=20, horizon_dt=0.15))
    assert len(list(tmp_path.glob("*.so"))) == 4


# --- the fallback ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("qp_interface", ["auto", "conic"])
def test_a_failed_qp_falls_back_to_law_28_and_restarts_cold(qp_interface: str) -> None:
    """HPIPM capped at one iteration cannot solve the QP: its residuals reject the step, the command is (28)
    projected onto the diamond, the failure is counted, and the next step starts cold (either QP interface)."""
    policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(qp_max_iter=1, qp_interface=qp_interface))
    obs = observation(1.0, 2.0, 0.5, 1.0, 0.75)
    for _ in range(2):
        action, _ = policy.predict(obs)
        st = policy.last_stats[0]
        assert st.fallback and not st.success and "QP step rejected" in st.status and np.isnan(st.cost)
        assert st.cold_start
        np.testing.assert_allclose(action, terminal_action(1.0, 2.0, 0.5, 1.0, 0.75, ROBOT), atol=1e-6)
        assert constraint_value(*diamond_to_velocity(*action.astype(float), ROBOT), ROBOT) <= 1.0 + 1e-9
    assert policy.fallbacks == policy.solves == 2


def test_a_non_finite_step_falls_back(monkeypatch) -> None:
    """A QP that returns garbage (NaN) is rejected the same way."""
    policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01)
    machinery = policy.backend.rti
    real = machinery.solve_one

    def broken(*args, **kwargs):
        plan, info, steps = real(*args, **kwargs)
        info = info.copy()
        info[5] = np.nan
        return plan, info, steps

    monkeypatch.setattr(machinery, "solve_one", broken)
    action, _ = policy.predict(observation(0.3, 0.0, 0.0, 1.0, 0.0))
    assert policy.last_stats[0].fallback and "non-finite" in policy.last_stats[0].status
    np.testing.assert_allclose(action, terminal_action(0.3, 0.0, 0.0, 1.0, 0.0, ROBOT), atol=1e-6)


# --- pickling and process pools --------------------------------------------------------------------------------


def test_pickle_is_small_and_continues_the_episode() -> None:
    """A policy pickles by its settings and warm starts (kilobytes, not its solver) and the copy continues with the
    same commands, warm start included."""
    env = gym.make("WMRTrack-v0", scenario="circle", duration=0.4)
    policy = ADRCMPCPolicy.from_env(env)
    obs, _ = env.reset(seed=0)
    for _ in range(10):
        action, _ = policy.predict(obs)
        obs = env.step(action)[0]
    blob = pickle.dumps(policy)
    assert len(blob) < 50_000, len(blob)
    clone = pickle.loads(blob)
    assert clone.config == policy.config and clone.solves == policy.solves
    for _ in range(10):
        a, _ = policy.predict(obs)
        b, _ = clone.predict(obs)
        assert not clone.last_stats[0].cold_start
        np.testing.assert_array_equal(a, b)
        obs = env.step(a)[0]
    env.close()


@pytest.mark.parametrize("solver", ["sqp-rti", "ipopt"])
def test_other_solvers_pickle_too(solver: str) -> None:
    policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01, config=MPCConfig(solver=solver))
    obs = observation(0.2, 0.1, 0.0, 1.0, 0.3)
    policy.predict(obs)
    clone = pickle.loads(pickle.dumps(policy))
    np.testing.assert_allclose(clone.predict(obs)[0], policy.predict(obs)[0], atol=1e-9)


def test_terminal_controller_pickles() -> None:
    policy = TerminalControllerPolicy(ROBOT, LAYOUT)
    clone = pickle.loads(pickle.dumps(policy))
    obs = observation(0.2, 0.1, 0.0, 1.0, 0.3)
    np.testing.assert_array_equal(clone.predict(obs)[0], policy.predict(obs)[0])


@pytest.mark.parametrize("method", ["fork", "spawn"])
def test_policy_in_a_process_pool(method: str) -> None:
    """Handed to a pool of either start method, the policy runs in the worker and gives the parent's command; a
    hang would fail on the timeout instead of blocking the suite."""
    if method not in multiprocessing.get_all_start_methods():
        pytest.skip(f"no {method} start method here")
    policy = ADRCMPCPolicy(ROBOT, LAYOUT, 0.01)
    obs = observation(0.5, -0.3, 0.2, 1.0, 0.5)
    expected, _ = pickle.loads(pickle.dumps(policy)).predict(obs)
    with multiprocessing.get_context(method).Pool(1) as pool:
        action, _ = pool.apply_async(policy.predict, (obs,)).get(timeout=120)
    np.testing.assert_array_equal(action, expected)
