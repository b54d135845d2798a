"""The episode rules as users meet them: pickling and copies, bounds on every size and rate, strict input, and
the single env and the vector env accepting and rejecting exactly the same arguments and actions."""

import copy
import math
import pickle
import time
import tracemalloc

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from wmr_gym import SCENARIOS, SERVOS, WMRTrackEnv
from wmr_gym.model import RobotParams, constraint_value
from wmr_gym.rules import CONFIG_FIELDS, MAX_PREVIEW_STEPS, MAX_REFERENCE_ROWS, MAX_SUBSTEPS
from wmr_gym.vector import WMRTrackVectorEnv

DISTURBANCES = ["paper", "none", "random"]


def _steps(env, actions):
    out = []
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        out.append((obs, reward, terminated, truncated, info["pose"], info["velocity"]))
        if terminated or truncated:
            break
    return out


@pytest.mark.parametrize("scenario", list(SCENARIOS))
@pytest.mark.parametrize("inner_loop", list(SERVOS))
@pytest.mark.parametrize("disturbance", DISTURBANCES)
def test_env_pickles_mid_episode_and_continues_bit_for_bit(scenario, inner_loop, disturbance):
    env = gym.make(
        "WMRTrack-v0", scenario=scenario, inner_loop=inner_loop, disturbance=disturbance, initial_pose_noise=0.1
    )
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    _steps(env, rng.uniform(-1, 1, (40, 2)).astype(np.float32))
    clone = pickle.loads(pickle.dumps(env))
    actions = rng.uniform(-1, 1, (40, 2)).astype(np.float32)
    a, b = _steps(env, actions), _steps(clone, actions)
    assert len(a) == len(b) == 40
    for x, y in zip(a, b):
        for u, v in zip(x, y):
            assert np.array_equal(u, v)
    # The generator travelled too: the next episodes are the same.
    assert np.array_equal(env.reset()[0], clone.reset()[0])


@pytest.mark.parametrize("inner_loop", ["adrc", "pi"])
def test_vector_env_pickles_and_continues_bit_for_bit(inner_loop):
    env = gym.make_vec(
        "WMRTrack-v0",
        num_envs=3,
        vectorization_mode="vector_entry_point",
        scenario="random",
        disturbance="random",
        inner_loop=inner_loop,
        duration=0.5,
    )
    env.reset(seed=0)
    for _ in range(30):
        env.step(np.full((3, 2), 0.3, np.float32))
    clone = pickle.loads(pickle.dumps(env))
    assert clone.unwrapped.physics_backend == env.unwrapped.physics_backend
    for _ in range(80):  # across autoresets
        a, b = env.step(np.full((3, 2), -0.2, np.float32)), clone.step(np.full((3, 2), -0.2, np.float32))
        for x, y in zip(a[:4], b[:4]):
            assert np.array_equal(x, y)


def test_deep_copy_of_a_rendered_env_renders():
    env = gym.make("WMRTrack-v0", render_mode="rgb_array", duration=1.0)
    env.reset(seed=0)
    env.render()
    for _ in range(5):
        env.step(np.array([0.5, 0.1], np.float32))
    twin = copy.deepcopy(env)
    frame, original = twin.render(), env.render()
    assert frame.shape == (480, 480, 3) and np.array_equal(frame, original)
    vec = gym.make_vec(
        "WMRTrack-v0", num_envs=2, vectorization_mode="vector_entry_point", render_mode="rgb_array", duration=1.0
    )
    vec.reset(seed=0)
    vec.render()
    assert len(copy.deepcopy(vec).render()) == 2


def test_signature_shows_every_keyword_with_its_default():
    import inspect

    params = inspect.signature(WMRTrackEnv).parameters
    assert list(params) == list(CONFIG_FIELDS)
    assert params["control_dt"].default == 0.01 and params["scenario"].default == "circle"
    vec_params = inspect.signature(WMRTrackVectorEnv).parameters
    assert list(vec_params)[:2] == ["num_envs", "autoreset_mode"] and set(CONFIG_FIELDS) <= set(vec_params)
    with pytest.raises(TypeError, match="unexpected keyword argument.*'senario'.*valid ones"):
        WMRTrackEnv(senario="circle")


# --- bounds -----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, name, limit",
    [
        ({"duration": 1e6}, "duration", f"{MAX_REFERENCE_ROWS:,}"),
        ({"duration": 1e20}, "duration", f"{MAX_REFERENCE_ROWS:,}"),
        ({"duration": 3600.0, "scenario": "random"}, "duration", f"{MAX_REFERENCE_ROWS:,}"),
        ({"preview_steps": 10**4}, "preview_steps", str(MAX_PREVIEW_STEPS)),
        ({"inner_dt": 1e-300}, "inner_dt", f"{MAX_SUBSTEPS:,}"),
        ({"inner_dt": 1e-9}, "inner_dt", f"{MAX_SUBSTEPS:,}"),
        ({"max_tracking_error": 1e300}, "max_tracking_error", "1e+06"),
        ({"control_dt": 1e308}, "control_dt", "10"),
        ({"initial_pose_noise": [1e308, 0, 0]}, "initial_pose_noise", "1000000"),
        ({"initial_pose": [1e300, 0, 0]}, "initial_pose", "1000000"),
    ],
)
def test_sizes_and_rates_have_ceilings_named_in_the_error(kwargs, name, limit):
    start = time.perf_counter()
    with pytest.raises(ValueError) as single:
        WMRTrackEnv(**kwargs)
    message = str(single.value)
    assert message.startswith(name) and limit in message
    with pytest.raises(ValueError) as vector:
        WMRTrackVectorEnv(num_envs=2, **kwargs)
    assert str(vector.value) == message
    assert time.perf_counter() - start < 5.0


def test_vector_env_refuses_reference_tables_beyond_a_gigabyte():
    with pytest.raises(ValueError, match=r"num_envs=512 .* GiB of reference tables, above the limit of 1 GiB; "):
        WMRTrackVectorEnv(num_envs=512, scenario="random", duration=900.0)
    # Lanes of a deterministic scenario share one table, so many lanes of a long one fit.
    WMRTrackVectorEnv(num_envs=512, scenario="double_lane_change", duration=900.0)


def test_the_longest_accepted_episode_resets_within_the_budget():
    env = WMRTrackEnv(scenario="random", duration=(MAX_REFERENCE_ROWS - 400) * 0.01)
    tracemalloc.start()
    start = time.perf_counter()
    env.reset(seed=0)
    elapsed = time.perf_counter() - start
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    # The machine is shared, so the time bound is loose; the memory bound is not.
    assert peak < 0.5e9 and elapsed < 10.0


# --- strict input -------------------------------------------------------------------------------------------


def test_float32_arguments_stand_for_the_value_they_round_from():
    env = WMRTrackEnv(
        control_dt=np.float32(0.01), inner_dt=np.float32(0.001), preview_dt=np.float32(0.1), duration=np.float32(2.0)
    )
    assert env.control_dt == 0.01 and env.substeps == 10 and env.max_steps == 200


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"inner_loop": ["adrc"]}, "inner_loop"),
        ({"scenario": ["circle"]}, "scenario"),
        ({"initial_pose": "abc"}, "initial_pose"),
        ({"initial_velocity": "abc"}, "initial_velocity"),
        ({"initial_pose": {}}, "initial_pose"),
        ({"initial_pose": (1, 2, 3j)}, "initial_pose"),
        ({"initial_pose": ["1", 2, 3]}, "initial_pose"),
        ({"control_dt": True}, "control_dt"),
        ({"control_dt": "0.01"}, "control_dt"),
        ({"preview_steps": True}, "preview_steps"),
        ({"preview_steps": 30.0}, "preview_steps"),
        ({"duration": 1j}, "duration"),
        ({"max_tracking_error": [10]}, "max_tracking_error"),
        ({"initial_pose_noise": {"x": 1}}, "initial_pose_noise"),
        ({"action_mode": None}, "action_mode"),
        ({"render_mode": ["rgb_array"]}, "render_mode"),
    ],
)
def test_arguments_of_the_wrong_kind_raise_value_errors_naming_them(kwargs, name):
    with pytest.raises(ValueError) as single:
        WMRTrackEnv(**kwargs)
    assert str(single.value).startswith(name)
    with pytest.raises(ValueError) as vector:
        WMRTrackVectorEnv(num_envs=2, **kwargs)
    # The same message, but for the render modes each env supports.
    assert str(vector.value).startswith(name)
    assert name == "render_mode" or str(vector.value) == str(single.value)


@pytest.mark.parametrize(
    "action",
    [
        "ab",
        {"s1": 0.1},
        (x for x in (0.1, 0.2)),
        [0.1, 0.2j],
        np.array([0.1, 0.2j]),
        ["0.1", "0.2"],
        [True, False],
        np.array([True, False]),
        [[0.1, 0.2]],
        [0.1, [0.2]],
        None,
        object(),
        {0.1, 0.2},
        0.5,
    ],
)
def test_actions_of_the_wrong_kind_raise_value_errors_naming_the_action(action):
    env = WMRTrackEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"^action"):
        env.step(action)
    vec = WMRTrackVectorEnv(num_envs=1)
    vec.reset(seed=0)
    batched = [action] if not isinstance(action, np.ndarray) else action[None]
    with pytest.raises(ValueError, match=r"^actions"):
        vec.step(batched)


def test_lists_and_integer_arrays_are_actions_too():
    env = WMRTrackEnv()
    env.reset(seed=0)
    for action in ([0.1, 0.2], (0, 1), np.array([1, 0])):
        env.step(action)


def test_a_huge_finite_velocity_command_is_projected_onto_the_diamond():
    robot = RobotParams()
    env = WMRTrackEnv(action_mode="velocity")
    env.reset(seed=0)
    for command in ([1e308, 1e308], [-1e308, 1e300], [1e308, -1e308]):
        _, reward, terminated, _, info = env.step(np.array(command))
        assert info["command_projected"] and np.all(np.isfinite(info["command"])) and math.isfinite(reward)
        assert constraint_value(*info["command"], robot) == pytest.approx(1.0)
        assert not terminated
    vec = WMRTrackVectorEnv(num_envs=2, action_mode="velocity")
    vec.reset(seed=0)
    _, _, _, _, info = vec.step(np.array([[1e308, 1e308], [0.1, 0.1]]))
    assert info["command_projected"].tolist() == [True, False] and np.isfinite(info["command"]).all()


# --- property tests: every input works or raises a ValueError naming it, the same in both envs ----------------

_junk = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.complex_numbers(max_magnitude=10),
    st.text(max_size=4),
    st.lists(st.floats(-10, 10), max_size=4),
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
)
_ARGUMENTS = {
    "scenario": st.one_of(st.sampled_from(list(SCENARIOS)), _junk),
    "disturbance": st.one_of(st.sampled_from(DISTURBANCES), _junk),
    "inner_loop": st.one_of(st.sampled_from(list(SERVOS)), _junk),
    "control_dt": st.one_of(st.sampled_from([0.01, 0.02, 0.05, 0.1, np.float32(0.01)]), _junk),
    "inner_dt": st.one_of(st.sampled_from([0.001, 0.002, 0.005, 1e-12]), _junk),
    "preview_steps": st.one_of(st.integers(-2, 2000), _junk),
    "preview_dt": st.one_of(st.sampled_from([0.1, 0.05, 0.2, 0.01]), _junk),
    "duration": st.one_of(st.sampled_from([0.05, 1.0, 1e4, 1e30]), _junk),
    "initial_pose": st.one_of(st.lists(st.floats(-1e7, 1e7), min_size=3, max_size=3), _junk),
    "initial_pose_noise": st.one_of(st.floats(0, 1e7), st.lists(st.floats(-1, 1e7), min_size=3, max_size=3), _junk),
    "initial_velocity": st.one_of(st.lists(st.floats(-200, 200), min_size=2, max_size=2), _junk),
    "max_tracking_error": st.one_of(st.floats(0, 1e7), _junk),
    "action_mode": st.one_of(st.sampled_from(["normalized", "velocity"]), _junk),
    "plant_robot": st.one_of(st.just(RobotParams(m=5.0)), _junk),
    "robot_randomization": st.one_of(
        st.floats(-0.5, 1.5),
        st.dictionaries(st.sampled_from(["m", "I0", "r", "d", "L", "x"]), st.floats(-0.5, 1.0), max_size=3),
        _junk,
    ),
    "observation_noise": st.one_of(st.floats(-0.1, 200), st.lists(st.floats(-0.1, 1), min_size=5, max_size=5), _junk),
    "servo_noise": st.one_of(st.floats(-0.1, 200), st.lists(st.floats(-0.1, 1), min_size=2, max_size=2), _junk),
    "action_delay": st.one_of(st.integers(-2, 2000), _junk),
    "torque_limit": st.one_of(
        st.none(), st.floats(-1, 1e7), st.lists(st.floats(-1, 50), min_size=2, max_size=2), _junk
    ),
}


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.fixed_dictionaries({}, optional=_ARGUMENTS))
def test_every_argument_works_or_raises_a_value_error_naming_it(kwargs):
    start = time.perf_counter()
    try:
        env = WMRTrackEnv(**kwargs)
    except ValueError as error:
        message = str(error)
        assert any(
            message.startswith(name) or f"{name}=" in message[:40] or f"scenario {name}" in message for name in kwargs
        ), message
        with pytest.raises(ValueError) as vector:
            WMRTrackVectorEnv(num_envs=2, **kwargs)
        assert str(vector.value) == message
        return
    try:
        env.reset(seed=0)
    except ValueError as error:  # a reference outside the diamond of a given robot: named by the scenario
        assert "scenario" in str(error)
        return
    env.step(env.action_space.sample())
    vec = WMRTrackVectorEnv(num_envs=2, **kwargs)
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (2,) + env.observation_space.shape
    assert time.perf_counter() - start < 20.0


_actions = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=3),
    st.lists(
        st.one_of(st.floats(-2, 2), st.text(max_size=2), st.booleans(), st.complex_numbers(max_magnitude=2)),
        min_size=2,
        max_size=2,
    ),
    st.tuples(st.floats(-1e308, 1e308), st.floats(-1e308, 1e308)),
    _junk,
)


@settings(max_examples=150, deadline=None)
@given(_actions, st.sampled_from(["normalized", "velocity"]))
def test_every_action_works_or_raises_a_value_error_naming_it_in_both_envs(action, action_mode):
    env = WMRTrackEnv(action_mode=action_mode, duration=1.0)
    env.reset(seed=0)
    vec = WMRTrackVectorEnv(num_envs=1, action_mode=action_mode, duration=1.0)
    vec.reset(seed=0)
    try:
        single = env.step(action)
    except ValueError as error:
        assert str(error).startswith("action")
        with pytest.raises(ValueError, match="^actions"):
            vec.step([action])
        return
    batched = vec.step([action])
    assert np.isfinite(single[1]) and np.all(np.isfinite(single[4]["command"]))
    assert np.allclose(batched[0][0], single[0], atol=1e-6) and batched[1][0] == pytest.approx(single[1], rel=1e-9)
    assert env.observation_space.contains(single[0])
