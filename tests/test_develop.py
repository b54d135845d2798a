"""Development episodes (agents.develop): ADRC+MPC is its own reference, other policies are measured against it,
and the benchmark's held-out seeds are refused."""

from __future__ import annotations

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


def test_against_pairs_each_episode_with_the_named_policys(capsys: pytest.CaptureFixture) -> None:
    rows = {r["policy"]: r for r in develop_rows(["terminal"], ["random"], seeds=(700, 701, 702), against="adrc-mpc")}
    terminal, mpc = rows["terminal"], rows["adrc-mpc"]
    assert terminal["difference"] == pytest.approx(terminal["cost_ratio"] - 1.0)  # ADRC+MPC's ratio is 1 throughout
    assert terminal["difference_se"] > 0.0
    assert mpc["difference"] == 0.0 and mpc["difference_se"] == 0.0
    assert main(["terminal", "--scenario", "regulation", "--seeds", "700", "701", "--against", "terminal"]) == 0
    table = capsys.readouterr().out
    assert "difference to terminal +- SE" in table and "| terminal | regulation |" in table
    assert "+0.0000 +- 0.0000 |" in table
    with pytest.raises(SystemExit):
        main(["terminal", "--scenario", "regulation", "--against", "adrc-mpc-aware"])
    err = capsys.readouterr().err
    assert "adrc-mpc-aware" in err and "'terminal'" in err and "'adrc-mpc'" in err
