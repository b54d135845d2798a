"""Development episodes (agents.develop): ADRC+MPC is its own reference, other policies are measured against it,
and the benchmark's held-out seeds are refused."""

from __future__ import annotations

import numpy as np
import pytest

from agents.develop import develop_rows, main


def test_development_rows_measure_each_policy_against_adrc_mpc_on_the_same_episodes() -> None:
    rows = {r["policy"]: r for r in develop_rows(["terminal"], ["regulation"], seeds=(700,))}
    assert set(rows) == {"adrc-mpc", "terminal"}
    assert rows["adrc-mpc"]["cost_ratio"] == 1.0 and rows["adrc-mpc"]["iqm_cost_ratio"] == 1.0
    assert rows["terminal"]["cost_ratio"] > 1.0 and rows["terminal"]["terminations"] == 0
    assert rows["terminal"]["iqm_cost_ratio"] == pytest.approx(rows["terminal"]["cost_ratio"])  # one episode


def test_the_benchmarks_held_out_seeds_are_refused(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit):
        main(["terminal", "--seeds", "20000"])
    assert "held-out" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["terminal", "--seeds", "10003"])
    assert "training's evaluation" in capsys.readouterr().err


def test_a_condition_applies_to_every_episode_and_a_bad_one_is_named(capsys: pytest.CaptureFixture) -> None:
    limited = develop_rows(["adrc-mpc-governor"], ["regulation"], seeds=(700,), env_kwargs={"torque_limit": 2.0})
    assert {r["policy"]: r["cost_ratio"] for r in limited}["adrc-mpc-governor"] < 1.0  # the governor helps there
    for bad, match in (("torque_limit", "KEY=VALUE"), ("torque_limit=-1", "torque_limit"), ("torqe_limit=2", "torqe")):
        with pytest.raises(SystemExit):
            main(["terminal", "--scenario", "regulation", "--set", bad])
        assert match in capsys.readouterr().err


def test_the_random_scenario_runs_one_reference_per_seed(capsys: pytest.CaptureFixture) -> None:
    assert main(["terminal", "--scenario", "random", "--seeds", "700", "701"]) == 0
    table = capsys.readouterr().out
    assert "| terminal | random |" in table and "| adrc-mpc | random | 1.0000 |" in table
    assert main(["terminal", "--scenario", "random_mixed", "--seeds", "700"]) == 0
    assert "| terminal | random_mixed |" in capsys.readouterr().out


def test_a_family_directory_gets_a_row_pooled_over_its_seeds(tmp_path) -> None:
    from agents.benchmark import MODELS_DIR

    family = tmp_path / "small"
    family.mkdir()
    for seed in ("seed0", "seed1"):
        (family / seed).symlink_to(MODELS_DIR / "dagger-mpc-small" / seed, target_is_directory=True)
    rows = {r["policy"]: r for r in develop_rows([str(family)], ["regulation"], seeds=(700, 701))}
    assert set(rows) == {"adrc-mpc", "small/seed0", "small/seed1", "small (2 seeds)"}
    pooled, seeds = rows["small (2 seeds)"], [rows["small/seed0"], rows["small/seed1"]]
    assert pooled["cost_ratio"] == pytest.approx(sum(r["cost_ratio"] for r in seeds) / 2)  # two episodes each
    assert pooled["worst"] == max(r["worst"] for r in seeds)
    assert pooled["sse_x_e"] == max(r["sse_x_e"] for r in seeds) and pooled["terminations"] == 0


def test_against_pairs_each_episode_with_the_named_policys(tmp_path, monkeypatch, capsys) -> None:
    """Differences are taken episode by episode (a family's seeds averaged first), with the standard error of their
    mean over episodes; a name not in the table is refused before any episode runs."""
    import numpy as np

    import agents.develop as develop
    from agents.benchmark import MODELS_DIR

    family = tmp_path / "small"
    family.mkdir()
    for seed in ("seed0", "seed1"):
        (family / seed).symlink_to(MODELS_DIR / "dagger-mpc-small" / seed, target_is_directory=True)
    costs = {
        "adrc-mpc": [1.0, 2.0, 4.0, 1.0],
        "terminal": [1.2, 1.8, 6.0, 1.0],
        "small/seed0": [1.0, 2.2, 5.6, 0.8],
        "small/seed1": [1.2, 1.8, 4.0, 1.0],
    }

    def fake_evaluate(spec, item):
        row = {"sse_x_e": 0.0, "sse_y_e": 0.0, "sse_theta_e": 0.0, "terminated": False}
        return [{**row, "return": -c} for c in costs[spec.name][: len(item.seeds)]], None

    monkeypatch.setattr(develop, "evaluate", fake_evaluate)
    mpc = np.array(costs["adrc-mpc"])
    terminal = np.array(costs["terminal"]) / mpc
    small = (np.array(costs["small/seed0"]) + np.array(costs["small/seed1"])) / 2 / mpc
    for name in ("terminal", "small", "small (2 seeds)"):
        rows = {r["policy"]: r for r in develop_rows(["terminal", str(family)], ["random"], (1, 2, 3, 4), against=name)}
        reference = terminal if name == "terminal" else small
        for policy, ratio in (("terminal", terminal), ("small (2 seeds)", small), ("adrc-mpc", np.ones(4))):
            diff = ratio - reference
            assert rows[policy]["difference"] == pytest.approx(diff.mean()), (name, policy)
            assert rows[policy]["difference_se"] == pytest.approx(diff.std(ddof=1) / 2), (name, policy)
    # Unpaired, the seeds' standard error would differ: the pairing is what is measured.
    assert rows["terminal"]["difference_se"] != pytest.approx(np.sqrt(terminal.var(ddof=1) / 4 + small.var(ddof=1) / 4))

    def no_rollouts(spec, item):
        raise AssertionError("an episode ran before --against was checked")

    monkeypatch.setattr(develop, "evaluate", no_rollouts)
    with pytest.raises(SystemExit):
        main(["terminal", "--scenario", "regulation", "--against", "adrc-mpc-awre"])
    err = capsys.readouterr().err
    assert "--against 'adrc-mpc-awre'" in err and "'terminal'" in err and "'adrc-mpc'" in err


def test_against_adds_a_column_to_the_table(capsys: pytest.CaptureFixture) -> None:
    assert main(["terminal", "--scenario", "regulation", "--seeds", "700", "701", "--against", "terminal"]) == 0
    table = capsys.readouterr().out
    assert "difference to terminal +- SE |" in table
    assert "| terminal | regulation |" in table and "+0.0000 +- 0.0000 |" in table


def test_episodes_are_written_with_their_kind(tmp_path, capsys) -> None:
    import csv

    import gymnasium as gym

    import wmr_gym  # noqa: F401  (registers the env)
    from agents.develop import EPISODE_COLUMNS

    out = tmp_path / "new" / "episodes.csv"
    argv = ["terminal", "--scenario", "regulation", "--scenario", "random", "--seeds", "700", "701"]
    assert main([*argv, "--set", "duration=3.0", "--episodes", str(out)]) == 0  # 3 s episodes: the kind is the start's
    table = capsys.readouterr().out
    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(EPISODE_COLUMNS)
    by = {(r["policy"], r["scenario"], int(r["seed"])): r for r in rows}
    assert len(rows) == len(by) == 8  # 2 policies x 2 scenarios x 2 seeds
    for scenario in ("regulation", "random"):
        for seed in (700, 701):
            mpc, terminal = by[("adrc-mpc", scenario, seed)], by[("terminal", scenario, seed)]
            assert float(mpc["cost_ratio"]) == 1.0 and terminal["terminated"] == "False"
            assert float(terminal["cost_ratio"]) == pytest.approx(float(terminal["cost"]) / float(mpc["cost"]))
            env = gym.make("WMRTrack-v0", scenario=scenario, disturbance="random")
            _, info = env.reset(seed=seed)
            env.close()
            x_e, y_e, theta_e = info["tracking_error"]
            for row in (mpc, terminal):  # each row its own seed's episode
                assert float(row["start_distance"]) == pytest.approx(float(np.hypot(x_e, y_e)))
                assert float(row["start_heading"]) == pytest.approx(abs(float(theta_e)))
        ratios = [float(by[("terminal", scenario, s)]["cost_ratio"]) for s in (700, 701)]
        assert f"| terminal | {scenario} | {np.mean(ratios):.4f} |" in table
    random_starts = {by[("adrc-mpc", "random", s)]["start_distance"] for s in (700, 701)}
    assert len(random_starts) == 2  # the seeds draw different starts, so the rows cannot be swapped unseen
    for seed in (700, 701):
        assert float(by[("adrc-mpc", "regulation", seed)]["reference_speed"]) == pytest.approx(0.0, abs=1e-9)
        assert float(by[("adrc-mpc", "random", seed)]["reference_speed"]) > 0.05


def test_an_episodes_path_that_cannot_be_written_is_refused_before_any_episode(tmp_path, monkeypatch, capsys) -> None:
    import agents.develop as develop

    monkeypatch.setattr(develop, "develop_rows", lambda *a, **k: pytest.fail("an episode ran"))
    (tmp_path / "file").write_text("")
    for bad in (tmp_path, tmp_path / "file" / "episodes.csv"):
        with pytest.raises(SystemExit):
            main(["terminal", "--seeds", "700", "--episodes", str(bad)])
        assert "--episodes" in capsys.readouterr().err
