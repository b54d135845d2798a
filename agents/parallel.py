"""Fan independent jobs (episodes, seeds, training runs) out to workers: in this process, a local process pool,
or Ray tasks on a cluster.

``run_tasks(fn, jobs, backend=...)`` returns ``[fn(*job) for job in jobs]``, in order, whatever the backend, so
callers gather results into the same tables. ``fn`` must be a module-level function (picklable) and so must the
jobs' arguments.
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any, Callable, Iterable, Sequence

BACKENDS = ("serial", "local", "ray")


def _worker_init() -> None:
    # Each worker is one of several processes on the machine's cores: one torch/BLAS thread each.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def _ray_call(fn: Callable[..., Any], args: tuple) -> Any:
    _worker_init()
    return fn(*args)


def run_tasks(
    fn: Callable[..., Any],
    jobs: Iterable[Sequence[Any]],
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    num_cpus_per_task: float = 1.0,
) -> list[Any]:
    """Run ``fn(*job)`` for every job and return the results in the jobs' order.

    :param fn: a picklable (module-level) function.
    :param jobs: argument tuples.
    :param backend: ``"serial"`` (this process), ``"local"`` (a process pool, the default) or ``"ray"``.
    :param workers: pool size for ``"local"`` (default: the number of CPUs).
    :param address: Ray cluster address for ``"ray"`` (``"auto"`` or ``"ray://host:10001"``); None starts a local
        Ray instance (with ``workers`` CPUs, if given).
    :param num_cpus_per_task: CPUs Ray reserves for each task.
    :raises ValueError: an unknown backend.
    :raises ImportError: ``"ray"`` without the ``ray`` extra installed.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} is not known; valid choices: {list(BACKENDS)}")
    jobs = [tuple(job) for job in jobs]
    if backend == "serial" or (backend == "local" and len(jobs) <= 1):
        return [fn(*job) for job in jobs]
    if backend == "local":
        size = min(len(jobs), workers or os.cpu_count() or 1)
        with ProcessPoolExecutor(max_workers=size, mp_context=get_context("spawn"), initializer=_worker_init) as pool:
            futures = [pool.submit(fn, *job) for job in jobs]
            return [f.result() for f in futures]
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the extra
        raise ImportError("backend='ray' needs Ray: pip install 'wmrtrack[ray]'") from exc
    started_here = not ray.is_initialized()
    if started_here:
        init: dict[str, Any] = {
            "address": address,
            "ignore_reinit_error": True,
            "log_to_driver": False,
            "include_dashboard": False,
        }
        if address is None and workers is not None:
            init["num_cpus"] = workers
        ray.init(**init)
    try:
        remote = ray.remote(num_cpus=num_cpus_per_task)(_ray_call)
        return ray.get([remote.remote(fn, job) for job in jobs])
    finally:
        if started_here:
            ray.shutdown()
