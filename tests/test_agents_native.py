"""agents on the native vector env: wmr-train's fast path in both modes and with each base, the batched base
against the per-env one, the gated residual, typed configs, the end-of-run summary and the core-install message."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

import wmr_gym  # noqa: E402,F401
from agents.config import RunConfig, load_config, resolve_tables  # noqa: E402
from agents.residual import ResidualWrapper, VecResidualWrapper, combine_actions, make_base, residual_gate  # noqa: E402
from agents.train import main as train_main, train  # noqa: E402
from agents.vec_adapter import make_native_vec_env  # noqa: E402
from wmr_gym.observation import ObservationLayout  # noqa: E402

SHORT = dict(scenario="random", disturbance="random", duration=0.3, control_dt=0.05)


def tiny(mode: str, base: str = "terminal", n_envs: int = 2, vec_env: str = "native") -> dict:
    config = load_config("ppo", mode)
    config["hyperparams"].update(n_steps=16, batch_size=32, n_epochs=1)
    config["policy_kwargs"] = {"net_arch": [16, 16]}
    config["run"] = dataclasses.replace(
        config["run"],
        base=base,
        n_envs=n_envs,
        timesteps=64,
        eval_freq=32,
        eval_episodes=2,
        checkpoint_freq=10**6,
        critic_warmup_steps=0,
        vec_env=vec_env,
    )
    config["env"].update(duration=1.0)
    config.update(seed=0, device="cpu")
    return config


def tiny_config_file(path: Path, mode: str) -> Path:
    """:func:`tiny`'s sizes as a config file for the command line (the rest: the config tables' defaults)."""
    path.write_text(
        f'algo = "ppo"\nmode = "{mode}"\n[run]\neval_freq = 32\neval_episodes = 2\n'
        "checkpoint_freq = 1_000_000\ncritic_warmup_steps = 0\n[env]\nduration = 1.0\n"
        "[hyperparams]\nn_steps = 16\nbatch_size = 32\nn_epochs = 1\n"
        "[policy_kwargs]\nnet_arch = [16, 16]\n"
    )
    return path


@pytest.mark.parametrize("mode, base", [("command", "terminal"), ("residual", "terminal"), ("residual", "adrc-mpc")])
def test_wmr_train_on_the_native_vector_env(
    tmp_path: Path, mode: str, base: str, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "run"
    argv = [
        "--algo",
        "ppo",
        "--mode",
        mode,
        "--config",
        str(tiny_config_file(tmp_path / "tiny.toml", mode)),
        "--n-envs",
        "2",
        "--timesteps",
        "64",
        "--vec-env",
        "native",
        "--out",
        str(out),
        "--no-final-eval",
        "--no-progress",
    ]
    train_main(argv + (["--base", base] if mode == "residual" else []))
    saved = json.loads((out / "config.json").read_text())
    assert saved["run"]["vec_env"] == "native" and saved["training"]["timesteps"] >= 64
    assert saved["mode"] == mode and saved["run"]["n_envs"] == 2 and (mode == "command" or saved["run"]["base"] == base)
    levels = json.loads((out / "eval" / "baselines.json").read_text())["mean_return"]
    assert set(levels) == {"adrc-mpc", "feedforward"} and all(np.isfinite(v) for v in levels.values())
    assert np.load(out / "eval" / "evaluations.npz")["results"].shape[1] == 2
    printed = capsys.readouterr().out
    assert "env steps in" in printed and "steps/s" in printed and str(out / "model.zip") in printed


def test_the_dummy_vec_env_path_still_trains(tmp_path: Path) -> None:
    config = tiny("residual", n_envs=1, vec_env="dummy")
    config["hyperparams"]["batch_size"] = 16  # one env's rollout of 16 steps
    out = train(config, tmp_path / "run", final_eval=False, progress=False, summary=False)
    assert (out / "model.zip").is_file()


@pytest.mark.parametrize("base", ["terminal", "adrc-mpc"])
def test_batched_base_equals_the_per_env_base_action_for_action(base: str) -> None:
    n, scale, gate = 3, 0.5, 0.3
    native = VecResidualWrapper(make_native_vec_env(n, **SHORT), base=base, residual_scale=scale, residual_gate=gate)
    single = DummyVecEnv(
        [
            lambda: ResidualWrapper(
                gym.make("WMRTrack-v0", **SHORT), base=base, residual_scale=scale, residual_gate=gate
            )
            for _ in range(n)
        ]
    )
    # Each env's own base instance, fed the batch's observations, gives the batch's base actions bit for bit.
    own = [make_base(base, gym.make("WMRTrack-v0", **SHORT)) for _ in range(n)]

    def assert_own_bases_agree(obs: np.ndarray, starts: np.ndarray) -> None:
        for k in range(n):
            action, _ = own[k].predict(obs[k, :-2], episode_start=starts[k : k + 1], deterministic=True)
            assert np.array_equal(np.asarray(action, np.float32).reshape(2), obs[k, -2:]), (k, action, obs[k, -2:])

    native.seed(7)
    single.seed(7)
    o1, o2 = native.reset(), single.reset()
    np.testing.assert_allclose(o1, o2, atol=1e-5)
    assert_own_bases_agree(o1, np.ones(n, dtype=bool))
    rng = np.random.default_rng(1)
    ended = 0
    for _ in range(14):  # 6 steps an episode: two autoresets
        a = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
        native.step_async(a)
        single.step_async(a)
        o1, r1, d1, i1 = native.step_wait()
        o2, r2, d2, i2 = single.step_wait()
        # The base's action is the observation's last two entries: the batch's equals each env's own base (up to
        # the kernel's rounding against the single envs' plant, then exactly on the same observations).
        np.testing.assert_allclose(o1, o2, atol=1e-4)
        assert_own_bases_agree(o1, d1)
        np.testing.assert_allclose(r1, r2, rtol=1e-4, atol=1e-7)
        assert np.array_equal(d1, d2)
        for k in np.flatnonzero(d1):
            ended += 1
            # The final observation's env part is the same; its base action comes from a second (cold) instance.
            np.testing.assert_allclose(
                i1[k]["terminal_observation"][:-2], i2[k]["terminal_observation"][:-2], atol=1e-4
            )
            assert np.all(np.abs(i1[k]["terminal_observation"][-2:]) <= 1.0)
    assert ended == 2 * n


def test_the_gate_makes_the_residual_vanish_at_zero_error() -> None:
    layout = ObservationLayout(preview_steps=2, preview_dt=0.1)
    obs = np.zeros((3, layout.size))
    obs[1, :2] = (0.003, -0.004)  # 5 mm
    obs[2, :2] = (0.3, 0.4)  # 50 cm
    g = residual_gate(obs, layout, 0.1)
    np.testing.assert_allclose(g, [0.0, 0.0025, 1.0])
    base = np.full((3, 2), 0.2)
    action, _ = combine_actions(base, np.ones((3, 2)), 0.25, g)
    np.testing.assert_array_equal(action[0], base[0].astype(np.float32))
    np.testing.assert_allclose(action[1], 0.2 + 0.25 * 0.0025, rtol=1e-6)
    np.testing.assert_allclose(action[2], 0.45, rtol=1e-6)
    np.testing.assert_array_equal(residual_gate(obs, layout, 0.0), np.ones(3))  # gate off


def test_the_penalty_charges_the_residual_in_training_only() -> None:
    kwargs = dict(base="terminal", residual_scale=0.5)
    plain = VecResidualWrapper(make_native_vec_env(2, **SHORT), **kwargs)
    charged = VecResidualWrapper(make_native_vec_env(2, **SHORT), residual_penalty=2.0, **kwargs)
    for venv in (plain, charged):
        venv.seed(3)
        venv.reset()
    a = np.array([[1.0, -0.5], [0.0, 0.2]], np.float32)
    rewards = []
    for venv in (plain, charged):
        venv.step_async(a)
        rewards.append(venv.step_wait()[1])
    expected = 2.0 * 0.05 * np.sum((0.5 * a.astype(np.float64)) ** 2, axis=1)
    np.testing.assert_allclose(rewards[0] - rewards[1], expected, rtol=1e-5)


@pytest.mark.parametrize(
    "table, key",
    [
        ({"run": {"n_env": 4}}, "n_env"),
        ({"env": {"scenaro": "random"}}, "scenaro"),
        ({"hyperparams": {"learning_rat": 1e-3}}, "learning_rat"),
        ({"policy_kwargs": {"net_arc": [8]}}, "net_arc"),
        ({"runn": {}}, "runn"),
    ],
)
def test_an_unknown_key_anywhere_in_a_config_is_named(table: dict, key: str) -> None:
    with pytest.raises(ValueError, match=key) as info:
        resolve_tables("ppo", "command", table)
    assert "valid" in str(info.value)


@pytest.mark.parametrize(
    "field, value",
    [
        ("n_envs", True),
        ("n_envs", 2.0),
        ("timesteps", "100"),
        ("residual_scale", 3.0),
        ("residual_gate", -1.0),
        ("zero_init", 1),
        ("base", "pid"),
        ("vec_env", "subproc"),
    ],
)
def test_run_values_are_checked(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        RunConfig(**{field: value})


def test_an_unknown_key_in_a_config_file_fails_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    file = tmp_path / "bad.toml"
    file.write_text('algo = "ppo"\nmode = "command"\n[run]\nn_env = 4\n')
    with pytest.raises(SystemExit):
        train_main(["--algo", "ppo", "--mode", "command", "--config", str(file), "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert "n_env" in err and "n_envs" in err


def test_a_core_install_names_the_agents_extra(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    import importlib.util

    from agents import cli

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "torch" else real(name, *a))
    with pytest.raises(SystemExit) as info:
        cli.train(["--help"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "torch" in err and 'pip install "wmrtrack[agents]"' in err


def test_the_untrained_residual_agent_is_evaluated_first_and_equals_its_base(tmp_path: Path) -> None:
    config = tiny("residual", "terminal")
    out = train(config, tmp_path / "run", final_eval=False, progress=False, summary=False)
    curve = np.load(out / "eval" / "evaluations.npz")
    assert curve["timesteps"][0] == 0
    levels = json.loads((out / "eval" / "baselines.json").read_text())
    # The same episodes: the zero residual over (28) scores (28)'s return; the baselines' file has ADRC+MPC's.
    from stable_baselines3.common.evaluation import evaluate_policy

    from agents.envs import make_native_env
    from baselines.policies import make_baseline

    venv = make_native_env({**config, "mode": "command"}, 2, levels["seeds"][0], training=False)
    base_return, _ = evaluate_policy(make_baseline("terminal", venv.venv.vector_env), venv, n_eval_episodes=2)
    assert float(np.mean(curve["results"][0])) == pytest.approx(base_return, rel=1e-5)


def test_eval_conditions_evaluate_each_condition_on_the_same_seeds(tmp_path: Path) -> None:
    from stable_baselines3.common.evaluation import evaluate_policy

    from agents.envs import make_native_env
    from baselines.policies import make_baseline

    config = tiny("residual", "terminal")
    config["env"].update(observation_noise=0.02)
    config["run"] = dataclasses.replace(config["run"], eval_conditions=[{}, {"torque_limit": 2.0}])
    out = train(config, tmp_path / "run", final_eval=False, progress=False, summary=False)
    curve = np.load(out / "eval" / "evaluations.npz")
    assert curve["results"].shape[1] == 4  # 2 episodes under each of 2 conditions
    seeds = json.loads((out / "eval" / "baselines.json").read_text())["seeds"]
    # The untrained agent is its base: each half is (28)'s return under its condition, the training's noise off.
    for k, condition in enumerate([{}, {"torque_limit": 2.0}]):
        env = {**{key: v for key, v in config["env"].items() if key != "observation_noise"}, **condition}
        venv = make_native_env({**config, "mode": "command", "env": env}, 2, seeds[0], training=False)
        expected, _ = evaluate_policy(make_baseline("terminal", venv.venv.vector_env), venv, n_eval_episodes=2)
        assert float(np.mean(curve["results"][0][2 * k : 2 * k + 2])) == pytest.approx(expected, rel=1e-5)
    assert np.mean(curve["results"][0][:2]) != pytest.approx(np.mean(curve["results"][0][2:]), rel=1e-6)


@pytest.mark.parametrize(
    "conditions, match",
    [
        ({"torque_limit": 2.0}, "list of tables"),
        ([{"scenario": "circle"}], "scenario"),
        ([3], "list of tables"),
        ([{}, {"torque_limit": -1.0}], r"eval_conditions\[1\]: .*torque_limit"),
    ],
)
def test_eval_conditions_are_checked(conditions: object, match: str) -> None:
    with pytest.raises(ValueError, match=match) as info:
        RunConfig(eval_conditions=conditions)
    assert "eval_conditions" in str(info.value)


def test_concat_vec_env_splits_and_joins_its_parts() -> None:
    from agents.envs import ConcatVecEnv
    from agents.vec_adapter import make_native_vec_env as native

    a, b = native(2, **SHORT), native(3, **SHORT, torque_limit=2.0)
    both = ConcatVecEnv([a, b])
    assert both.num_envs == 5
    both.seed(7)
    obs = both.reset()
    assert obs.shape == (5, a.observation_space.shape[0])
    np.testing.assert_array_equal(obs[:2], obs[2:4])  # same seeds, same references: the start is the same
    obs, rewards, dones, infos = both.step(np.zeros((5, 2), dtype=np.float32))
    assert obs.shape[0] == rewards.shape[0] == dones.shape[0] == len(infos) == 5
    assert both.get_attr("render_mode", [1, 3]) == [None, None]
    assert both.get_attr("num_envs", -1) == [3]  # the second part's
    with pytest.raises(IndexError, match="indices"):
        both.get_attr("num_envs", 5)
    assert len(both.reset_infos) == 5
    with pytest.raises(ValueError, match="shape"):
        ConcatVecEnv([a, native(2, **{**SHORT, "preview_steps": 5})])
    both.close()


def test_the_side_by_side_video_has_a_frame_per_tick(tmp_path: Path) -> None:
    pytest.importorskip("imageio_ffmpeg")
    import imageio_ffmpeg

    from agents.video import write_video
    from baselines.policies import make_baseline
    from baselines.rollout import rollout

    env = gym.make("WMRTrack-v0", scenario="circle", disturbance="paper", duration=1.0)
    trajectories = [rollout(make_baseline(n, env), env, seed=0, policy_name=n) for n in ("terminal", "feedforward")]
    path = write_video(trajectories, ["terminal", "feedforward"], tmp_path / "v.mp4", speed=1.0, fps=10)
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    assert sum(1 for _ in reader) == 11 and meta["size"][0] > meta["size"][1]  # t = 0, 0.1, ..., 1.0; two panels
