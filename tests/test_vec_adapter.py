"""SB3 on the native vector env: the adapter behaves like SB3's DummyVecEnv of single envs."""

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
import gymnasium as gym  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecCheckNan, VecMonitor, VecNormalize  # noqa: E402

import wmr_gym  # noqa: E402,F401
from agents.vec_adapter import GymnasiumVecEnvAdapter, make_native_vec_env  # noqa: E402

KWARGS = dict(scenario="random", disturbance="random", duration=0.3)


def _dummy(n):
    return DummyVecEnv([lambda: gym.make("WMRTrack-v0", **KWARGS) for _ in range(n)])


def test_adapter_matches_dummy_vec_env_across_autoresets():
    native, dummy = make_native_vec_env(3, **KWARGS), _dummy(3)
    native.seed(11)
    dummy.seed(11)
    assert np.allclose(native.reset(), dummy.reset(), atol=1e-5)
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(70):  # 30 steps an episode: two autoresets per env
        actions = rng.uniform(-1, 1, (3, 2)).astype(np.float32)
        native.step_async(actions)
        dummy.step_async(actions)
        o1, r1, d1, i1 = native.step_wait()
        o2, r2, d2, i2 = dummy.step_wait()
        assert np.allclose(o1, o2, atol=1e-4) and np.allclose(r1, r2, rtol=1e-4, atol=1e-7)
        assert np.array_equal(d1, d2)
        for k in np.flatnonzero(d1):
            ended += 1
            assert np.allclose(i1[k]["terminal_observation"], i2[k]["terminal_observation"], atol=1e-4)
            assert i1[k]["TimeLimit.truncated"] == i2[k]["TimeLimit.truncated"]
    assert ended == 6


def test_adapter_refuses_a_next_step_vector_env():
    vec = gym.make_vec("WMRTrack-v0", num_envs=2, vectorization_mode="vector_entry_point")
    with pytest.raises(ValueError, match="SAME_STEP"):
        GymnasiumVecEnvAdapter(vec)


def test_sb3_wrappers_and_a_smoke_training_run(tmp_path):
    venv = VecNormalize(VecMonitor(VecCheckNan(make_native_vec_env(4, **KWARGS), raise_exception=True)))
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(256)
    assert model.num_timesteps >= 256
    model.save(tmp_path / "m.zip")
    obs = venv.reset()
    assert model.predict(obs, deterministic=True)[0].shape == (4, 2)


def test_info_keys_pass_through_on_request():
    venv = make_native_vec_env(2, info_keys=("tracking_error", "command"), **KWARGS)
    venv.reset()
    venv.step_async(np.zeros((2, 2), np.float32))
    _, _, _, infos = venv.step_wait()
    assert infos[0]["tracking_error"].shape == (3,) and infos[1]["command"].shape == (2,)


def test_seed_none_draws_seeds_as_dummy_vec_env_does():
    native, dummy = make_native_vec_env(3, **KWARGS), _dummy(3)
    np.random.seed(5)
    s1 = native.seed(None)
    np.random.seed(5)
    s2 = dummy.seed(None)
    assert s1 == s2 and all(isinstance(s, int) for s in s1) and s1[1] == s1[0] + 1
    assert np.allclose(native.reset(), dummy.reset(), atol=1e-5)
    # After a reset the seeds are spent: the next reset continues the streams (as DummyVecEnv's does).
    assert native._seeds == dummy._seeds == [None] * 3


def test_set_options_and_reset_infos_follow_the_contract():
    native, dummy = make_native_vec_env(2, **KWARGS), _dummy(2)
    for venv in (native, dummy):
        venv.set_options({"anything": 1})
        assert venv._options == [{"anything": 1}, {"anything": 1}]
        venv.set_options(None)
        assert venv._options == [{}, {}]
        venv.seed(3)
        venv.reset()
        assert len(venv.reset_infos) == 2 and "t" in venv.reset_infos[0]
    np.testing.assert_allclose(native.reset_infos[1]["pose"], dummy.reset_infos[1]["pose"], atol=1e-6)
    # The options reach the vector env's reset (which knows only reset_mask; the single env ignores options).
    native.set_options({"anything": 1})
    with pytest.raises(ValueError, match="anything"):
        native.reset()
    native.set_options([{"a": 1}, {"a": 2}])
    with pytest.raises(ValueError, match="one options dict"):
        native.reset()
    native.set_options(None)
    native.reset()
    assert native._options == [{}, {}]
    # An autoreset inside step refreshes that env's reset info, as DummyVecEnv's step does.
    native.seed(4)
    dummy.seed(4)
    native.reset()
    dummy.reset()
    for _ in range(30):
        native.step_async(np.zeros((2, 2), np.float32))
        dummy.step_async(np.zeros((2, 2), np.float32))
        _, _, d1, _ = native.step_wait()
        _, _, d2, _ = dummy.step_wait()
    assert d1.all() and d2.all()
    np.testing.assert_allclose(native.reset_infos[0]["pose"], dummy.reset_infos[0]["pose"], atol=1e-5)
    assert native.reset_infos[0]["t"] == dummy.reset_infos[0]["t"] == 0.0
