"""The native vector env: equivalence with N single envs, autoreset, seeding, bad input, spaces and the checks
Gymnasium's env checker makes of a single env, done here on the batch."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.utils.passive_env_checker import data_shares_objects
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from gymnasium.vector.utils import batch_space

import wmr_gym
from wmr_gym import DISTURBANCES, SCENARIOS, SERVOS, WMRTrackEnv
from wmr_gym.model import RobotParams
from wmr_gym.vector import WMRTrackVectorEnv

TOLERANCE = dict(rtol=1e-9, atol=1e-9)


def _make_vec(num_envs, **kwargs):
    return gym.make_vec("WMRTrack-v0", num_envs=num_envs, vectorization_mode="vector_entry_point", **kwargs)


def _singles(num_envs, autoreset_mode=AutoresetMode.NEXT_STEP, **kwargs):
    """N single envs behind Gymnasium's own SyncVectorEnv: the reference semantics, info layout included."""
    return SyncVectorEnv([lambda: WMRTrackEnv(**kwargs) for _ in range(num_envs)], autoreset_mode=autoreset_mode)


def _assert_same(ours, theirs, where):
    """Same keys, masks and dtypes; equal arrays to floating-point tolerance (recursing into final_info)."""
    if isinstance(theirs, dict):
        assert set(ours) == set(theirs), where
        for key in theirs:
            _assert_same(ours[key], theirs[key], f"{where}[{key!r}]")
        return
    if isinstance(theirs, tuple):
        assert len(ours) == len(theirs), where
        for k, (a, b) in enumerate(zip(ours, theirs)):
            _assert_same(a, b, f"{where}[{k}]")
        return
    ours, theirs = np.asarray(ours), np.asarray(theirs)
    assert ours.shape == theirs.shape and ours.dtype == theirs.dtype, (where, ours.shape, theirs.shape)
    if theirs.dtype == object:  # final_obs: one observation or None per env
        for a, b in zip(ours, theirs):
            assert (a is None) == (b is None), where
            if b is not None:
                np.testing.assert_allclose(a, b, **TOLERANCE, err_msg=where)
    elif theirs.dtype == bool:
        assert np.array_equal(ours, theirs), where
    else:
        np.testing.assert_allclose(ours, theirs, **TOLERANCE, err_msg=where)


def _compare(kwargs, steps, num_envs=3, seed=11, autoreset_mode=AutoresetMode.NEXT_STEP, action_scale=1.3):
    """Step the vector env and SyncVectorEnv of single envs side by side on the same random actions."""
    ours = _make_vec(num_envs, autoreset_mode=autoreset_mode, **kwargs)
    theirs = _singles(num_envs, autoreset_mode, **kwargs)
    _assert_same(ours.reset(seed=seed), theirs.reset(seed=seed), "reset")
    rng = np.random.default_rng(seed)
    ends = 0
    for k in range(steps):
        # Beyond [-1, 1] now and then, so clipping (and its flag) is compared too.
        actions = rng.uniform(-action_scale, action_scale, (num_envs, 2)).astype(np.float32)
        a, b = ours.step(actions), theirs.step(actions)
        for name, x, y in zip(("obs", "reward", "terminated", "truncated", "info"), a, b):
            _assert_same(x, y, f"step {k} {name}")
        ends += int(np.sum(b[2] | b[3]))
    return ends


@pytest.mark.parametrize("scenario", list(SCENARIOS))
@pytest.mark.parametrize("inner_loop", list(SERVOS))
@pytest.mark.parametrize("disturbance", list(DISTURBANCES))
def test_same_trajectories_as_single_envs(scenario, inner_loop, disturbance):
    """Every scenario x servo x disturbance, over two autoresets (0.2 s episodes, 45 steps), with start noise so
    that every draw of the generator is compared."""
    kwargs = dict(
        scenario=scenario, inner_loop=inner_loop, disturbance=disturbance, duration=0.2, initial_pose_noise=0.2
    )
    assert _compare(kwargs, steps=45) == 2 * 3


def test_same_trajectories_past_the_paper_disturbance_step():
    """The paper's disturbance steps at 10 s: a lane that has run past it next to one that resets."""
    kwargs = dict(scenario="circle", duration=10.05)
    ours, theirs = _make_vec(2, **kwargs), _singles(2, **kwargs)
    ours.reset(seed=0), theirs.reset(seed=0)
    actions = np.full((2, 2), 0.2, np.float32)
    for _ in range(1003):
        a, b = ours.step(actions), theirs.step(actions)
    for x, y in zip(a, b):
        _assert_same(x, y, "after 10 s")


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_autoreset_modes_match_sync_vector_env(mode):
    kwargs = dict(scenario="random", disturbance="random", duration=0.1)
    assert _compare(kwargs, steps=35, autoreset_mode=mode) > 0


def test_velocity_action_mode_matches_single_envs():
    """Commands outside the diamond are projected (and flagged) lane by lane as in the single env."""
    assert _compare(dict(action_mode="velocity", duration=0.1), steps=25, action_scale=8.0) > 0


def test_terminations_match_single_envs():
    """A tight error bound ends episodes early, with the penalty for the time left, in some lanes only."""
    kwargs = dict(scenario="random", inner_loop="ideal", max_tracking_error=0.3, duration=2.0, initial_pose_noise=0.5)
    ours = _make_vec(4, **kwargs)
    theirs = _singles(4, **kwargs)
    _assert_same(ours.reset(seed=5), theirs.reset(seed=5), "reset")
    terminated = 0
    for k in range(60):
        actions = np.full((4, 2), 0.9, np.float32)
        a, b = ours.step(actions), theirs.step(actions)
        for x, y in zip(a, b):
            _assert_same(x, y, f"step {k}")
        terminated += int(b[2].sum())
    assert terminated > 0


def test_next_step_autoreset_returns_the_reset_and_ignores_the_action():
    env = _make_vec(2, scenario="regulation", duration=0.03)
    first, _ = env.reset(seed=0)
    for _ in range(2):
        env.step(np.zeros((2, 2), np.float32))
    _, _, terminated, truncated, _ = env.step(np.zeros((2, 2), np.float32))
    assert truncated.all() and not terminated.any()
    obs, reward, terminated, truncated, info = env.step(np.ones((2, 2), np.float32))
    assert np.array_equal(obs, first)  # a deterministic scenario restarts where it started
    assert np.array_equal(reward, [0.0, 0.0]) and not terminated.any() and not truncated.any()
    assert np.array_equal(info["t"], [0.0, 0.0]) and np.array_equal(info["command"], np.zeros((2, 2)))
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP


def test_same_step_autoreset_reports_the_final_observation():
    env = _make_vec(2, scenario="regulation", duration=0.03, autoreset_mode="same_step")
    assert env.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    first, _ = env.reset(seed=0)
    for _ in range(2):
        obs, *_ = env.step(np.zeros((2, 2), np.float32))
    obs, _, _, truncated, info = env.step(np.zeros((2, 2), np.float32))
    assert truncated.all() and info["_final_obs"].all() and info["_final_info"].all()
    assert np.array_equal(obs, first) and np.array_equal(info["t"], [0.0, 0.0])
    assert info["final_info"]["t"] == pytest.approx([0.03, 0.03])
    assert not np.array_equal(info["final_obs"][0], first[0])


def test_disabled_autoreset_needs_a_masked_reset():
    kwargs = dict(scenario="random", duration=0.02)
    env = _make_vec(3, autoreset_mode=AutoresetMode.DISABLED, **kwargs)
    ref = _singles(3, AutoresetMode.DISABLED, **kwargs)
    _assert_same(env.reset(seed=1), ref.reset(seed=1), "reset")
    for _ in range(2):
        a = np.zeros((3, 2), np.float32)
        _assert_same(env.step(a), ref.step(a), "step")
    with pytest.raises(RuntimeError, match="reset_mask"):
        env.step(np.zeros((3, 2), np.float32))
    mask = np.array([True, False, True])
    _assert_same(
        env.reset(options={"reset_mask": mask}), ref.reset(options={"reset_mask": mask.copy()}), "masked reset"
    )
    with pytest.raises(RuntimeError, match=r"envs \[1\]"):
        env.step(np.zeros((3, 2), np.float32))


def test_reset_seeds_env_i_with_seed_plus_i():
    kwargs = dict(scenario="random", disturbance="random", initial_pose_noise=0.3)
    env = _make_vec(3, **kwargs)
    obs, info = env.reset(seed=40)
    for i in range(3):
        single_obs, single_info = WMRTrackEnv(**kwargs).reset(seed=40 + i)
        np.testing.assert_allclose(obs[i], single_obs, **TOLERANCE)
        np.testing.assert_allclose(info["pose"][i], single_info["pose"], **TOLERANCE)
    assert len({tuple(p) for p in info["pose"]}) == 3  # each lane its own draw
    assert env.unwrapped.np_random_seed == (40, 41, 42)
    assert len(set(map(id, env.unwrapped.np_random))) == 3
    # One seed per env, and None (continue the generator) for some.
    again, _ = env.reset(seed=[40, None, 42])
    assert np.array_equal(again[0], obs[0]) and np.array_equal(again[2], obs[2])
    assert not np.array_equal(again[1], obs[1])


def test_unseeded_resets_continue_each_generator_like_the_single_env():
    kwargs = dict(scenario="random", disturbance="random")
    env = _make_vec(2, **kwargs)
    env.reset(seed=3)
    obs, _ = env.reset()
    for i in range(2):
        single = WMRTrackEnv(**kwargs)
        single.reset(seed=3 + i)
        np.testing.assert_allclose(obs[i], single.reset()[0], **TOLERANCE)


def test_deterministic_scenarios_share_one_reference_table():
    env = _make_vec(8, scenario="circle").unwrapped
    env.reset(seed=0)
    assert env.reference_slots == 1 and env.reference(0) is env.reference(7)
    env = _make_vec(4, scenario="random").unwrapped
    env.reset(seed=0)
    assert env.reference_slots == 4 and len({id(env.reference(i)) for i in range(4)}) == 4
    # Slots are recycled across resets, not grown.
    env.reset()
    assert env.reference_slots == 4


BAD_ARGUMENTS = [
    {"scenario": "mars"},
    {"disturbance": "wind"},
    {"disturbance": 3},
    {"inner_loop": "pid"},
    {"action_mode": "torque"},
    {"inner_dt": 0.003},
    {"control_dt": -0.01},
    {"inner_dt": float("nan")},
    {"preview_dt": 0.015},
    {"preview_dt": 0.001},
    {"preview_steps": 0},
    {"preview_steps": 2.5},
    {"duration": 0},
    {"initial_pose": (1, 2)},
    {"initial_pose": (1, 2, np.inf)},
    {"initial_pose_noise": -1},
    {"initial_velocity": (1, 2, 3)},
    {"robot": {"m": 4}},
    {"reward_weights": (0.1, 0.2)},
    {"max_tracking_error": 0},
]


@pytest.mark.parametrize("kwargs", BAD_ARGUMENTS, ids=lambda k: "-".join(map(str, k)))
def test_bad_arguments_raise_the_single_envs_errors(kwargs):
    with pytest.raises(ValueError) as single:
        WMRTrackEnv(**kwargs)
    with pytest.raises(ValueError) as vector:
        _make_vec(2, **kwargs)
    assert str(vector.value) == str(single.value)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_envs": 0}, "num_envs must be a whole number >= 1"),
        ({"num_envs": 2.0}, "num_envs must be a whole number >= 1"),
        ({"autoreset_mode": "sometimes"}, "autoreset_mode='sometimes' is not known; valid choices: .*next_step"),
        ({"render_mode": "human"}, r"render_mode='human' is not known; valid choices: \['rgb_array', None\]"),
    ],
)
def test_bad_vector_arguments_raise_clear_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        WMRTrackVectorEnv(**{"num_envs": 2, **kwargs})


@pytest.mark.parametrize(
    "actions, match",
    [
        (np.zeros(2), r"actions must have shape \(num_envs, 2\) = \(3, 2\)"),
        (np.zeros((2, 2)), r"actions must have shape \(num_envs, 2\) = \(3, 2\)"),
        (np.array([[0.0, 0.0], [np.nan, 0.0], [0.0, np.inf]]), r"actions must be finite.*envs \[1, 2\]"),
    ],
)
def test_bad_actions_raise_clear_errors(actions, match):
    env = _make_vec(3)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(actions)


def test_step_before_reset_raises():
    with pytest.raises(RuntimeError, match="reset"):
        _make_vec(2).step(np.zeros((2, 2), np.float32))


@pytest.mark.parametrize("action_mode", ["normalized", "velocity"])
def test_spaces_are_the_single_envs_batched(action_mode):
    env = _make_vec(5, action_mode=action_mode, preview_steps=4, preview_dt=0.2)
    single = WMRTrackEnv(action_mode=action_mode, preview_steps=4, preview_dt=0.2)
    assert isinstance(env.unwrapped, WMRTrackVectorEnv) and env.num_envs == 5
    assert env.single_observation_space == single.observation_space
    assert env.single_action_space == single.action_space
    assert env.observation_space == batch_space(single.observation_space, 5)
    assert env.action_space == batch_space(single.action_space, 5)
    assert isinstance(env.observation_space, gym.spaces.Box) and env.observation_space.shape == (5, 16)
    assert env.observation_space.dtype == env.action_space.dtype == np.float32
    assert env.action_space.shape == (5, 2)


def test_checker_style_sanity():
    """What gymnasium.utils.env_checker.check_env asks of a single env, asked of the batch."""
    kwargs = dict(scenario="random", disturbance="random", initial_pose_noise=0.2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = _make_vec(4, **kwargs)
    obs, info = env.reset(seed=123)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert isinstance(info, dict) and all(info[f"_{k}"].shape == (4,) for k in info if not k.startswith("_"))
    # Reset determinism by seed, and step determinism.
    env_b = _make_vec(4, **kwargs)
    assert data_equivalence(env_b.reset(seed=123), (obs, info))
    env.action_space.seed(0)
    actions = env.action_space.sample()
    assert env.action_space.contains(actions)
    a, b = env.step(actions), env_b.step(actions)
    assert data_equivalence(a, b, exact=True)
    obs2, reward, terminated, truncated, info2 = a
    assert env.observation_space.contains(obs2)
    assert reward.shape == (4,) and reward.dtype == np.float64
    assert terminated.dtype == truncated.dtype == np.bool_ and terminated.shape == (4,)
    # Returned data is never reused by a later step.
    c = env.step(actions)
    assert not data_shares_objects(a, c)
    assert not data_shares_objects(a[0], obs) and not np.shares_memory(a[4]["pose"], c[4]["pose"])


def test_reset_re_initialises_servo_and_disturbance_state():
    env = _make_vec(2, scenario="regulation", disturbance="random")
    _, info = env.reset(seed=0)
    for _ in range(200):
        env.step(np.full((2, 2), 0.3, np.float32))
    _, again = env.reset(seed=0)
    _assert_same(again, info, "second reset")


def test_user_disturbance_gets_per_env_parameter_arrays():
    class Push:
        def sample_parameters(self, np_random):
            return np.array([np_random.uniform(1.0, 2.0)])

        def force(self, t, theta, v_c, w_c, params, ops):
            return params[0], 0.0 * t, 0.0 * t

    kwargs = dict(scenario="regulation", disturbance=Push(), initial_pose=(0, 0, 0), duration=0.05)
    assert _compare(kwargs, steps=8) == 3


def test_custom_robot_is_used_by_every_lane():
    assert _compare(dict(robot=RobotParams(a=2.0, d=0.5), duration=0.05), steps=6) == 3


def test_rgb_array_render_gives_a_frame_per_env():
    env = _make_vec(2, render_mode="rgb_array", duration=0.05)
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.full((2, 2), 0.5, np.float32))
    frames = env.render()
    assert len(frames) == 2 and all(f.shape == (480, 480, 3) and f.dtype == np.uint8 for f in frames)
    env.close()


def test_registered_vector_entry_point():
    assert gym.spec("WMRTrack-v0").vector_entry_point == "wmr_gym.vector:WMRTrackVectorEnv"
    env = gym.make_vec(
        "wmr_gym:WMRTrack-v0", num_envs=2, vectorization_mode="vector_entry_point", scenario="regulation"
    )
    assert env.unwrapped.settings.scenario.name == "regulation" and wmr_gym.WMRTrackEnv is WMRTrackEnv


@pytest.mark.parametrize("inner_loop", ["adrc", "pi"])
@pytest.mark.parametrize("disturbance", ["paper", "none", "random"])
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_numba_kernel_and_numpy_path_agree(monkeypatch, inner_loop, disturbance, mode):
    """wmr_gym.kernel (numba) against plant.advance on numpy arrays (WMR_GYM_NUMBA=0), over autoresets."""
    _compare_backends(
        monkeypatch,
        dict(
            scenario="random",
            inner_loop=inner_loop,
            disturbance=disturbance,
            duration=0.2,
            initial_pose_noise=0.2,
            autoreset_mode=mode,
        ),
        steps=50,
    )


def test_numba_kernel_and_numpy_path_agree_past_the_paper_disturbance_step(monkeypatch):
    _compare_backends(monkeypatch, dict(scenario="circle", duration=10.05), steps=1010)


NOISY = dict(
    scenario="random",
    disturbance="random",
    duration=1.5,
    observation_noise=0.01,
    servo_noise=0.005,
    robot_randomization=0.1,
    action_delay=1,
    torque_limit=8.0,
)


def test_compiled_and_numpy_noise_agree_over_blocks_and_autoresets(monkeypatch):
    """The compiled noise (kernel.LaneNoise) and the per-lane numpy draws, past a noise block (128 steps) and the
    lanes' autoresets (150-step episodes): new episodes' generators are followed, and the compiled noisy
    observation (kernel.noisy_observation_head) is numpy's to rounding."""
    _compare_backends(monkeypatch, NOISY, steps=320)


def test_noisy_vector_env_pickles_and_continues_alike():
    import pickle

    env = _make_vec(3, **NOISY)
    env.reset(seed=3)
    rng = np.random.default_rng(3)
    actions = rng.uniform(-1.0, 1.0, (300, 3, 2)).astype(np.float32)
    for a in actions[:100]:
        env.step(a)
    copy = pickle.loads(pickle.dumps(env))
    for k, a in enumerate(actions[100:]):
        _assert_same(env.step(a), copy.step(a), f"step {100 + k}")


def _compare_backends(monkeypatch, kwargs, steps):
    pytest.importorskip("numba")
    fast = _make_vec(5, **kwargs)
    monkeypatch.setenv("WMR_GYM_NUMBA", "0")
    slow = _make_vec(5, **kwargs)
    assert (fast.physics_backend, slow.physics_backend) == ("numba", "numpy")
    noisy = fast.unwrapped.settings.noisy
    assert (fast.noise_backend, slow.noise_backend) == ("numba" if noisy else "numpy", "numpy")
    _assert_same(fast.reset(seed=5), slow.reset(seed=5), "reset")
    rng = np.random.default_rng(5)
    ends = 0
    for k in range(steps):
        actions = rng.uniform(-1.2, 1.2, (5, 2)).astype(np.float32)
        a, b = fast.step(actions), slow.step(actions)
        for name, x, y in zip(("obs", "reward", "terminated", "truncated", "info"), a, b):
            _assert_same(x, y, f"step {k} {name}")
        ends += int(np.sum(b[2] | b[3]))
    assert ends >= 5


def test_user_servo_state_or_disturbance_keeps_the_numpy_path():
    class Push:
        def sample_parameters(self, np_random):
            return np.zeros(0)

        def force(self, t, theta, v_c, w_c, params, ops):
            return 0.0 * t, 0.0 * t, 0.0 * t

    assert _make_vec(2, disturbance=Push()).physics_backend == "numpy"
    assert _make_vec(2, inner_loop="ideal").physics_backend == "numpy"


ROBUSTNESS_OPTIONS = {
    "plant_robot": dict(plant_robot=RobotParams(m=5.0, I0=2.2)),
    "robot_randomization": dict(robot_randomization={"m": 0.3, "I0": 0.3, "r": 0.1, "d": 0.1, "L": 0.1}),
    "observation_noise": dict(observation_noise=[0.02, 0.02, 0.01, 0.05, 0.05]),
    "servo_noise": dict(servo_noise=0.02),
    "action_delay": dict(action_delay=3),
    "torque_limit": dict(torque_limit=(4.0, 5.0)),
    "command_history": dict(command_history=4),  # an observation option, beside the conditions
    "observe_torque_limit": dict(observe_torque_limit=True, torque_limit=2.5),
}
EVERY_OPTION = {k: v for option in ROBUSTNESS_OPTIONS.values() for k, v in option.items() if k != "plant_robot"}


@pytest.mark.parametrize("option", list(ROBUSTNESS_OPTIONS) + ["all"])
@pytest.mark.parametrize("inner_loop", list(SERVOS))
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_same_trajectories_as_single_envs_with_robustness_options(option, inner_loop, mode):
    """Each robustness option, and all of them at once, over autoresets (0.2 s episodes, so noise blocks and
    randomized plants are drawn again per episode)."""
    options = EVERY_OPTION if option == "all" else ROBUSTNESS_OPTIONS[option]
    kwargs = dict(
        scenario="random", disturbance="random", inner_loop=inner_loop, duration=0.2, initial_pose_noise=0.2, **options
    )
    assert _compare(kwargs, steps=45, autoreset_mode=mode) == 2 * 3


@pytest.mark.parametrize("inner_loop", ["adrc", "pi"])
def test_numba_kernel_and_numpy_path_agree_with_every_option(monkeypatch, inner_loop):
    _compare_backends(
        monkeypatch,
        dict(
            scenario="random",
            inner_loop=inner_loop,
            disturbance="random",
            duration=1.5,
            initial_pose_noise=0.2,
            **EVERY_OPTION,
        ),
        steps=400,
    )
