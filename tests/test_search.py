"""RL from a taught policy by random search over its output layer (agents.search)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from agents.benchmark import HELD_OUT_SEEDS  # noqa: E402
from agents.distill import evaluation_seeds  # noqa: E402
from agents.export import NumpyActor  # noqa: E402
from agents.residual import make_base  # noqa: E402
from agents.saved import load_agent  # noqa: E402
from agents.search import (  # noqa: E402
    OutputLayerSearch,
    SearchConfig,
    SearchedPolicy,
    _make_env,
    load_search_config,
    pair_gradient,
    run_episodes,
    search,
    training_seeds,
)

ROOT = Path(__file__).resolve().parents[1]
STUDENT = ROOT / "agents" / "models" / "dagger-mpc-anchored-moving" / "seed4"
SHORT = {"scenario": "random", "disturbance": "random", "duration": 0.3}


@pytest.fixture(scope="module")
def student() -> OutputLayerSearch:
    return OutputLayerSearch(load_agent(STUDENT))


def test_unperturbed_policy_is_the_students(student: OutputLayerSearch) -> None:
    env = _make_env(SHORT, 5)
    base = make_base(student.agent.config["run"].base, env)
    reference = student.agent.build(env)
    obs, _ = env.reset(seed=[3, 4, 5, 6, 7])
    for _ in range(5):
        action = student.act(env, base, obs, None)
        np.testing.assert_allclose(action, reference.predict(obs)[0], atol=2e-6)
        obs = env.step(action)[0]


def test_each_robot_gets_its_own_output_layer(student: OutputLayerSearch) -> None:
    env = _make_env(SHORT, 3)
    base = make_base(student.agent.config["run"].base, env)
    rng = np.random.default_rng(0)
    student.fit_basis(rng.standard_normal((200, student.c0.shape[0])), 4)
    obs, _ = env.reset(seed=[1, 1, 2])
    m = np.stack([np.zeros((4, 2)), 0.01 * rng.standard_normal((4, 2)), np.zeros((4, 2))])
    action = student.act(env, base, obs, m)
    unperturbed = student.act(env, base, obs, None)
    np.testing.assert_array_equal(action[[0, 2]], unperturbed[[0, 2]])
    h = student.features(student.network_input(base, obs[1:2]))
    out = np.clip(h @ student.output_layer(m[1]), -1, 1)
    expected = np.clip(base.predict(obs[1:2])[0] + student.scale * out, -1, 1)  # the student's gate is 0
    np.testing.assert_allclose(action[1:2], expected, atol=2e-6)
    assert not np.allclose(action[1], unperturbed[1])


def test_basis_is_whitened(student: OutputLayerSearch) -> None:
    rng = np.random.default_rng(1)
    spread = np.full(student.width, 0.5)
    spread[-6:] = [4.0, 5.0, 6.0, 7.0, 8.0, 9.0]
    rows = rng.standard_normal((5000, student.width)) * spread
    p = student.fit_basis(rows, 6)
    z = rows @ p
    np.testing.assert_allclose(z.T @ z / len(z), np.eye(6), atol=1e-8)
    # the leading directions: the six columns of the largest spread, largest first
    assert set(np.abs(p).argmax(axis=0)) == set(range(student.width - 6, student.width))
    assert np.abs(p).argmax(axis=0)[0] == student.width - 1
    with pytest.raises(ValueError, match="components"):
        student.fit_basis(rows, student.width + 1)
    with pytest.raises(ValueError, match="fewer components"):
        student.fit_basis(np.outer(rng.standard_normal(50), np.ones(student.width)), 2)


def test_saved_policy_acts_as_searched_and_stays_anchored(student: OutputLayerSearch, tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    student.fit_basis(rng.standard_normal((300, student.c0.shape[0])), 5)
    m = 0.02 * rng.standard_normal((5, 2))
    student.save(m, tmp_path, "best_model")
    (tmp_path / "config.json").write_text((STUDENT / "config.json").read_text())
    saved = load_agent(tmp_path)
    assert NumpyActor.from_agent(saved).twin is not None  # still the difference of two equal branches
    env = _make_env(SHORT, 4)
    base = make_base(student.agent.config["run"].base, env)
    obs, _ = env.reset(seed=[8, 9, 10, 11])
    np.testing.assert_allclose(
        saved.build(env).predict(obs)[0], student.act(env, base, obs, np.broadcast_to(m, (4, 5, 2))), atol=2e-6
    )
    # the student's own model object is left as it was
    np.testing.assert_allclose(student.agent.build(env).predict(obs)[0], student.act(env, base, obs, None), atol=2e-6)


@pytest.mark.parametrize("condition", [{}, {"action_delay": 3, "observation_noise": [0.02, 0.02, 0.02, 0, 0]}])
def test_compensated_student_is_the_suites(student: OutputLayerSearch, condition: dict) -> None:
    """Through adrc-mpc-aware's compensations the unperturbed policy is what the robustness suite runs as
    ``<student>+aware``, step by step under the condition."""
    from agents.suite import build_policy

    env = _make_env({**SHORT, **condition}, 3)
    suite_env = _make_env({**SHORT, **condition}, 3)
    searched = SearchedPolicy(student, env, "aware").bind(None)
    suite = build_policy(f"{STUDENT}+aware", suite_env)
    obs, _ = env.reset(seed=[4, 5, 6])
    suite_obs, _ = suite_env.reset(seed=[4, 5, 6])
    starts = np.ones(3, dtype=bool)
    for _ in range(8):
        action = searched(obs, starts)
        np.testing.assert_allclose(action, suite.predict(suite_obs, episode_start=starts)[0], atol=2e-6)
        obs, suite_obs = env.step(action)[0], suite_env.step(action)[0]
        starts = np.zeros(3, dtype=bool)


def test_pair_gradient_points_uphill_on_a_known_cost() -> None:
    """On costs c_e(M) = s_e (1 + |M - T|^2), episodes of different scales s_e, the estimate is the gradient of the
    mean ratio, 2 (M - T) / (1 + |M - T|^2) at the pairs' mean, to a small relative error."""
    rng = np.random.default_rng(3)
    m, target = rng.standard_normal((4, 2)) * 0.1, rng.standard_normal((4, 2)) * 0.1
    deltas = rng.standard_normal((4000, 4, 2))
    noise = 1e-3
    scales = np.array([0.2, 1.0, 7.0])

    def cost(mm: np.ndarray) -> float:
        return 1.0 + float(((mm - target) ** 2).sum())

    costs = np.array([[[s * cost(m + noise * d), s * cost(m - noise * d)] for d in deltas] for s in scales])
    estimate = pair_gradient(costs, deltas, noise)
    exact = 2 * (m - target) / cost(m)
    cosine = (estimate * exact).sum() / np.linalg.norm(estimate) / np.linalg.norm(exact)
    assert cosine > 0.99
    np.testing.assert_allclose(np.linalg.norm(estimate), np.linalg.norm(exact), rtol=0.05)


def test_training_seeds_are_their_own() -> None:
    used = {s for run in range(8) for it in range(200) for s in training_seeds(run, it, 16)}
    assert len(used) == 8 * 200 * 16
    assert not used & (set(HELD_OUT_SEEDS) | set(evaluation_seeds(64)) | set(range(700, 740)))
    with pytest.raises(ValueError, match="seed must be"):
        training_seeds(-1, 0, 8)
    with pytest.raises(ValueError, match="100,000"):
        training_seeds(0, 12_500, 8)


def test_run_episodes_counts_each_robot_to_its_end() -> None:
    env = _make_env({**SHORT, "duration": 0.05}, 3)
    cost, length = run_episodes(env, [0, 1, 2], lambda obs, starts: np.zeros((3, 2), np.float32))
    assert (length == 5).all() and (cost > 0).all()


def test_config_errors_name_the_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[search]\nnoize = 0.1\n")
    with pytest.raises(ValueError, match="noize"):
        load_search_config(bad)
    with pytest.raises(ValueError, match="line_steps"):
        SearchConfig(line_steps=[])
    with pytest.raises(ValueError, match="select"):
        SearchConfig(select="median")
    with pytest.raises(ValueError, match="compensation"):
        SearchConfig(compensation="psychic")
    with pytest.raises(ValueError, match="reference"):
        SearchConfig(reference="adrc-mpc-oracle")
    with pytest.raises(ValueError, match="base="):
        SearchConfig(base="agents/models/no-such-family/seed0")
    nested = tmp_path / "nested.toml"
    nested.write_text("[search]\nenv = { action_delay = 2 }\n")
    with pytest.raises(ValueError, match="env"):
        load_search_config(nested)
    config = SearchConfig(line_steps=[2.0, 0.5], env={"action_delay": 3})
    assert config.line_steps == (0.5, 2.0)  # the radius doubles when the longest wins
    assert config.env == {"scenario": "random", "disturbance": "random", "action_delay": 3}
    # The command line's --base is checked as the config's base is, before any episode runs.
    from agents.search import main

    with pytest.raises(SystemExit, match="base='nowhere'"):
        main(
            [
                "--config",
                str(ROOT / "agents/configs/ars-anchored-moving.toml"),
                "--base",
                "nowhere",
                "--out",
                str(tmp_path),
            ]
        )


def test_every_search_config_loads() -> None:
    configs = sorted((ROOT / "agents" / "configs").glob("ars-*.toml"))
    assert configs
    for path in configs:
        config = load_search_config(path)
        assert (ROOT / config.base / "config.json").is_file()


def test_tiny_search_writes_a_loadable_run_that_ships(tmp_path: Path) -> None:
    from agents.ship import ship_family

    config = SearchConfig(
        base=str(STUDENT),
        directions=2,
        episodes=1,
        iterations=2,
        components=3,
        basis_episodes=2,
        eval_every=1,
        eval_episodes=2,
        env=SHORT,
    )
    run = tmp_path / "runs" / "seed0"
    record = search(config, 0, run, progress=False, config_file="agents/configs/ars-x.toml")
    assert [h["iteration"] for h in record["history"]] == [0, 1, 2]
    written = json.loads((run / "config.json").read_text())
    assert written["algo"] == "ars" and "distill" not in written and written["student"]["distill"]["anchored"]
    assert written["training"]["best_iteration"] == record["best_iteration"]
    assert written["training"]["total_timesteps"] == written["student"]["training"]["timesteps"] + record["timesteps"]
    with np.load(run / "eval" / "evaluations.npz") as data:
        assert data["results"].shape == (3, 2) and data["timesteps"][0] == 0
    for which in ("best", "final"):
        load_agent(run, which=which)
    family = ship_family(tmp_path / "runs", "ars-x", models_dir=tmp_path / "models")
    card = (family / "README.md").read_text()
    assert "agents/configs/ars-x.toml" in card and "leading whitened directions" in card
    assert load_agent(family / "seed0").config["algo"] == "ars"

    # A search from the searched policy: the student stays the student, the first search is kept beside it, and
    # the env steps add up over the chain.
    again = search(replace(config, base=str(family / "seed0")), 1, tmp_path / "again", progress=False)
    chained = json.loads((tmp_path / "again" / "config.json").read_text())
    assert chained["student"] == written["student"] and chained["init_from"] == str(family / "seed0")
    assert chained["searched_from"]["search"]["base"] == str(STUDENT) and chained["searched_from"]["seed"] == 0
    assert "history" not in chained["searched_from"]["training"]
    assert chained["training"]["total_timesteps"] == written["training"]["total_timesteps"] + again["timesteps"]
