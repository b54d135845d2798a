"""agents: smoke-size training of every algorithm in both modes, the residual wrapper's guarantees, the benchmark
and the shipped models."""

from __future__ import annotations

import copy
import csv
import dataclasses
import importlib.util
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import wmr_gym  # noqa: F401
from agents.algos import make_model, zero_init_actor
from agents.benchmark import TABLE_COLUMNS, main as benchmark_main, named_suite, run_benchmark, shipped_models
from agents.config import load_config
from agents.envs import make_vec_env, normalize
from agents.residual import ResidualWrapper, combine_actions, make_base
from agents.saved import load_agent
from agents.train import main as train_main, train
from baselines.rollout import rollout
from wmr_gym.model import RobotParams, diamond_to_velocity

SMOKE_HYPERPARAMS = {
    "ppo": {"n_steps": 64, "batch_size": 64, "n_epochs": 2},
    "sac": {"buffer_size": 1000, "learning_starts": 64, "batch_size": 32, "train_freq": 8, "gradient_steps": 2},
    "td3": {"buffer_size": 1000, "learning_starts": 64, "batch_size": 32, "train_freq": 8, "gradient_steps": 2},
    "tqc": {"buffer_size": 1000, "learning_starts": 64, "batch_size": 32, "train_freq": 8, "gradient_steps": 2},
}


def smoke_config(algo: str, mode: str, timesteps: int = 256) -> dict:
    """The shipped configuration at smoke size: a 2 s episode, the terminal base, tiny schedules."""
    config = load_config(algo, mode)
    config["hyperparams"].update(SMOKE_HYPERPARAMS[algo])
    config["policy_kwargs"] = {"net_arch": [16, 16]}
    config["run"] = dataclasses.replace(
        config["run"],
        base="terminal",
        n_envs=1,
        timesteps=timesteps,
        eval_freq=128,
        eval_episodes=1,
        checkpoint_freq=128,
    )
    config["env"].update(duration=2.0)
    config.update(seed=0, device="cpu")
    return config


def observations(config: dict, n: int = 20) -> np.ndarray:
    env = make_vec_env(config, 1, seed=123)
    obs = [env.reset()[0]]
    for _ in range(n - 1):
        obs.append(env.step(np.zeros((1, 2), np.float32))[0][0])
    return np.asarray(obs)


@pytest.mark.parametrize("mode", ["command", "residual"])
@pytest.mark.parametrize("algo", ["ppo", "sac", "td3", "tqc"])
def test_train_save_reload_predicts_the_same(tmp_path: Path, algo: str, mode: str) -> None:
    config = smoke_config(algo, mode)
    out = train(config, tmp_path / "run", final_eval=False, progress=False)
    for name in ("model.zip", "vecnormalize.pkl", "config.json", "best_model.zip", "best_vecnormalize.pkl"):
        assert (out / name).is_file(), name
    saved = json.loads((out / "config.json").read_text())
    assert saved["seed"] == 0 and saved["mode"] == mode and saved["training"]["timesteps"] >= 256
    agent = load_agent(out, which="final")
    obs = agent.vecnormalize.normalize_obs(observations(config))
    reloaded = load_agent(out, which="final")
    first, _ = agent.model.predict(obs, deterministic=True)
    second, _ = reloaded.model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(first, second)
    assert agent.model.observation_space.shape[0] == (70 if mode == "residual" else 68)


def test_resume_continues_from_the_latest_checkpoint(tmp_path: Path) -> None:
    config = smoke_config("ppo", "residual", timesteps=128)
    train(config, tmp_path / "run", final_eval=True, progress=False, final_suite=named_suite("tiny", 0.2, [20000]))
    assert (tmp_path / "run" / "final_eval" / "summary.md").is_file()
    assert any((tmp_path / "run" / "checkpoints").glob("rl_model_128_steps.zip"))
    train_main(["--resume", str(tmp_path / "run"), "--timesteps", "256", "--no-final-eval", "--no-progress"])
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["training"]["timesteps"] >= 256 and saved["training"]["resumed"]
    curve = np.load(tmp_path / "run" / "eval" / "evaluations.npz")
    assert list(curve["timesteps"]) == [0, 128, 256]  # the curve before the resume is kept (0: the untrained agent)


def test_resume_refuses_flags_the_run_fixes(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(SystemExit):
        train_main(["--resume", str(tmp_path), "--seed", "3", "--n-envs", "2"])
    assert "the run's config.json fixes --n-envs, --seed" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--algo", "dqn"], "--algo"),
        (["--mode", "x"], "--mode"),
        (["--base", "pid"], "--base"),
        (["--scenario", "moon"], "--scenario"),
        (["--residual-scale", "-1"], "residual_scale"),
    ],
)
def test_bad_cli_input_names_the_argument(argv: list[str], needle: str, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit):
        train_main(argv + ["--out", "/nonexistent/never-written"])
    assert needle in capsys.readouterr().err


@pytest.mark.parametrize("base", ["terminal", "adrc-mpc"])
@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_zero_residual_is_exactly_the_base_trajectory(algo: str, base: str) -> None:
    config = smoke_config(algo, "residual")
    config["run"] = dataclasses.replace(config["run"], base=base)
    config["env"].update(scenario="circle", disturbance="paper", control_dt=0.01)
    model = make_model(
        algo,
        normalize(make_vec_env(config, 1, 0), config, True),
        config["hyperparams"],
        config["policy_kwargs"],
        seed=0,
    )
    zero_init_actor(model)
    env_kwargs = dict(scenario="circle", disturbance="paper", duration=1.0)
    plain = gym.make("WMRTrack-v0", **env_kwargs)
    expected = rollout(make_base(base, plain), plain, seed=0)
    wrapped = ResidualWrapper(gym.make("WMRTrack-v0", **env_kwargs), base=base, residual_scale=0.5)
    got = rollout(model, wrapped, seed=0)
    np.testing.assert_array_equal(got.pose, expected.pose)
    np.testing.assert_array_equal(got.command, expected.command)
    np.testing.assert_array_equal(got.reward, expected.reward)


robot = RobotParams()
unit = st.floats(-1.0, 1.0, allow_nan=False)
wide = st.floats(-1e6, 1e6, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(base=st.tuples(unit, unit), residual=st.tuples(wide, wide), scale=st.floats(1e-6, 2.0))
def test_residual_command_never_leaves_the_diamond(base, residual, scale) -> None:
    action, clipped = combine_actions(np.array(base), np.array(residual), scale)
    assert action.dtype == np.float32 and np.all(np.abs(action) <= 1.0)
    v, w = diamond_to_velocity(float(action[0]), float(action[1]), robot)
    assert abs(v) / robot.a + abs(w) / robot.b <= 1.0 + 1e-12
    raw = np.array(base) + scale * np.clip(residual, -1, 1)
    assert bool(clipped) == bool(np.any(np.abs(raw) > 1.0))


def test_wrapper_info_and_observation() -> None:
    env = ResidualWrapper(
        gym.make("WMRTrack-v0", scenario="regulation", duration=0.5), base="terminal", residual_scale=1.0
    )
    obs, info = env.reset(seed=0)
    assert obs.shape == (70,) and env.observation_space.contains(obs)
    np.testing.assert_array_equal(obs[-2:], info["base_action"])
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = rng.uniform(-3, 3, 2).astype(np.float32)
        base_action = obs[-2:].copy()
        obs, _, term, trunc, info = env.step(a)
        np.testing.assert_array_equal(info["base_action"], base_action)
        np.testing.assert_allclose(info["residual"], np.clip(a, -1, 1), rtol=1e-6)
        assert info["constraint_value"] <= 1.0 + 1e-12
        assert info["residual_clipped"] == bool(np.any(np.abs(base_action + np.clip(a, -1, 1)) > 1))
        if term or trunc:
            break


def test_benchmark_runs_on_a_tiny_suite(tmp_path: Path) -> None:
    models = shipped_models()
    assert models, "no shipped agent under agents/models"
    video = importlib.util.find_spec("imageio_ffmpeg") is not None
    benchmark_main(
        [
            "--policy",
            "terminal",
            "--policy",
            str(models[0]),
            "--suite",
            "tiny",
            "--duration",
            "0.4",
            "--seeds",
            "20000",
            "--out",
            str(tmp_path),
        ]
        + (["--video"] if video else [])
    )
    if video:
        import imageio_ffmpeg

        videos = sorted((tmp_path / "videos").glob("*.mp4"))
        assert [v.name for v in videos] == ["circle.mp4"]  # the paper scenarios only, not the random references
        reader = imageio_ffmpeg.read_frames(str(videos[0]))
        width, height = next(reader)["size"]
        # ADRC+MPC, the terminal controller and the agent side by side; 0.4 s at 4x real time and 25 fps.
        assert width > 2 * height and sum(1 for _ in reader) >= 2
    with open(tmp_path / "summary.csv") as f:
        summary = list(csv.DictReader(f))
    names = {r["policy"] for r in summary}
    # adrc-mpc and the feed-forward always run: the normalized score's 1 and 0.
    assert {"terminal", "adrc-mpc", "feedforward"} <= names and len(names) >= 4
    assert (tmp_path / "statistics.md").is_file() and (tmp_path / "scores.md").is_file()
    for key, header, _ in TABLE_COLUMNS:
        assert key in summary[0] or (f"{key}_mean" in summary[0] and f"{key}_std" in summary[0]), key
        assert header in (tmp_path / "summary.md").read_text()
    assert (tmp_path / "figures" / "circle.png").is_file()


def test_shipped_models_evaluate_on_the_paper_scenarios(tmp_path: Path) -> None:
    models = shipped_models()
    configs = [m / "config.json" if (m / "config.json").is_file() else next(m.glob("*/config.json")) for m in models]
    assert {json.loads(c.read_text())["mode"] for c in configs} >= {"command", "residual"}
    # One seed of each family keeps this fast; tests/test_agents_shipped.py reloads every seed.
    first = [c.parent for c in configs]
    rows = run_benchmark(
        [str(m) for m in first], named_suite("paper", duration=0.5), tmp_path, figures=False, backend="serial"
    )
    runs = {r["policy"] for r in rows} - {"adrc-mpc", "feedforward"}
    assert len(rows) == 4 * (len(runs) + 2) and len(runs) == len(models)
    for row in rows:
        assert np.isfinite(row["return"]) and row["max_constraint_value"] <= 1.0 + 1e-12
        assert row["steps"] == 50


def test_shipped_configs_are_all_loadable() -> None:
    for algo in ("ppo", "sac", "td3", "tqc"):
        for mode in ("command", "residual"):
            config = load_config(algo, mode)
            assert config["env"]["scenario"] == "random" and config["env"]["disturbance"] == "random"
            copy.deepcopy(config)


def test_every_config_file_in_the_repository_loads() -> None:
    import tomllib

    files = sorted((Path(__file__).resolve().parents[1] / "agents" / "configs").glob("*.toml"))
    assert len(files) > 20
    for file in files:
        table = tomllib.loads(file.read_text())
        if "search" in table:  # agents.search's own configs
            from agents.search import load_search_config

            load_search_config(file)
            continue
        load_config(table["algo"], table["mode"], file)  # raises, naming the file, on an unknown key or bad value


def test_critic_warmup_keeps_the_actor_at_the_base() -> None:
    from agents.train import CriticWarmupCallback

    config = smoke_config("ppo", "residual")
    model = make_model(
        "ppo",
        normalize(make_vec_env(config, 1, 0), config, True),
        config["hyperparams"],
        config["policy_kwargs"],
        seed=0,
    )
    zero_init_actor(model)
    critic_before = model.policy.value_net.weight.detach().clone()
    callback = CriticWarmupCallback(10**6)
    model.learn(192, callback=callback)
    assert not np.array_equal(model.policy.value_net.weight.detach().numpy(), critic_before.numpy())
    callback.on_rollout_start()  # what the next rollout would start with
    assert float(model.policy.action_net.weight.detach().abs().max()) == 0.0
    assert float(model.policy.action_net.bias.detach().abs().max()) == 0.0
