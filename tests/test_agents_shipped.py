"""The shipped agents: every seed of every family reloads and reproduces the returns recorded when it was shipped,
and the families are the ones the README reports."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
from agents.benchmark import MODELS_DIR, shipped_models  # noqa: E402
from agents.ship import (  # noqa: E402
    CHECK_EPISODES,
    beat_untrained,
    choose_runs,
    family_readme,
    main as ship_main,  # noqa: E402
    record_checks,
    shipped_config,
)

RUNS = sorted(p.parent for p in MODELS_DIR.glob("*/*/recorded.json"))


def test_the_shipped_families_have_five_seeds_or_more() -> None:
    families = {p.name: sorted(d.name for d in p.iterdir() if (d / "config.json").is_file()) for p in shipped_models()}
    # The command agent, the residuals over (28) and over ADRC+MPC, and every other shipped family: 5 seeds each.
    assert {"ppo-residual-mpc", "ppo-residual-terminal", "ppo-command"} <= set(families), sorted(families)
    for name, seeds in families.items():
        assert len(seeds) >= 5, (name, seeds)


@pytest.mark.parametrize("run", RUNS, ids=[f"{p.parent.name}/{p.name}" for p in RUNS])
def test_a_shipped_agent_reproduces_its_recorded_returns(run: Path) -> None:
    recorded = json.loads((run / "recorded.json").read_text())
    assert set(recorded) == {label for label, _, _ in CHECK_EPISODES}
    got = record_checks(run)
    for label, value in recorded.items():
        assert got[label] == pytest.approx(value, rel=1e-6, abs=1e-9), label
    config = json.loads((run / "config.json").read_text())
    assert config["training"]["timesteps"] > 0 and config["training"]["wall_time_s"] > 0
    assert (run / "eval" / "evaluations.npz").is_file()
    if config["algo"] == "ars":  # the search logs no TensorBoard: its evaluations are the record's history
        assert [h["iteration"] for h in config["training"]["history"]][0] == 0
    else:
        assert (run / "tensorboard.json").is_file()


def test_a_loaded_agent_and_its_policy_pickle(tmp_path: Path) -> None:
    """A policy built from a loaded agent goes to a worker process and back; its statistics save again."""
    import pickle

    import gymnasium as gym

    from agents.saved import load_agent

    agent = load_agent(MODELS_DIR / "dagger-mpc-anchored" / "seed0")
    env = gym.make("WMRTrack-v0", scenario="random", disturbance="random", duration=1.0)
    policy = agent.build(env)
    again = pickle.loads(pickle.dumps(policy))
    obs, _ = env.reset(seed=3)
    for _ in range(5):
        np.testing.assert_array_equal(again.predict(obs)[0], policy.predict(obs)[0])
        obs, *_ = env.step(policy.predict(obs)[0])
    assert again.actor is not None and again.actor.backend == policy.actor.backend
    agent.vecnormalize.save(str(tmp_path / "vecnormalize.pkl"))
    with open(tmp_path / "vecnormalize.pkl", "rb") as f:
        np.testing.assert_array_equal(pickle.load(f).obs_rms.mean, agent.vecnormalize.obs_rms.mean)


def _fake_seed_run(root: Path, seed: int, curve: list[float], first_step: int = 0) -> Path:
    run = root / f"seed{seed}"
    (run / "eval").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"seed": seed, "training": {"timesteps": 100 * len(curve)}}))
    steps = np.arange(len(curve)) * 100 + first_step
    np.savez(
        run / "eval" / "evaluations.npz",
        timesteps=steps,
        results=np.array(curve)[:, None] + [[-0.1, 0.1]],
        ep_lengths=np.ones((len(curve), 2)),
    )
    return run


def test_skip_untrained_ships_the_first_seeds_that_beat_step_0(tmp_path: Path) -> None:
    # seed 1 only ever fell below its step-0 evaluation, seed 3 only equalled it; seed 10 sorts after seed 2.
    curves = {
        0: [-1.0, -0.9],
        1: [-1.0, -1.1, -1.2],
        2: [-1.0, -1.0, -0.5],
        3: [-1.0, -1.0],
        10: [-1.0, -0.8],
        11: [-1.0, -0.7],
    }
    for seed, curve in curves.items():
        _fake_seed_run(tmp_path, seed, curve)
    chosen, skipped = choose_runs(tmp_path, seeds=3, skip_untrained=True)
    assert [d.name for d in chosen] == ["seed0", "seed2", "seed10"]
    assert [d.name for d in skipped] == ["seed1", "seed3"]
    readme = family_readme(tmp_path, skipped)
    assert "| seed1 | 1 | -1.0000 | -1.1000 |" in readme and "| seed3 | 3 | -1.0000 | -1.0000 |" in readme
    chosen, skipped = choose_runs(tmp_path)
    assert [d.name for d in chosen] == ["seed0", "seed1", "seed2", "seed3", "seed10", "seed11"] and not skipped
    assert beat_untrained(tmp_path / "seed11") and not beat_untrained(tmp_path / "seed3")
    with pytest.raises(ValueError, match="fewer than seeds=5.*seed1.*train more seeds"):
        choose_runs(tmp_path, seeds=5, skip_untrained=True)
    with pytest.raises(ValueError, match="seeds must be a positive"):
        choose_runs(tmp_path, seeds=0)
    with pytest.raises(ValueError, match="no run directories"):
        choose_runs(tmp_path / "seed0" / "eval")
    (tmp_path / "seed11" / "config.json").write_text(json.dumps({"seed": 11}))  # wmr-train is still running
    with pytest.raises(ValueError, match=r"have not finished.*\['seed11'\]"):
        choose_runs(tmp_path, seeds=3, skip_untrained=True)


def test_skip_untrained_needs_a_step_0_evaluation(tmp_path: Path) -> None:
    _fake_seed_run(tmp_path, 0, [-1.0, -0.9], first_step=100)
    with pytest.raises(ValueError, match="does not start with an evaluation at step 0"):
        choose_runs(tmp_path, skip_untrained=True)
    (tmp_path / "seed0" / "eval" / "evaluations.npz").unlink()
    with pytest.raises(ValueError, match="has no eval/evaluations.npz"):
        beat_untrained(tmp_path / "seed0")


def test_ship_cli_rejects_seed_choice_for_one_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = _fake_seed_run(tmp_path, 0, [-1.0, -0.9])
    with pytest.raises(SystemExit):
        ship_main([str(run), "x", "--skip-untrained"])
    assert "--seeds and --skip-untrained choose among the seed runs" in capsys.readouterr().err


def test_a_shipped_config_names_no_local_path(tmp_path: Path) -> None:
    """The run, the command line's paths, the config file and the agent it started from, each repository-neutral;
    every other key as it was."""
    run = tmp_path / "runs" / "distill" / "ppo-from-dagger" / "seed0"
    config = {
        "algo": "ppo",
        "seed": 0,
        "training": {"timesteps": 10},
        "command_line": [
            "/home/me/wmrtrack/agents/train.py",
            "--config",
            "/home/me/wmrtrack/agents/configs/x.toml",
            "--init-from",
            "/home/me/wmrtrack/runs/distill/dagger-mpc/seed0",
            "--seed",
            "0",
            "--out",
            str(run),
            "--base=runs/b2/ppo-residual-mpc/seed1",
            "--timesteps",
            "-1",
        ],
        "config_file": "/home/me/wmrtrack/agents/configs/x.toml",
        "init_from": "/home/me/wmrtrack/runs/distill/dagger-mpc/seed0",
    }
    shipped = shipped_config(config, run, "best_model.zip")
    assert shipped["shipped_from"] == {"run": "ppo-from-dagger/seed0", "model": "best_model.zip"}
    assert shipped["command_line"] == [
        "agents/train.py",
        "--config",
        "agents/configs/x.toml",
        "--init-from",
        "dagger-mpc/seed0",
        "--seed",
        "0",
        "--out",
        "ppo-from-dagger/seed0",
        "--base=ppo-residual-mpc/seed1",
        "--timesteps",
        "-1",
    ]
    assert shipped["config_file"] == "agents/configs/x.toml" and shipped["init_from"] == "dagger-mpc/seed0"
    assert {
        k: v for k, v in shipped.items() if k not in ("command_line", "config_file", "init_from", "shipped_from")
    } == {"algo": "ppo", "seed": 0, "training": {"timesteps": 10}}
    assert config["init_from"].startswith("/home/") and "shipped_from" not in config  # the input is untouched
    # A single run under runs/, a relative path of the repository and a missing init_from.
    shipped = shipped_config(
        {"init_from": None, "command_line": ["--base", "agents/models/dagger-mpc/seed0"]},
        tmp_path / "runs" / "ppo-residual",
        "final_model.zip",
    )
    assert shipped["shipped_from"]["run"] == "ppo-residual" and shipped["init_from"] is None
    assert shipped["command_line"] == ["--base", "agents/models/dagger-mpc/seed0"]


def test_a_distilled_familys_card_names_how_its_rounds_were_chosen(tmp_path: Path) -> None:
    config = json.loads((MODELS_DIR / "dagger-mpc-anchored" / "seed0" / "config.json").read_text())
    (tmp_path / "seed0").mkdir()
    (tmp_path / "seed0" / "config.json").write_text(json.dumps(config))
    card = family_readme(tmp_path)
    assert "the round of the lowest mean cost ratio" in card and "| 0 | 192,000 |" in card
    assert card.count(" - |") == len(config["distill"]["rounds_record"])  # recorded before the IQM was kept
    config["distill"]["select"] = "iqm"
    for record in config["distill"]["rounds_record"]:
        record["eval_iqm_cost_ratio"] = 1.0123
    (tmp_path / "seed0" / "config.json").write_text(json.dumps(config))
    card = family_readme(tmp_path)
    assert "lowest IQM of the per-episode cost ratio" in card and "lowest mean" not in card
    assert card.count("| 1.0123 |") == len(config["distill"]["rounds_record"])
