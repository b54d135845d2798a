"""Fan-out backends give the same results in the same order; Ray runs on a local 2-CPU instance."""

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
