"""Fan-out backends give the same results in the same order; Ray runs on a local 2-CPU instance."""

import math
import operator

import pytest

from agents.parallel import run_tasks

JOBS = [(1, 2), (3, 4), (5, 6), (7, 8)]


def test_serial_and_local_pool_agree():
    assert run_tasks(operator.mul, JOBS, backend="serial") == [2, 12, 30, 56]
    assert run_tasks(operator.mul, JOBS, backend="local", workers=2) == [2, 12, 30, 56]


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="backend='dask' is not known; valid choices"):
        run_tasks(operator.mul, JOBS, backend="dask")


def test_ray_backend_on_a_local_instance_of_two_cpus():
    pytest.importorskip("ray")
    assert run_tasks(operator.mul, JOBS, backend="ray", workers=2) == [2, 12, 30, 56]


def _table(rows):
    """The rows without their wall-clock columns, which differ from run to run (NaN spelled out, as NaN != NaN)."""
    return [
        {
            k: ("nan" if isinstance(v, float) and math.isnan(v) else v)
            for k, v in r.items()
            if not k.startswith("compute_ms")
        }
        for r in rows
    ]


def test_ray_backend_gives_the_same_benchmark_table_as_the_local_pool(tmp_path):
    pytest.importorskip("ray")
    from agents.benchmark import named_suite, run_benchmark, shipped_models

    family = shipped_models()[0]
    one = family if (family / "config.json").is_file() else sorted(family.glob("seed*"))[0]
    policies = ["terminal", str(one)]
    suite = named_suite("tiny", duration=0.2, seeds=[20000])
    local = run_benchmark(policies, suite, tmp_path / "local", figures=False, backend="local", workers=2)
    ray_rows = run_benchmark(policies, suite, tmp_path / "ray", figures=False, backend="ray", workers=2)
    serial = run_benchmark(policies, suite, tmp_path / "serial", figures=False, backend="serial")
    assert _table(local) == _table(ray_rows) == _table(serial)
    assert len(local) == 2 * 4  # terminal, the agent, and the always-run adrc-mpc and feedforward
    assert (tmp_path / "ray" / "summary.md").read_text().count("terminal") >= 1


def test_sweep_trains_in_parallel_and_benchmarks_every_run(tmp_path):
    from agents.sweep import sweep

    small = {
        "run": {
            "n_envs": 1,
            "eval_freq": 10**6,
            "eval_episodes": 1,
            "checkpoint_freq": 10**6,
            "critic_warmup_steps": 0,
            "base": "terminal",
        },
        "hyperparams": {"n_steps": 64, "batch_size": 64, "n_epochs": 1},
    }
    rows = sweep(
        ["ppo"],
        ["command", "residual"],
        [0],
        tmp_path,
        timesteps=64,
        backend="local",
        workers=2,
        suite="tiny",
        duration=0.2,
        overrides=small,
    )
    assert (tmp_path / "ppo-command-s0" / "model.zip").is_file()
    assert (tmp_path / "ppo-residual-s0" / "model.zip").is_file()
    assert {r["policy"] for r in rows} == {"adrc-mpc", "feedforward", "terminal", "ppo-command-s0", "ppo-residual-s0"}
    assert (tmp_path / "benchmark" / "summary.md").is_file()
