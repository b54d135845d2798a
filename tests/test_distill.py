"""Policies taught by ADRC+MPC (agents.distill), the numpy forward pass of saved agents (agents.export) and PPO
fine-tuning from a taught policy (agents.algos.TeacherRegularizedPPO)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from agents.config import load_config  # noqa: E402
from agents.distill import (  # noqa: E402
    DistillConfig,
    PartTeachers,
    Student,
    StudentSpace,
    _native_parts,
    _vector_env,
    check_mix,
    collect,
    collection_env,
    evaluate_student,
    evaluation_seeds,
    load_rollouts,
    loss_weights,
    split_robots,
)
from agents.saved import load_agent, read_run_config  # noqa: E402
from baselines.policies import make_baseline  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TINY = {
    "rounds": 1,
    "first_round_envs": 7,  # every part of the shipped mix (0.6, 0.15, 0.25) gets a robot: 4, 1, 2
    "round_envs": 7,
    "round_steps": 60,
    "first_epochs": 3,
    "round_epochs": 2,
    "batch_size": 64,
    "eval_episodes": 2,
}


def tiny_config(tmp_path: Path, algo: str = "dagger", **distill: object) -> Path:
    """The shipped config of ``algo`` at a tiny size (1 s episodes), as a file."""
    text = (ROOT / "agents" / "configs" / f"{algo}-residual.toml").read_text()
    lines = []
    section = None
    values = {**TINY, **distill}
    if algo == "bc":
        values.pop("rounds")
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("["):
            section = stripped
        key = stripped.split("=")[0].strip()
        if section == "[distill]" and key in values:
            line = f"{key} = {json.dumps(values[key])}"
        lines.append(line)
        if stripped == "[env]":
            lines.append("duration = 1.0")
    path = tmp_path / f"{algo}-tiny.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def train_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "agents.train", *args], capture_output=True, text=True, cwd=ROOT, timeout=600
    )


@pytest.fixture(scope="module")
def dagger_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("dagger")
    out = tmp / "run"
    result = train_cli(
        "--algo",
        "dagger",
        "--config",
        str(tiny_config(tmp)),
        "--out",
        str(out),
        "--no-final-eval",
        "--no-progress",
        "--seed",
        "3",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return out


def test_dagger_through_the_command_line_writes_the_agent_layout(dagger_run: Path) -> None:
    for name in (
        "model.zip",
        "vecnormalize.pkl",
        "best_model.zip",
        "best_vecnormalize.pkl",
        "config.json",
        "eval/evaluations.npz",
        "eval/baselines.json",
        "data/round0.npz",
        "data/round1.npz",
    ):
        assert (dagger_run / name).is_file(), name
    config = json.loads((dagger_run / "config.json").read_text())
    rounds = config["distill"]["rounds_record"]
    # Aggregation: each round adds its robots' states to all the earlier ones.
    assert [r["states"] for r in rounds] == [7 * 60, 7 * 60]
    assert [r["labelled_states"] for r in rounds] == [420, 840]
    assert config["training"]["labelled_states"] == 840
    curve = np.load(dagger_run / "eval" / "evaluations.npz")
    assert curve["timesteps"].tolist() == [420, 840] and curve["results"].shape == (2, 2)
    # DAgger's round is driven by the student: its executed actions are not the labels.
    round1 = load_rollouts(dagger_run / "data" / "round1.npz")
    assert len(round1.label) == 420 and not np.allclose(round1.action, round1.label)
    assert round1.checked >= round1.relabelled >= 0


def test_the_distilled_agent_reloads_and_reproduces_its_recorded_evaluation(dagger_run: Path) -> None:
    config = read_run_config(dagger_run / "config.json")
    best = config["distill"]["best_round"]
    agent = load_agent(dagger_run)  # the best model
    assert agent.config["algo"] == "dagger" and agent.mode == "residual"
    space = StudentSpace(True, 2.0, agent.model.observation_space.shape[0] - 2)
    returns = evaluate_student(
        config,
        Student(agent.model.policy, agent.vecnormalize, space),
        evaluation_seeds(config["distill"]["eval_episodes"]),
    )
    recorded = np.load(dagger_run / "eval" / "evaluations.npz")["results"][best]
    np.testing.assert_allclose(returns, recorded, rtol=1e-5)


def test_the_expert_labels_are_the_baselines_predict_on_the_same_observations(tmp_path: Path) -> None:
    config = load_config("dagger", "residual", tiny_config(tmp_path))
    venv = collection_env(config, 3, 123, 0.34, [1.0, 1.0, 0.5])
    expert = PartTeachers("adrc-mpc", venv, {})
    space = StudentSpace(True, 2.0, _vector_env(venv).observation_layout.size)
    data = collect(venv, expert, 40, space, np.random.default_rng(0), noise=0.1)
    # A fresh ADRC+MPC fed the recorded observations, robot by robot, with its warm start along them.
    fresh = make_baseline("adrc-mpc", _vector_env(venv))
    obs, labels = data.obs.reshape(40, 3, -1), data.label.reshape(40, 3, 2)
    for i in range(3):
        fresh.reset()
        for t in range(40):
            action, _ = fresh.predict(obs[t, i], episode_start=t == 0)
            np.testing.assert_array_equal(action, labels[t, i])
    # DART: the executed action is the label plus noise (clipped to the square).
    assert not np.allclose(data.action, data.label)
    np.testing.assert_allclose(np.clip(data.action, -1, 1), data.action)


def test_the_wide_start_share_starts_farther_off(tmp_path: Path) -> None:
    config = load_config("dagger", "residual", tiny_config(tmp_path))
    venv = collection_env(config, 40, 7, 0.5, [3.0, 3.0, 1.5])
    obs = venv.reset()
    err = np.hypot(obs[:, 0], obs[:, 1])
    assert err[:20].max() <= 2.0 * np.sqrt(2) + 1e-6  # the random scenario's own starts
    assert err[20:].max() > 2.0 * np.sqrt(2)


def test_the_mix_splits_the_robots_between_envs_each_with_its_teacher(tmp_path: Path) -> None:
    config = load_config("dagger", "residual", tiny_config(tmp_path))
    config["env"] = {**config["env"], "command_history": 2}  # the delay teacher reads the commands in flight there
    mix = check_mix([{"share": 0.5}, {"share": 0.25, "scenario": "random_stop"}, {"share": 0.25, "action_delay": 2}])
    assert split_robots(10, [0.5, 0.25, 0.25]) == [5, 3, 2] and split_robots(3, [1 / 3] * 3) == [1, 1, 1]
    venv = collection_env(config, 10, 7, 0.0, [0.0, 0.0, 0.0], mix)
    parts = _native_parts(venv)
    assert [p.num_envs for p in parts] == [5, 3, 2]
    assert [p.settings.scenario.name for p in parts] == ["random", "random_stop", "random"]
    assert [p.settings.action_delay for p in parts] == [0, 0, 2]
    layout = _vector_env(venv).observation_layout
    obs = venv.reset()[:, : layout.size]  # without the residual's base action
    v_r = obs[:, layout.reference_velocity]
    assert np.all(v_r[5:8] == 0) and np.all(v_r[:5, 0] > 0)  # the stationary references are part 2's
    # Each part has its own teacher, built on its env: the delay-compensating MPC sees part 3's delay.
    teachers = PartTeachers("adrc-mpc-delay", venv, {})
    assert [t.delay for t in teachers.teachers] == [0, 0, 2]
    labels, _ = teachers.predict(obs, episode_start=np.ones(10, dtype=bool))
    for i, (a, b) in enumerate(zip(teachers.bounds[:-1], teachers.bounds[1:])):
        fresh = make_baseline("adrc-mpc-delay", parts[i])
        np.testing.assert_array_equal(labels[a:b], fresh.predict(obs[a:b], episode_start=np.ones(b - a, bool))[0])
    np.testing.assert_array_equal(
        teachers.predict_robot(9, obs[9]),
        make_baseline("adrc-mpc-delay", parts[2]).predict(obs[9], episode_start=True)[0],
    )
    venv.close()


@pytest.mark.parametrize(
    "mix, match",
    [
        ({"share": 1.0}, "list of tables"),
        ([{"scenario": "random"}], "no share"),
        ([{"share": 0.5}, {"share": 0.6}], "sum to 1.1"),
        ([{"share": 1.0, "speed": 2}], r"unknown key\(s\) \['speed'\]"),
        ([{"share": 0.0}], "share"),
        ([{"share": 1.0, "command_history": 2}], r"mix\[0\] sets \['command_history'\]"),
    ],
)
def test_a_bad_mix_is_refused_naming_the_entry(mix, match) -> None:
    with pytest.raises(ValueError, match=match):
        check_mix(mix)


def test_bc_through_the_command_line_and_its_config_errors(tmp_path: Path) -> None:
    out = tmp_path / "bc"
    result = train_cli(
        "--algo",
        "bc",
        "--config",
        str(tiny_config(tmp_path, "bc")),
        "--out",
        str(out),
        "--no-final-eval",
        "--no-progress",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    config = json.loads((out / "config.json").read_text())
    assert [r["round"] for r in config["distill"]["rounds_record"]] == [0]
    bad = tiny_config(tmp_path, "dagger", loss_weight="cost")
    result = train_cli("--algo", "dagger", "--config", str(bad), "--out", str(tmp_path / "x"))
    assert result.returncode == 2 and "[distill] loss_weight" in result.stderr and "'uniform'" in result.stderr


def test_distill_config_refuses_bad_values() -> None:
    with pytest.raises(ValueError, match="unknown key"):
        DistillConfig.from_table({"round": 3}, "dagger")
    with pytest.raises(ValueError, match="bc is round 0 alone"):
        DistillConfig.from_table({"rounds": 2}, "bc")
    with pytest.raises(ValueError, match="max_labels"):
        DistillConfig.from_table({"round_steps": 100_000, "rounds": 9, "round_envs": 100}, "dagger")
    with pytest.raises(ValueError, match="rounds"):
        DistillConfig.from_table({"rounds": 10}, "dagger")
    with pytest.raises(ValueError, match="expert"):
        DistillConfig.from_table({"expert": "mpc"}, "dagger")
    with pytest.raises(ValueError, match="wide_start"):
        DistillConfig.from_table({"wide_start": 1.0}, "dagger")


def test_the_error_weight_is_heavier_near_the_reference() -> None:
    obs = np.zeros((3, 10), np.float32)
    obs[:, 0] = [0.0, 0.5, 3.0]
    w = loss_weights(obs, "error", 0.2)
    assert w.mean() == pytest.approx(1.0) and w[0] > w[1] > w[2]
    assert np.all(loss_weights(obs, "uniform", 0.2) == 1)


def test_fine_tuning_starts_exactly_at_the_distilled_policy(dagger_run: Path, tmp_path: Path) -> None:
    from agents.algos import TeacherRegularizedPPO
    from agents.train import build_model, parser, resolve_config

    args = parser().parse_args(
        [
            "--algo",
            "ppo",
            "--mode",
            "residual",
            "--config",
            str(ROOT / "agents" / "configs" / "ppo-from-dagger.toml"),
            "--init-from",
            str(dagger_run),
            "--n-envs",
            "2",
        ]
    )
    config = resolve_config(args)
    model, env = build_model(config, tmp_path / "ft", resume=False)
    assert isinstance(model, TeacherRegularizedPPO) and model.current_teacher_coef() == 1.0
    student = load_agent(dagger_run)
    obs = np.random.default_rng(0).normal(size=(50, student.model.observation_space.shape[0])).astype(np.float32)
    np.testing.assert_array_equal(env.normalize_obs(obs), student.vecnormalize.normalize_obs(obs))
    x = student.vecnormalize.normalize_obs(obs).astype(np.float32)
    np.testing.assert_array_equal(
        model.predict(x, deterministic=True)[0], student.model.predict(x, deterministic=True)[0]
    )
    model.num_timesteps = config["run"].teacher_decay_steps // 2
    assert model.current_teacher_coef() == pytest.approx(0.5)
    # The run's exploration noise, and the student's observation statistics, frozen (its teacher shares them).
    assert float(model.policy.log_std[0]) == pytest.approx(config["policy_kwargs"]["log_std_init"])
    mean = env.obs_rms.mean.copy()
    env.obs_rms.update(obs.astype(np.float64) * 5 + 3)
    np.testing.assert_array_equal(env.obs_rms.mean, mean)
    env.close()


def test_a_teacher_needs_init_from(tmp_path: Path) -> None:
    result = train_cli(
        "--algo",
        "ppo",
        "--mode",
        "residual",
        "--config",
        str(ROOT / "agents" / "configs" / "ppo-from-dagger.toml"),
        "--out",
        str(tmp_path / "ft"),
        "--timesteps",
        "10",
    )
    assert result.returncode == 2 and "teacher_coef" in result.stderr and "--init-from" in result.stderr


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3", "tqc"])
def test_the_numpy_actor_equals_sb3s_predict(algo: str, tmp_path: Path) -> None:
    from agents.algos import make_model
    from agents.envs import make_native_env, normalize
    from agents.export import NumpyActor, load_actor
    from agents.saved import SavedAgent

    config = load_config(algo, "command")
    config["env"]["duration"] = 1.0
    venv = normalize(make_native_env(config, 1, 0, training=False, monitor=False), config, training=False)
    rng = np.random.default_rng(1)
    venv.obs_rms.mean = rng.normal(size=venv.obs_rms.mean.shape)
    venv.obs_rms.var = rng.uniform(0.1, 4.0, size=venv.obs_rms.var.shape)
    params = {} if algo == "ppo" else {"buffer_size": 1000}
    model = make_model(algo, venv, params, {"net_arch": [32, 16]}, 0)
    agent = SavedAgent("x", model, config, venv, tmp_path / "m.zip")
    actor = NumpyActor.from_agent(agent)
    obs = (rng.normal(size=(200, venv.observation_space.shape[0])) * 3).astype(np.float32)
    expected, _ = model.predict(venv.normalize_obs(obs).astype(np.float32), deterministic=True)
    np.testing.assert_allclose(actor(obs), expected, atol=2e-6)
    np.testing.assert_allclose(actor(obs[0]), expected[0], atol=2e-6)
    np.testing.assert_array_equal(load_actor(actor.save(tmp_path / "actor.npz"))(obs), actor(obs))
    with pytest.raises(ValueError, match="entries on the last axis"):
        actor(obs[:, :5])
    venv.close()


def test_agent_policy_runs_the_numpy_actor_and_matches_sb3(dagger_run: Path) -> None:
    import gymnasium as gym

    agent = load_agent(dagger_run)
    env = gym.make("WMRTrack-v0", scenario="random", disturbance="random", duration=1.0)
    fast, slow = agent.build(env), agent.build(env, backend="sb3")
    assert fast.actor is not None and slow.actor is None
    obs, _ = env.reset(seed=5)
    for _ in range(20):
        a, _ = fast.predict(obs)
        b, _ = slow.predict(obs)
        np.testing.assert_allclose(a, b, atol=5e-6)
        obs, *_ = env.step(a)
    with pytest.raises(ValueError, match="backend"):
        agent.build(env, backend="onnx")
    env.close()


def test_the_minari_export_reads_back(dagger_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from conftest import require_or_skip

    minari = require_or_skip("minari", "the Minari export needs the optional 'dataset' extra")
    from agents.dataset import episodes, export_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    dataset = export_minari(dagger_run, "wmrtrack/test-dagger-v0", rounds=[0])
    loaded = minari.load_dataset("wmrtrack/test-dagger-v0")
    round0 = load_rollouts(dagger_run / "data" / "round0.npz")
    expected = list(episodes(round0))
    assert loaded.total_episodes == dataset.total_episodes == len(expected)
    for got, want in zip(loaded.iterate_episodes(), expected):
        np.testing.assert_array_equal(got.observations, want["observations"])
        np.testing.assert_array_equal(got.actions, want["actions"])
        np.testing.assert_array_equal(got.infos["expert_action"][:-1], want["expert_action"][:-1])
        assert len(got.observations) == len(got.actions) + 1
        assert got.terminations[-1] or got.truncations[-1]
    # Every transition of the round is in the dataset, but for the last step of each robot's episode the round cut
    # short.
    assert loaded.total_steps >= len(round0.label) - len(set(round0.robot.tolist()))
    baselines = json.loads((dagger_run / "eval" / "baselines.json").read_text())["mean_return"]
    assert float(minari.get_normalized_score(loaded, np.array([baselines["adrc-mpc"]]))[0]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="rounds \\[7\\]"):
        export_minari(dagger_run, "wmrtrack/test-x-v0", rounds=[7])


def test_a_residual_over_the_distilled_student(dagger_run: Path) -> None:
    from agents.residual import VecResidualWrapper, make_base
    from agents.vec_adapter import make_native_vec_env

    venv = VecResidualWrapper(
        make_native_vec_env(3, scenario="random", disturbance="random", duration=0.5),
        base=str(dagger_run),
        residual_scale=0.25,
    )
    obs = venv.reset()
    single = load_agent(dagger_run)
    import gymnasium as gym

    env = gym.make("WMRTrack-v0", scenario="random", disturbance="random", duration=0.5)
    own = single.build(env)
    for _ in range(10):
        for i in range(3):
            expected, _ = own.predict(obs[i, :-2])
            np.testing.assert_allclose(obs[i, -2:], expected, atol=1e-6)
        obs, *_ = venv.step(np.zeros((3, 2), np.float32))
    with pytest.raises(ValueError, match="saved agent"):
        make_base("no/such/agent", env)
    result = train_cli("--algo", "ppo", "--mode", "residual", "--base", "nowhere", "--timesteps", "10")
    assert result.returncode == 2 and "saved agent" in result.stderr
    venv.close()


def test_the_taught_table_is_what_its_command_writes(tmp_path: Path) -> None:
    from agents.report import MODELS_DIR, find_file, read_csv
    from agents.taught import BASELINE_FAMILIES, write_taught

    result = subprocess.run(
        [sys.executable, "-m", "agents.taught", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    text = (tmp_path / "taught.md").read_text()
    families = {e["family"] for e in read_csv(find_file(MODELS_DIR, "episodes"))} - set(BASELINE_FAMILIES)
    rows = [line for line in text.splitlines() if line.startswith("| `")]
    assert {r.split("`")[1] for r in rows} == families
    assert all(r.count("|") == 14 for r in rows)
    (tmp_path / "again").mkdir()
    again = write_taught(MODELS_DIR, tmp_path / "again", reps=200).read_text().splitlines()
    assert again[:3] == text.splitlines()[:3] and len(again) == len(text.splitlines())


class _StubExpert:
    """A teacher whose warm answer is fixed and whose cold answer (one observation, episode_start=True) is
    another: the cold re-solve of a suspect label must replace it where the two differ."""

    def __init__(self, warm: float, cold: float) -> None:
        self.warm, self.cold, self.cold_calls = warm, cold, 0
        self.restarts: list[np.ndarray] = []

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(obs)
        if obs.ndim == 1:
            self.cold_calls += 1
            return np.full(2, self.cold, np.float32), state
        self.restarts.append(np.asarray(episode_start, dtype=bool).copy())
        return np.full((len(obs), 2), self.warm, np.float32), state

    def predict_robot(self, i, obs):
        return self.predict(obs, episode_start=True)[0]


class _StubStudent:
    def __init__(self, value: float) -> None:
        self.value = value

    def act(self, obs):
        return np.full((len(obs), 2), self.value, np.float32)


@pytest.mark.parametrize("cold, relabelled", [(0.5, True), (0.02, False)])
def test_a_suspect_label_is_solved_cold_and_replaced_where_the_solutions_differ(
    tmp_path: Path, cold: float, relabelled: bool
) -> None:
    from agents.envs import make_native_env

    config = {**load_config("dagger", "residual", tiny_config(tmp_path)), "mode": "command"}
    venv = make_native_env(config, 2, 5, training=False, monitor=False)
    expert = _StubExpert(warm=0.0, cold=cold)
    space = StudentSpace(False, 1.0, _vector_env(venv).observation_layout.size)
    # The student's action (0.3) differs from the warm label (0) by more than the threshold: every state is checked.
    data = collect(
        venv,
        expert,
        4,
        space,
        np.random.default_rng(0),
        student=_StubStudent(0.3),
        cold_expert=expert,
        relabel_threshold=0.1,
    )
    assert data.checked == 8 == expert.cold_calls
    assert data.relabelled == (8 if relabelled else 0)
    np.testing.assert_allclose(data.label, cold if relabelled else 0.0)
    np.testing.assert_allclose(data.action, 0.3)  # the student drives
    # A replaced label restarts that robot's teacher cold at the next step.
    assert all(r.all() for r in expert.restarts[1:]) == relabelled
    venv.close()


def test_the_teacher_term_pulls_the_actor_back_toward_the_teacher() -> None:
    import torch

    from agents.algos import TeacherRegularizedPPO, mean_action
    from agents.envs import make_native_env, normalize

    config = load_config("ppo", "command")
    config["env"]["duration"] = 0.5
    gaps = {}
    for coef in (0.0, 5.0):
        venv = normalize(make_native_env(config, 2, 0, training=True, monitor=False), config, training=True)
        model = TeacherRegularizedPPO(
            "MlpPolicy",
            venv,
            n_steps=64,
            batch_size=64,
            n_epochs=10,
            learning_rate=0.02,
            seed=0,
            policy_kwargs={"net_arch": [16, 16]},
        )
        model.set_teacher(coef)
        with torch.no_grad():  # move the actor away from its teacher
            model.policy.action_net.bias.add_(0.5)
        model.learn(64)
        obs = torch.as_tensor(model.rollout_buffer.observations.reshape(-1, venv.observation_space.shape[0]))
        with torch.no_grad():
            gaps[coef] = (mean_action(model.policy, obs) - mean_action(model.teacher, obs)).abs().mean().item()
        venv.close()
    assert gaps[5.0] < 0.5 * gaps[0.0], gaps


def test_distillation_refuses_the_flags_it_cannot_honour() -> None:
    for flags in (["--timesteps", "1000"], ["--n-envs", "4"], ["--init-from", "x"]):
        result = train_cli("--algo", "dagger", *flags, "--out", "/tmp/never-written")
        assert result.returncode == 2 and flags[0] in result.stderr and "[distill]" in result.stderr


@pytest.mark.parametrize("shipped", [None, "ppo-residual-mpc-robust/seed0", "ppo-command/seed0"])
def test_one_observation_takes_the_lean_path_and_equals_the_batch_path(dagger_run: Path, shipped: str | None) -> None:
    """AgentPolicy's single-observation path (floats, NumpyActor.one) against its batch path (the general
    arithmetic) on the same states: a residual over the feed-forward, a gated residual over ADRC+MPC, a command
    agent."""
    import gymnasium as gym

    from agents.report import MODELS_DIR

    agent = load_agent(dagger_run if shipped is None else MODELS_DIR / shipped)
    env = gym.make("WMRTrack-v0", scenario="random", disturbance="random", duration=0.5)
    one, batch = agent.build(env), agent.build(env)
    obs, _ = env.reset(seed=8)
    for t in range(30):
        a, _ = one.predict(obs, episode_start=t == 0)
        b, _ = batch.predict(obs[None, :], episode_start=np.array([t == 0]))
        np.testing.assert_allclose(a, b[0], atol=2e-6)
        obs, *_ = env.step(a)
    assert one.clips == batch.clips
    env.close()


def test_an_agent_with_an_observation_option_runs_in_every_suite_env_with_it(tmp_path: Path) -> None:
    from agents.robustness import as_variant
    from agents.suite import observation_kwargs

    assert observation_kwargs({"env": {"command_history": 2, "action_delay": 1}}) == {"command_history": 2}
    assert observation_kwargs({"env": {"command_history": 0}}) == {}
    run = tmp_path / "family" / "seed0"
    run.mkdir(parents=True)
    config = load_config("dagger", "residual", tiny_config(tmp_path))
    config["env"] = {**config["env"], "command_history": 1}
    (run / "config.json").write_text(json.dumps({**config, "run": vars(config["run"])}, default=str))
    variant = as_variant(run)
    assert variant.label == "family/seed0" and dict(variant.env_kwargs) == {"command_history": 1}


def test_the_training_scenarios_draw_what_their_descriptions_say() -> None:
    from wmr_gym.references import SCENARIOS, sample_random_profile

    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 20.0, 401)
    for _ in range(50):
        v, w = SCENARIOS["random_slow"].draw(rng).profile(t)
        assert np.all(v >= -1e-12) and np.all(v <= 0.6 + 1e-12) and np.all(np.abs(w) <= 1.2 + 1e-12)
        v, w = SCENARIOS["random_stop"].draw(rng).profile(t)
        assert not np.any(v) and not np.any(w)
    with pytest.raises(ValueError, match="mean_speed"):
        sample_random_profile(rng, mean_speed=(0.5, 2.0))


def test_random_mixed_draws_a_stationary_reference_for_a_quarter_and_random_s_otherwise() -> None:
    from wmr_gym.references import MIXED_STOP_SHARE, SCENARIOS

    t = np.linspace(0.0, 20.0, 401)
    stationary = 0
    for seed in range(400):
        rng, again = np.random.default_rng(seed), np.random.default_rng(seed)
        episode = SCENARIOS["random_mixed"].draw(rng)
        kind = "random_stop" if again.uniform() < MIXED_STOP_SHARE else "random"
        expected = SCENARIOS[kind].draw(again)
        # The same generator after the pick gives the picked scenario's own episode: start and reference alike.
        assert episode.robot_pose == expected.robot_pose and episode.reference_start == expected.reference_start
        np.testing.assert_array_equal(np.asarray(episode.profile(t)), np.asarray(expected.profile(t)))
        stationary += kind == "random_stop"
    assert MIXED_STOP_SHARE == 0.25  # "a quarter", as the scenario's description says
    assert 0.15 < stationary / 400 < 0.35  # 25 % within 4 standard deviations of 400 draws


def test_a_hidden_input_stays_unseen_through_the_fit_and_only_there() -> None:
    import torch
    from gymnasium import spaces
    from stable_baselines3.common.policies import ActorCriticPolicy

    from agents.distill import fit, hidden_columns
    from wmr_gym.observation import ObservationLayout

    layout = ObservationLayout(preview_steps=2, preview_dt=0.1, command_history=1)
    hidden = hidden_columns(layout, ["commands"])
    assert hidden.tolist() == [12, 13]
    rng = np.random.default_rng(0)
    x = rng.normal(size=(256, layout.size)).astype(np.float32)
    y = np.tanh(x[:, hidden] + x[:, :2]).astype(np.float32)  # the target leans on the hidden inputs
    w = np.ones(len(x), np.float32)
    other = x.copy()
    other[:, hidden] = rng.normal(size=(len(x), 2))

    def actions(policy: ActorCriticPolicy, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return policy.get_distribution(torch.as_tensor(obs)).distribution.mean.numpy()

    for cols, unseen in ((hidden, True), (None, False)):
        torch.manual_seed(0)
        policy = ActorCriticPolicy(
            spaces.Box(-10, 10, (layout.size,), np.float32),
            spaces.Box(-1, 1, (2,), np.float32),
            lambda _: 1e-3,
            net_arch=[16],
        )
        fit(policy, x, y, w, 3, 64, 1e-2, np.random.default_rng(1), progress=False, hidden=cols)
        assert np.array_equal(actions(policy, x), actions(policy, other)) is unseen


def test_hidden_inputs_are_checked_against_the_fields_and_the_observation() -> None:
    from agents.distill import hidden_columns
    from wmr_gym.observation import ObservationLayout

    with pytest.raises(ValueError, match=r"hidden_inputs\[0\].*commands"):
        DistillConfig.from_table({"hidden_inputs": ["velocity"]}, "dagger")
    with pytest.raises(ValueError, match="must be a list"):
        DistillConfig.from_table({"hidden_inputs": "commands"}, "dagger")
    with pytest.raises(ValueError, match="command_history > 0"):
        hidden_columns(ObservationLayout(preview_steps=2, preview_dt=0.1), ["commands"])


def distill_tiny(tmp_path: Path, text: str) -> Path:
    """Run ``wmr-train --algo dagger`` on a config's ``text``; the run directory."""
    config = tmp_path / "config.toml"
    config.write_text(text)
    out = tmp_path / "run"
    result = train_cli(
        "--algo", "dagger", "--config", str(config), "--out", str(out), "--no-final-eval", "--no-progress"
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return out


def test_a_distillation_run_keeps_its_hidden_inputs_unseen_in_the_saved_agent(tmp_path: Path) -> None:
    text = tiny_config(tmp_path).read_text()
    text = text.replace("[distill]\n", '[distill]\nhidden_inputs = ["commands"]\n', 1)
    text = text.replace("[env]\n", "[env]\ncommand_history = 1\n", 1)
    agent = load_agent(distill_tiny(tmp_path, text))
    first = agent.model.policy.mlp_extractor.policy_net[0].weight.detach().numpy()
    from wmr_gym.observation import ObservationLayout

    columns = ObservationLayout(preview_steps=30, preview_dt=0.1, command_history=1).commands
    assert first.shape[1] == 70 + 2 and not first[:, columns].any() and first[:, : columns.start].any()


def test_select_iqm_keeps_the_round_of_the_lowest_iqm(tmp_path: Path) -> None:
    text = tiny_config(tmp_path).read_text().replace("[distill]\n", '[distill]\nselect = "iqm"\n', 1)
    config = json.loads((distill_tiny(tmp_path, text) / "config.json").read_text())
    records = config["distill"]["rounds_record"]
    assert len(records) >= 2 and all("eval_iqm_cost_ratio" in r for r in records)
    iqms = [r["eval_iqm_cost_ratio"] for r in records]
    assert config["distill"]["best_round"] == int(np.argmin(iqms))
    with pytest.raises(ValueError, match=r"select.*'mean', 'iqm'"):
        DistillConfig.from_table({"select": "median"}, "dagger")
    # One episode whose teacher's cost is near zero moves the mean below 1, not the IQM.
    from agents.distill import round_statistic

    ratios = np.array([0.37, *np.linspace(1.001, 1.006, 11)])
    assert round_statistic(ratios, "mean") < 1.0 < round_statistic(ratios, "iqm")


def test_an_anchored_distillation_run_saves_a_student_that_commands_its_base_on_the_reference(tmp_path: Path) -> None:
    import gymnasium as gym

    text = tiny_config(tmp_path).read_text().replace("[distill]\n", "[distill]\nanchored = true\n", 1)
    out = distill_tiny(tmp_path, text)
    agent = load_agent(out)
    assert agent.config["distill"]["anchored"] and agent.config["policy_kwargs"]["net_arch"]["pi"] == [512, 512]
    from agents.ship import _config_rows

    assert "anchored" in dict(_config_rows(json.loads((out / "config.json").read_text())))["student"]
    env = gym.make("WMRTrack-v0", scenario="random", disturbance="random", duration=1.0)
    fast, slow = agent.build(env), agent.build(env, backend="sb3")
    assert fast.actor is not None and fast.actor.twin is not None
    obs, _ = env.reset(seed=4)
    i = env.unwrapped.observation_layout.reference_velocity.start
    for _ in range(20):
        on_reference = obs.copy()
        on_reference[:4] = (0.0, 0.0, 0.0, 1.0)
        feedforward = fast.base.action_one(float(obs[i]), float(obs[i + 1]))
        for policy in (fast, slow):
            np.testing.assert_allclose(policy.predict(on_reference)[0], feedforward, atol=2e-6)
        a, _ = fast.predict(obs)
        np.testing.assert_allclose(a, slow.predict(obs)[0], atol=5e-6)
        assert np.abs(a - feedforward).max() > 1e-4  # off the reference the student gives feedback
        obs, *_ = env.step(a)
    env.close()
    command = tmp_path / "command.toml"
    command.write_text(text.replace('mode = "residual"', 'mode = "command"'))
    refused = train_cli("--algo", "dagger", "--config", str(command), "--out", str(tmp_path / "c"), "--no-progress")
    assert refused.returncode == 2 and "anchored" in refused.stderr and "residual" in refused.stderr


def test_an_agent_plus_aware_runs_inside_the_aware_compensations(dagger_run: Path, tmp_path: Path) -> None:
    import gymnasium as gym

    from agents.suite import PolicySpec, build_policy, expand_sources
    from baselines.rate_governor import HEADROOM, command_rate_limits
    from baselines.rollout import rollout

    family = tmp_path / "student"
    family.mkdir()
    (family / "seed0").symlink_to(dagger_run)
    [(source, name, run)] = expand_sources([f"{family}+aware"])
    assert (source, name, run) == (f"{family / 'seed0'}+aware", "student+aware", "seed0")
    spec = PolicySpec(source, name, run)
    assert spec.name == "student+aware/seed0" and spec.compensation == "aware" and spec.path == family / "seed0"
    assert PolicySpec(source).name == "student+aware/seed0"  # a seed given alone is named as in its family
    with pytest.raises(ValueError, match="adrc-mpc-aware"):
        PolicySpec("adrc-mpc+aware")
    from agents.robustness import expand_variants

    [variant] = expand_variants([f"{family}+aware"])  # the robustness suite names it as the benchmark does
    assert (variant.label, variant.source) == ("student+aware/seed0", source)
    # Where no condition is on, every layer is the identity: the agent's own trajectory, bit for bit.
    env = gym.make("WMRTrack-v0", scenario="random", disturbance="random", duration=1.0)
    plain = rollout(load_agent(dagger_run).build(env), env, seed=3)
    composed = rollout(spec.build(env), env, seed=3)
    np.testing.assert_array_equal(composed.command, plain.command)
    # Under a torque limit the governor holds the command's rate to what the motors can follow.
    env = gym.make("WMRTrack-v0", scenario="random", disturbance="random", duration=1.0, torque_limit=2.0)
    unwrapped = env.unwrapped
    limits = command_rate_limits(2.0, unwrapped.robot, unwrapped.control_dt, HEADROOM)
    governed = rollout(build_policy(source, env), env, seed=3)

    def steps(commands: np.ndarray) -> np.ndarray:  # from the episode's stop start
        return np.abs(np.diff(np.vstack([np.zeros(2), commands]), axis=0))

    assert (steps(governed.command) <= limits + 1e-6).all()  # the action is float32
    assert (steps(rollout(load_agent(dagger_run).build(env), env, seed=3).command) > limits).any()
