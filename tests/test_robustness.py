"""The robustness benchmark's plan, tables and figures (with a stand-in for the rollouts), and one real job."""

import csv
import math

import pytest

from agents import robustness
from agents.robustness import (
    BASELINE,
    PI_SERVO,
    REALISTIC,
    Level,
    PolicyVariant,
    ScenarioItem,
    make_conditions,
    make_suite,
    plan_jobs,
    run_job,
    run_robustness,
)
from wmr_gym.model import RobotParams
from wmr_gym.rules import CONFIG_FIELDS, ROBUSTNESS_FIELDS

SCENARIO_COST = {
    "circle": 2.0,
    "double_lane_change": 1e-6,
    "parallel_parking": 0.3,
    "regulation": 1.5,
    "random (held out)": 0.5,
}


def _severity(env_kwargs):
    return float(len(env_kwargs))


def fake_job(variant, item, env_kwargs):
    """Costs known in advance: the terminal policy pays twice ADRC+MPC's, every option set adds 100 %; the
    terminal policy terminates on the random references under any option."""
    rows = []
    for seed in item.seeds:
        factor = 2.0 if variant.label == "terminal" else 1.0
        cost = SCENARIO_COST[item.label] * factor * (1.0 + _severity(env_kwargs))
        rows.append(
            {
                "policy": variant.label,
                "scenario": item.label,
                "seed": seed,
                "cost": cost,
                "terminated": variant.label == "terminal" and item.scenario == "random" and bool(env_kwargs),
                "steps": 10,
                "rmse_x_e": 0.1 * factor,
                "rmse_y_e": 0.2,
                "rmse_theta_e": 0.3,
                "max_constraint_value": 0.5 * factor,
                "fallbacks": 1 if variant.source == BASELINE else 0,
                "peak_wheel_torque": 5.0,
                "saturated_steps": 0,
                "wall_s": 0.0,
            }
        )
    return rows


def test_conditions_and_levels_are_the_documented_data():
    by_name = {c.name: c for c in make_conditions()}
    assert list(by_name) == ["mass", "pose_noise", "delay", "torque_limit", "realistic"]
    for condition in by_name.values():
        assert condition.levels[0].env_kwargs == {}  # every condition starts from the paper's setting
    mass = by_name["mass"].levels
    assert [lv.value for lv in mass] == [0, 15, 30, 50]
    heavy = mass[-1].env_kwargs["plant_robot"]
    assert (heavy.m, heavy.I0) == (pytest.approx(6.0), pytest.approx(3.75))
    assert by_name["pose_noise"].levels[-1].env_kwargs == {"observation_noise": (0.05, 0.05, 0.05, 0.0, 0.0)}
    assert [lv.env_kwargs.get("action_delay", 0) for lv in by_name["delay"].levels] == [0, 1, 3, 5]
    assert [lv.env_kwargs.get("torque_limit") for lv in by_name["torque_limit"].levels] == [None, 16, 6, 2]
    assert by_name["realistic"].levels[1].env_kwargs == REALISTIC
    assert set(REALISTIC) == {
        "plant_robot",
        "robot_randomization",
        "observation_noise",
        "servo_noise",
        "action_delay",
        "torque_limit",
    }
    # The evaluation conditions of wmr-train ([run] eval_conditions) take exactly these keys.
    assert set(ROBUSTNESS_FIELDS) == set(REALISTIC) and set(ROBUSTNESS_FIELDS) <= set(CONFIG_FIELDS)
    assert isinstance(REALISTIC["plant_robot"], RobotParams) and len(REALISTIC["observation_noise"]) == 5
    assert make_conditions(mass=(), delay=(), realistic=False)[0].name == "pose_noise"


def test_suite_is_the_paper_scenarios_and_held_out_references():
    suite = make_suite()
    assert [i.scenario for i in suite] == ["circle", "double_lane_change", "parallel_parking", "regulation", "random"]
    assert suite[1].env_kwargs == {"duration": robustness.LANE_CHANGE_DURATION}
    assert suite[-1].seeds == robustness.RANDOM_SEEDS and suite[-1].disturbance == "random"
    short = make_suite(random_seeds=(1,), duration=2.0)
    assert all(i.env_kwargs["duration"] == 2.0 for i in short)


def test_the_shared_nominal_level_runs_once():
    variants = [PolicyVariant(BASELINE, BASELINE), PolicyVariant("terminal", "terminal"), PI_SERVO]
    conditions = make_conditions()
    suite = make_suite(random_seeds=(1,))
    jobs, where = plan_jobs(variants, conditions, suite)
    levels = sum(len(c.levels) for c in conditions)
    distinct = levels - len(conditions) + 1  # every condition's "none" is one setting
    by_name = {c.name: c for c in conditions}
    pi = sum(len(by_name[n].levels) for n in PI_SERVO.conditions) - len(PI_SERVO.conditions) + 1
    assert len(jobs) == (2 * distinct + pi) * len(suite)
    # The PI servo runs under some conditions only; its "none" is its own job (a different env).
    assert ("mass", 2, PI_SERVO.label, "circle") in where and ("delay", 2, PI_SERVO.label, "circle") not in where
    assert ("delay", 3, BASELINE, "circle") in where
    assert where[("mass", 0, BASELINE, "circle")] == where[("delay", 0, BASELINE, "circle")]


def test_tables_and_figures_from_stand_in_rollouts(tmp_path):
    conditions = make_conditions(mass=(0.0, 0.25), pose_noise=(), delay=(0, 2), torque_limit=(), realistic=True)
    suite = make_suite(random_seeds=(7, 8), duration=1.0)
    rows = run_robustness(["terminal"], tmp_path, conditions, suite, backend="serial", runner=fake_job, scores=False)
    by = {(r["condition"], r["level"], r["policy"], r["scenario"]): r for r in rows}
    # ADRC+MPC is added and is its own reference; the terminal policy costs twice, on every scenario and overall.
    assert by[("delay", "2 steps", BASELINE, "all")]["cost_ratio"] == 1.0
    assert by[("delay", "2 steps", "terminal", "circle")]["cost_ratio"] == pytest.approx(2.0)
    assert by[("delay", "2 steps", "terminal", "all")]["cost_ratio"] == pytest.approx(2.0)
    assert by[("delay", "2 steps", "terminal", "all")]["cost_mean"] == pytest.approx(
        2 * 2 * (2.0 + 1e-6 + 0.3 + 1.5 + 0.5 * 2) / 6
    )
    assert by[("delay", "0 steps", "terminal", "all")]["failures"] == 0
    assert by[("delay", "2 steps", "terminal", "all")]["failures"] == 2
    assert by[("delay", "2 steps", BASELINE, "all")]["fallbacks"] == 6
    assert by[("mass", "+25 %", PI_SERVO.label, "all")]["cost_ratio"] == pytest.approx(1.0)
    assert ("delay", "2 steps", PI_SERVO.label, "all") not in by
    assert by[("realistic", "realistic", "terminal", "regulation")]["cost_mean"] == pytest.approx(
        1.5 * 2 * (1 + len(REALISTIC))
    )
    for name in (
        "robustness.csv",
        "robustness-episodes.csv",
        "robustness.md",
        "mass.png",
        "delay.png",
        "realistic.png",
    ):
        assert (tmp_path / name).stat().st_size > 0
    with open(tmp_path / "robustness-episodes.csv") as f:
        episodes = list(csv.DictReader(f))
    assert len(episodes) == (3 * 2 + 2 * 2 + 3 * 2) * 6  # (mass, realistic: 3 policies, delay: 2) x levels x eps
    text = (tmp_path / "robustness.md").read_text()
    assert "## Command latency (`delay`)" in text and "| 2 steps | terminal | " in text and "| 2/6 |" in text


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="backend='dask' is not known"):
        run_robustness([BASELINE], tmp_path, backend="dask")
    with pytest.raises(ValueError, match="neither a baseline"):
        run_robustness(["no-such-policy"], tmp_path, backend="serial", runner=fake_job)
    with pytest.raises(SystemExit, match="--conditions"):
        robustness.main(["--conditions", "wind", "--out", str(tmp_path)])


@pytest.mark.parametrize("variant", [PolicyVariant("terminal", "terminal"), PI_SERVO])
def test_one_real_job_measures_an_episode(variant):
    item = ScenarioItem("circle", "circle", "paper", (0,), {"duration": 0.3})
    (row,) = run_job(variant, item, {})
    assert row["policy"] == variant.label and row["steps"] == 30 and not row["terminated"]
    assert row["cost"] > 0 and math.isfinite(row["rmse_x_e"]) and row["max_constraint_value"] <= 1.0 + 1e-9
    assert row["peak_wheel_torque"] > 0 and row["saturated_steps"] == 0


def test_levels_are_plain_data():
    level = Level("x", 1.0, {"action_delay": 1})
    assert level.env_kwargs == {"action_delay": 1}


def test_redraw_rebuilds_the_table_and_figures_from_the_csv(tmp_path):
    conditions = make_conditions(mass=(0.0, 0.5), pose_noise=(), delay=(), torque_limit=(), realistic=False)
    run_robustness(["terminal"], tmp_path, conditions, make_suite(random_seeds=(1,)), backend="serial", runner=fake_job)
    table = (tmp_path / "robustness.md").read_text()
    (tmp_path / "robustness.md").unlink()
    (tmp_path / "mass.png").unlink()
    robustness.main(["--redraw", "--out", str(tmp_path)])
    assert (tmp_path / "robustness.md").read_text() == table
    assert (tmp_path / "mass.png").stat().st_size > 0
    rows = robustness.read_rows(tmp_path / "robustness.csv")
    assert isinstance(rows[0]["level_index"], int) and isinstance(rows[0]["cost_mean"], float)


def test_wmr_benchmark_suite_robustness_runs_the_robustness_benchmark(monkeypatch, tmp_path, capsys):
    import agents.robustness
    from agents import benchmark

    calls = []

    def fake_run(policies, out_dir, **kwargs):
        calls.append((list(policies), out_dir, kwargs))
        (tmp_path / "robustness.md").write_text("robustness table\n")
        return []

    monkeypatch.setattr(agents.robustness, "run_robustness", fake_run)
    benchmark.main(
        ["--suite", "robustness", "--policy", "terminal", "--out", str(tmp_path), "--workers", "2", "--no-figures"]
    )
    ((policies, out_dir, kwargs),) = calls
    assert policies == ["terminal"] and out_dir == str(tmp_path)
    assert kwargs == {"backend": "local", "workers": 2, "address": None, "figures": False}
    assert "robustness table" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        benchmark.main(["--suite", "robustness", "--duration", "3"])


def scored_job(variant, item, env_kwargs):
    """fake_job's costs, the feed-forward paying 10x ADRC+MPC's and the runs of family ``fam`` half of it."""
    rows = fake_job(variant, item, env_kwargs)
    scale = 10.0 if variant.label == "feedforward" else 0.5 if variant.label.startswith("fam/") else 1.0
    return [{**row, "cost": row["cost"] * scale} for row in rows]


def test_normalized_score_statistics_over_seeds_and_settings(tmp_path):
    conditions = make_conditions(mass=(0.0, 0.25), pose_noise=(), delay=(0, 2), torque_limit=(), realistic=False)
    suite = make_suite(random_seeds=(7, 8), duration=1.0)
    family = [PolicyVariant("fam/seed0", "terminal"), PolicyVariant("fam/seed1", "terminal")]
    run_robustness(
        ["terminal", *family],
        tmp_path,
        conditions,
        suite,
        backend="serial",
        runner=scored_job,
        pi_servo=False,
        figures=False,
        reps=200,
    )
    with open(tmp_path / "robustness-statistics.csv") as f:
        table = {(r["group"], r["policy"]): r for r in csv.DictReader(f)}
    assert {g for g, _ in table} == {"robustness suite", "mass", "delay", "nominal"}
    # 0 = the feed-forward, 1 = ADRC+MPC; the family's two seeds are its runs, the suite's settings its tasks.
    suite_rows = {p: table[("robustness suite", p)] for p in ("feedforward", BASELINE, "terminal", "fam")}
    assert float(suite_rows["feedforward"]["iqm"]) == pytest.approx(0.0)
    assert float(suite_rows[BASELINE]["iqm"]) == pytest.approx(1.0)
    assert float(suite_rows["terminal"]["iqm"]) == pytest.approx((10 - 2) / 9)
    fam = suite_rows["fam"]
    assert (int(fam["runs"]), int(fam["episodes"])) == (2, 2 * 6)  # mass +25 % and delay 2: 6 episodes each
    assert float(fam["iqm"]) == pytest.approx(1 + 0.5 / 9) and float(fam["ci_low"]) > 1
    assert float(fam["p_improvement"]) == pytest.approx(1.0)
    assert "| robustness suite | fam | 2 x 12 |" in (tmp_path / "robustness-statistics.md").read_text()


def test_a_family_directory_expands_to_its_seeds(tmp_path):
    for k in (0, 1):
        (tmp_path / "ppo-x" / f"seed{k}").mkdir(parents=True)
        (tmp_path / "ppo-x" / f"seed{k}" / "config.json").write_text("{}")
    variants = robustness.expand_variants([BASELINE, tmp_path / "ppo-x", tmp_path / "ppo-x" / "seed1"])
    assert [v.label for v in variants] == [BASELINE, "ppo-x/seed0", "ppo-x/seed1", "ppo-x/seed1"]
    assert robustness.family_of("ppo-x/seed1") == ("ppo-x", "seed1") and robustness.family_of("terminal") == (
        "terminal",
        "0",
    )
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="without config.json"):
        robustness.expand_variants([tmp_path / "empty"])


def test_episodes_without_a_scale_are_left_out_and_named(tmp_path):
    """Where the feed-forward is not worse than ADRC+MPC (the lane change under pose noise) the score has no
    scale: those episodes leave every group, and the statistics say which."""

    def job(variant, item, env_kwargs):
        rows = scored_job(variant, item, env_kwargs)
        if variant.label == "feedforward" and item.scenario == "double_lane_change" and env_kwargs:
            rows = [{**row, "cost": 0.0} for row in rows]
        return rows

    conditions = make_conditions(mass=(0.0, 0.25), pose_noise=(), delay=(), torque_limit=(), realistic=False)
    run_robustness(
        [PolicyVariant("fam/seed0", "terminal"), PolicyVariant("fam/seed1", "terminal")],
        tmp_path,
        conditions,
        make_suite(random_seeds=(7,), duration=1.0),
        backend="serial",
        runner=job,
        pi_servo=False,
        figures=False,
        reps=100,
    )
    with open(tmp_path / "robustness-statistics.csv") as f:
        table = {(r["group"], r["policy"]): r for r in csv.DictReader(f)}
    fam = table[("robustness suite", "fam")]
    assert int(fam["episodes"]) == 4 and float(fam["iqm"]) == pytest.approx(1 + 0.5 / 9)
    assert int(table[("nominal", "fam")]["episodes"]) == 5  # the nominal lane change keeps its scale
    assert "Left out" in (tmp_path / "robustness-statistics.md").read_text()
    assert "mass +25 %: double_lane_change (seed 0)" in fam["unscaled_episodes"]


def test_bad_replications_are_refused():
    with pytest.raises(ValueError, match="reps"):
        robustness.robustness_statistics([], make_conditions(), reps=0)
    with pytest.raises(ValueError, match="reps"):
        run_robustness(["terminal"], "unused", backend="serial", runner=fake_job, reps=-1)
